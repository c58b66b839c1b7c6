"""xtrack viz: Rerun recordings read back chunk by chunk, on windows built by the real pipeline.

Fixture: a synthetic y-up recording (10 Hz) on a road rotated by 0.3 rad, two lanes of three vehicles
driving side by side at 25 m/s for 12 s (so every target has real same-lane and adjacent-lane
neighbours), through the real derive -> balance -> window stages, predicted by the ``cv`` baseline and
by a 1-epoch X-TRACK run (whose predict also writes the attention sidecar), then visualised from those
artifacts only.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest
import torch
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.model.metrics import implied_kinematics
from xtrack.pipeline import io, schema
from xtrack.pipeline.attention import sidecar_path
from xtrack.pipeline.balance import BalanceConfig, balance
from xtrack.pipeline.derive import derive
from xtrack.pipeline.predict import predict
from xtrack.pipeline.predict_config import PredictConfig
from xtrack.pipeline.schema import RecordingMeta
from xtrack.pipeline.train import TrainConfig, train
from xtrack.pipeline.window import window
from xtrack.viz.blueprint import build_blueprint
from xtrack.viz.config import VizConfig
from xtrack.viz.geometry import attention_colors, box_outlines, fit_box, show_schedule
from xtrack.viz.kinematics import BOUNDS, implied_rollout, plot_range
from xtrack.viz.scene import load_scene, spread_rows

RATE = 10.0
ROT = 0.3
REC = "r1"
LANE_W = 3.7
runner = CliRunner(env={"COLUMNS": "300"})


# ----------------------------------------------------------------------------------------------------
# Hand-computed helpers.
def test_box_outline_corners_heading_north():
    # centre (1, 2), heading +90 deg, 4 m x 2 m: forward = +y, left = -x.
    box = box_outlines(np.array([[1.0, 2.0]]), np.array([math.pi / 2]), np.array([4.0]), np.array([2.0]))
    expect = [[0, 4], [2, 4], [2, 0], [0, 0], [0, 4]]  # FL, FR, RR, RL, FL
    np.testing.assert_allclose(box[0], expect, atol=1e-12)


def test_implied_rollout_hand_values():
    init = np.array([[0.0, 0.0, 10.0, 0.0]])  # at the origin, 10 m/s along x
    xy = np.array([[[2.0, 0.0], [5.0, 0.0], [5.0 + 3.0 * math.cos(0.1), 3.0 * math.sin(0.1)]]])
    k = implied_rollout(xy, init, dt_s=0.2)[0]  # (3, 4): a_lon, yaw, speed, heading
    # step speeds 10, 15, 15 m/s sit at t = 0.1, 0.3, 0.5 s: a = (10-10)/0.1, (15-10)/0.2, 0
    np.testing.assert_allclose(k[:, 0], [0.0, 25.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(k[:, 1], [0.0, 0.0, 0.5], atol=1e-9)
    # speed at t_k = 10 + a_1 0.1 + sum_{j=2..k} a_j 0.2 + a_k 0.1: 10, 10 + 5 + 2.5, 10 + 5
    np.testing.assert_allclose(k[:, 2], [10.0, 17.5, 15.0], atol=1e-9)
    np.testing.assert_allclose(k[:, 3], [0.0, 0.0, 0.1 + 0.05], atol=1e-9)
    # the a_lon and yaw rate are exactly those the feasibility metrics use
    a, w, _ = implied_kinematics(torch.from_numpy(xy), torch.from_numpy(init), 0.2)
    np.testing.assert_array_equal(k[:, 0], a[0].numpy())
    np.testing.assert_array_equal(k[:, 1], w[0].numpy())


def test_implied_rollout_is_exact_for_constant_acceleration_and_turn():
    dt, a, w, v0 = 0.2, -1.5, 0.05, 20.0
    t = dt * np.arange(0, 26)
    # constant a and w: heading psi(t) = w t, speed v0 + a t; positions by fine numerical integration
    fine = np.linspace(0, t[-1], 250001)
    v, psi = v0 + a * fine, w * fine
    step = fine[1] - fine[0]
    x = np.concatenate([[0], np.cumsum((v[1:] * np.cos(psi[1:]) + v[:-1] * np.cos(psi[:-1])) / 2 * step)])
    y = np.concatenate([[0], np.cumsum((v[1:] * np.sin(psi[1:]) + v[:-1] * np.sin(psi[:-1])) / 2 * step)])
    at = np.searchsorted(fine, t[1:] - 1e-9)
    xy = np.stack([x[at], y[at]], -1)[None]
    k = implied_rollout(xy, np.array([[0.0, 0.0, v0, 0.0]]), dt)[0]
    np.testing.assert_allclose(k[:, 2], v0 + a * t[1:], atol=2e-3)
    np.testing.assert_allclose(k[:, 3], w * t[1:], atol=1e-4)


def test_fit_box_frames_history_and_horizon_and_limits_a_runaway_prediction():
    # 75 m of history behind, 125 m of true future ahead, 3.7 m to the left
    core = np.array([[-75.0, 0.0], [0.0, 0.0], [125.0, -3.7]])
    (x0, x1), (y0, y1) = fit_box(core, margin_m=5.0, min_half_m=9.0)
    assert (x0, x1) == (-80.0, 130.0)
    assert (y0, y1) == pytest.approx((-1.85 - 9.0, -1.85 + 9.0))  # at least 9 m either side of the middle
    # a prediction 1 km ahead widens the box by a quarter of its length, not to 1 km
    (x0, x1), _ = fit_box(core, np.array([[1000.0, 0.0], [np.nan, np.nan]]), margin_m=5.0)
    assert x0 == -80.0 and x1 == pytest.approx(130.0 + 0.25 * 210.0)
    (_, x1), _ = fit_box(core, np.array([[128.0, 0.0]]), margin_m=5.0)  # one just ahead: its margin
    assert x1 == 133.0


def test_plot_range_ignores_a_spike_and_stays_within_physical_bounds():
    t = np.linspace(0.0, 1.0, 25)
    truth = 0.5 + t  # a_lon 0.5 .. 1.5 m/s^2
    models = np.stack([truth + 0.1, truth - 0.1, np.r_[-41.0, 19.0, truth[2:]]])  # x-traj's spike
    lo, hi = plot_range(models, truth, 0)
    assert -1.0 < lo < 0.5 and 1.5 < hi < 3.0  # the truth and the models' bulk, not -41 .. 19
    # a model wholly beyond the physical bound: the axis stops at (the padded) bound
    lo, hi = plot_range(np.full((1, 25), -30.0), truth, 0)
    assert lo == pytest.approx(-9.0 - 0.1 * (1.5 + 9.0)) and hi > 1.5
    assert BOUNDS[0] == (-9.0, 9.0)
    lo, hi = plot_range(np.zeros((1, 25)), np.zeros(25), 2)  # flat speed: a readable span
    assert hi - lo == pytest.approx(1.2 * 2.0)


def test_attention_colour_is_one_hue_with_opacity_by_weight():
    c = attention_colors(np.array([0.0, 1.0, np.nan]))
    assert c.shape == (3, 4) and (c[:, :3] == c[0, :3]).all()
    assert c[:, 3].tolist() == [round(255 * 0.25), round(255 * 0.85), round(255 * 0.25)]


def test_spread_rows_one_per_vehicle_every_maneuver_class():
    tracks = np.array([91] * 7 + [5, 6, 7, 8])
    man = np.array(["keep_lane"] * 7 + ["lane_change_left", "keep_lane", "lane_change_right", "keep_lane"])
    pick = spread_rows(tracks, man, 4, 1)
    assert pick.tolist() == [0, 7, 8, 9]  # track 91 once; keep, left, right, then keep (track 6)
    assert set(man[pick]) == {"keep_lane", "lane_change_left", "lane_change_right"}
    assert len(set(tracks[spread_rows(tracks, man, 12, 1)])) == 5  # never two windows of a vehicle
    assert spread_rows(tracks, man, 12, 2).tolist() == [0, 1, 7, 8, 9, 10]


def test_overlay_schedule_keeps_a_track_until_its_next_window():
    # track 1 windows at t0 0 and 10 (horizon ends 30 / 40): the first is replaced, not cleared
    clear = show_schedule(np.array([1, 1, 2]), np.array([0, 10, 0]), np.array([30, 40, 30]))
    assert clear.tolist() == [-1, 40, 30]


# ----------------------------------------------------------------------------------------------------
# Pipeline fixture.
NEIGHBOUR_OF = {  # slot column -> (lane offset, index offset) of the neighbour, for a vehicle in lane 1
    schema.PRECEDING_ID: (0, 1), schema.FOLLOWING_ID: (0, -1),
    schema.RIGHT_PRECEDING_ID: (1, 1), schema.RIGHT_ALONGSIDE_ID: (1, 0), schema.RIGHT_FOLLOWING_ID: (1, -1),
}


def _track_id(lane: int, i: int) -> int:
    return 1 + 3 * lane + i


def _tracks() -> pl.DataFrame:
    """Six vehicles, lane 0 (left) ids 1..3 and lane 1 (right) ids 4..6, 30 m apart, 25 m/s, 12 s."""
    parts = []
    frames = np.arange(0, 120, dtype=np.int64)
    t = frames / RATE
    for lane in (0, 1):
        for i in range(3):
            s = 30.0 * i + 2.0 * lane + 25.0 * t
            lat = -LANE_W * lane  # y-up source: +lat = left of travel
            x = s * math.cos(ROT) - lat * math.sin(ROT)
            y = s * math.sin(ROT) + lat * math.cos(ROT)
            n = frames.size
            cols = {
                schema.RECORDING_ID: [REC] * n, schema.TRACK_ID: np.full(n, _track_id(lane, i)),
                schema.FRAME: frames, schema.T_S: t, schema.X_M: x, schema.Y_M: y,
                schema.VX_MPS: [None] * n, schema.VY_MPS: [None] * n, schema.AX_MPS2: [None] * n,
                schema.AY_MPS2: [None] * n, schema.LENGTH_M: np.full(n, 4.5 + lane * 8.0),
                schema.WIDTH_M: np.full(n, 1.8 + lane * 0.7),
                schema.VEHICLE_CLASS: ["car" if lane == 0 else "truck"] * n,
                schema.LANE_ID: np.full(n, lane + 1, dtype=np.int32), schema.DRIVING_DIR_RAD: np.full(n, ROT),
            }
            for c in schema.NEIGHBOUR_COLUMNS:
                cols[c] = [None] * n
            for c, (dl, di) in NEIGHBOUR_OF.items():
                # lane 1 vehicles see lane 0 on their left: mirror right_* -> left_*
                col = c if lane == 0 or dl == 0 else c.replace("right_", "left_")
                j, other = i + di, lane + dl if lane == 0 else lane - dl
                if 0 <= j < 3:
                    cols[col] = [_track_id(other, j)] * n
            parts.append(schema.conform(pl.DataFrame(cols, strict=False), schema.TRACKS))
    return pl.concat(parts)


def _road() -> list:
    """Three lane markings (source frame) along the rotated road."""
    s = np.array([0.0, 500.0])
    lines = []
    for lat in (LANE_W / 2, -LANE_W / 2, -1.5 * LANE_W):
        lines.append(np.stack([s * math.cos(ROT) - lat * math.sin(ROT), s * math.sin(ROT) + lat * math.cos(ROT)],
                              -1).tolist())
    return lines


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("viz")
    tracks = _tracks()
    recs = {REC: RecordingMeta(REC, RATE, True, "synthetic", {"polylines": _road()}).to_json()}
    io.write_parquet(tracks, d / "tracks.parquet", {"stage": "ingest", "config": {}, "recordings": recs,
                                                    "inputs": {}})
    derive(d / "tracks.parquet", d / "derived.parquet")
    balance(d / "derived.parquet", d / "scenarios.parquet",
            BalanceConfig(segment_s=12.0, stride_s=1.0, balance=False, split=(1.0, 1.0, 1.0)))
    window(d / "derived.parquet", d / "scenarios.parquet", d / "windows.parquet")
    w = d / "windows.parquet"
    predict(w, d / "cv.parquet", PredictConfig(source="cv", split="all"))
    run = d / "runs" / "xt"
    train(w, run, TrainConfig(model="x-track-lstm-lstm", epochs=1, batch_size=32, device="cpu"))
    predict(w, d / "xt.parquet", PredictConfig(source=str(run), split="all"))
    return {"dir": d, "windows": w, "run": run, "derived": d / "derived.parquet", "tracks": tracks,
            "preds": [d / "cv.parquet", d / "xt.parquet"]}


def _chunks(p: Path) -> list:
    return list(RrdReader(str(p)).stream().collect().stream())


def _children(entities: set[str], prefix: str) -> set[str]:
    """Direct children names under ``prefix`` (e.g. '/world/vehicles/')."""
    return {e[len(prefix):].split("/")[0] for e in entities if e.startswith(prefix)}


def _viz(data, out: Path, *extra) -> Path:
    args = ["viz", "--windows", data["windows"], "--out", out, "--scenarios", 4]
    for p in data["preds"]:
        args += ["--predictions", p]
    r = runner.invoke(app, [str(a) for a in args + list(extra)])
    assert r.exit_code == 0, r.output
    assert out.is_file() and not list(out.parent.glob(f".{out.name}.*"))  # no temp file left over
    return out


@pytest.fixture(scope="module")
def full(data) -> dict:
    assert sidecar_path(data["preds"][1]).is_file()  # picked up automatically beside xt.parquet
    out = _viz(data, data["dir"] / "full.rrd", "--tracks", data["derived"])
    chunks = _chunks(out)
    return {"out": out, "chunks": chunks, "entities": {c.entity_path for c in chunks}}


def _selected(data, n: int = 4, per_vehicle: int = 1) -> pl.DataFrame:
    """The windows ``xtrack viz --scenarios n`` shows (every window has predictions: split all)."""
    return load_scene(data["windows"], data["preds"], cfg=VizConfig(scenarios=n, per_vehicle=per_vehicle)).index


def test_entities_vehicles_predictions(data, full):
    ents = full["entities"]
    assert "/world/road" in ents
    sel = _selected(data)
    targets = set(sel[schema.TRACK_ID].to_list())
    # --tracks: every vehicle of the recording drives during the shown span
    assert _children(ents, "/world/vehicles/") == {str(i) for i in range(1, 7)}
    assert {f"/world/vehicles/{i}/trail" for i in range(1, 7)} <= ents
    assert _children(ents, "/world/predictions/") == {str(t) for t in targets}
    for t in targets:
        assert _children(ents, f"/world/predictions/{t}/") == {"cv", "xt", "ground_truth"}
        for q in ("a_lon", "yaw_rate", "speed", "heading"):
            assert _children(ents, f"/plots/{t}/{q}/") == {"cv", "xt", "ground_truth"}
        assert f"/notes/{t}" in ents
        assert f"/world/follow/{t}" in ents
        # attention of the X-TRACK run only (cv has none): its mean and 2 GAT layers x 4 heads
        assert _children(ents, f"/world/attention/{t}/") == {"xt"}
        assert f"/world/attention/{t}/xt/mean" in ents
        assert {f"/world/attention/{t}/xt/layer{layer}/head{h}" for layer in (1, 2) for h in range(4)} <= ents


def test_timelines_and_road_is_static(full):
    for c in full["chunks"]:
        if c.entity_path.startswith("/world/vehicles/") and "LineStrips2D:strips" in c.to_record_batch().schema.names:
            assert {"frame", "time"} <= set(c.timeline_names)
            rb = c.to_record_batch()
            f = np.asarray(rb.column("frame").to_pylist())
            t = rb.column("time").cast(pa.int64()).to_numpy() / 1e9  # duration in ns
            np.testing.assert_allclose(t, f / RATE, atol=1e-6)  # time = frame / frame rate
    road = [c for c in full["chunks"] if c.entity_path == "/world/road"]
    assert road and all(not c.timeline_names for c in road)
    names = [c.to_record_batch().schema.names for c in road]
    n_strips = sum(len(s) for c, n in zip(road, names) if "LineStrips2D:strips" in n
                   for s in c.to_record_batch().column("LineStrips2D:strips").to_pylist() if s is not None)
    assert n_strips == 3
    # the fixture is y-up: the display is mirrored by a static transform, the data stays in source coordinates
    scales = [c.to_record_batch().column("Transform3D:scale").to_pylist() for c, n in zip(road, names)
              if "Transform3D:scale" in n]
    assert scales and np.allclose(np.ravel(scales[0]), [1.0, -1.0, 1.0])


def _scalar_rows(chunks, prefix: str) -> dict[str, list[list[float]]]:
    out: dict[str, list] = {}
    for c in chunks:
        if c.entity_path.startswith(prefix):
            rb = c.to_record_batch()
            if "Scalars:scalars" in rb.schema.names:
                out.setdefault(c.entity_path, []).extend(rb.column("Scalars:scalars").to_pylist())
    return out


def test_attention_weights_sum_to_one_per_head(data, full):
    for t in set(_selected(data)[schema.TRACK_ID].to_list()):
        rows = _scalar_rows(full["chunks"], f"/plots/{t}/attention/xt/")
        heads = [p for p in rows if "/layer" in p]
        assert len(heads) == 8  # 2 GAT layers x 4 heads
        for p in heads + [f"/plots/{t}/attention/xt/mean"]:
            for w in rows[p]:
                assert len(w) == schema.N_SLOTS
                assert min(w) >= 0
                assert sum(w) == pytest.approx(1.0, abs=1e-5), p


def test_ground_truth_strip_ends_at_the_true_source_position(data, full):
    """The GT future, logged in source coordinates, must land on the tracks table's centre at the last
    future frame (checks the local -> source transform, origin and y_sign handling)."""
    sel = _selected(data)
    tracks = data["tracks"]
    row = sel.row(0, named=True)
    tid, last = row[schema.TRACK_ID], int(np.asarray(row[schema.FUT_FRAMES])[-1])
    truth = tracks.filter((pl.col(schema.TRACK_ID) == tid) & (pl.col(schema.FRAME) == last))
    strips = []
    for c in full["chunks"]:
        if c.entity_path == f"/world/predictions/{tid}/ground_truth":
            rb = c.to_record_batch()
            if "LineStrips2D:strips" in rb.schema.names:
                frames = rb.column("frame").to_pylist()
                strips += [s for f, s in zip(frames, rb.column("LineStrips2D:strips").to_pylist())
                           if f == row[schema.T0_FRAME] and s]
    assert strips, "no ground-truth strip at t0"
    end = np.asarray(strips[0][0][-1])
    np.testing.assert_allclose(end, [truth[schema.X_M][0], truth[schema.Y_M][0]], atol=1e-3)


def test_cv_rollout_has_zero_acceleration_and_constant_speed(data, full):
    sel = _selected(data)
    tid = sel[schema.TRACK_ID][0]
    a = np.concatenate([np.ravel(v) for v in _scalar_rows(full["chunks"], f"/plots/{tid}/a_lon/cv").get(
        f"/plots/{tid}/a_lon/cv", [])])
    v = np.concatenate([np.ravel(x) for x in _scalar_rows(full["chunks"], f"/plots/{tid}/speed/cv")[
        f"/plots/{tid}/speed/cv"]])
    assert a.size and v.size
    np.testing.assert_allclose(a, 0.0, atol=1e-3)  # implied from cv positions by finite differences
    np.testing.assert_allclose(v, 25.0, atol=0.05)  # the fixture drives at 25 m/s


def test_vehicles_from_windows_without_tracks(data):
    out = _viz(data, data["dir"] / "windows_only.rrd", "--no-sidecars")
    ents = {c.entity_path for c in _chunks(out)}
    slot_ids = _selected(data)[schema.SLOT_TRACK_ID]
    expect = {str(int(i)) for ids in slot_ids.to_list() for i in ids if i >= 0}
    assert _children(ents, "/world/vehicles/") == expect
    assert not any(e.startswith("/world/attention/") for e in ents)  # sidecars switched off


def _fails(args: list, needle: str, out: Path) -> None:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 2, r.output
    assert needle in r.stderr, r.stderr
    assert "Traceback" not in r.output
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.*"))


def test_unknown_recording_exits_2(data):
    out = data["dir"] / "bad_rec.rrd"
    _fails(["viz", "--windows", data["windows"], "--predictions", data["preds"][0], "--recording", "nope",
            "--out", out], "unknown recording id 'nope'", out)


def test_predictions_for_unknown_windows_exit_2(data):
    df, meta = io.read_parquet(data["preds"][0])
    bad = data["dir"] / "bad_pred.parquet"
    io.write_parquet(df.with_columns(pl.col(schema.T0_FRAME) + 1), bad, meta)
    out = data["dir"] / "bad_pred.rrd"
    _fails(["viz", "--windows", data["windows"], "--predictions", bad, "--out", out],
           "not in the windows file", out)


def test_not_a_windows_file_and_not_an_attention_file_exit_2(data):
    out = data["dir"] / "bad_win.rrd"
    _fails(["viz", "--windows", data["preds"][0], "--out", out], "not a windows artifact", out)
    _fails(["viz", "--windows", data["windows"], "--attention", data["preds"][0], "--out", out],
           "not an attention artifact", out)


def _series(chunks, path: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames, values) of a Scalars entity."""
    f, v = [], []
    for c in chunks:
        if c.entity_path == path:
            rb = c.to_record_batch()
            if "Scalars:scalars" in rb.schema.names:
                f += rb.column("frame").to_pylist()
                v += [x[0] for x in rb.column("Scalars:scalars").to_pylist()]
    return np.asarray(f), np.asarray(v)


def test_xtrack_series_are_its_controls_and_rollout_states(data, full):
    """X-TRACK's plotted a_lon / speed / heading are the predictions file's columns, frame by frame."""
    sel = _selected(data)
    row = sel.row(0, named=True)
    tid, t0 = row[schema.TRACK_ID], row[schema.T0_FRAME]
    pred, _ = io.read_parquet(data["preds"][1])
    mine = pred.filter((pl.col(schema.TRACK_ID) == tid) & (pl.col(schema.T0_FRAME) == t0))
    for q, col in (("a_lon", schema.A_LON_MPS2), ("speed", schema.SPEED_MPS), ("heading", schema.HEADING_LOCAL_RAD)):
        frames, values = _series(full["chunks"], f"/plots/{tid}/{q}/xt")
        # the first window's horizon: its frames until the next window of the same target overwrites them
        keep = np.isin(frames, mine[schema.FRAME].to_numpy())
        by_frame = dict(zip(mine[schema.FRAME].to_list(), mine[col].to_list()))
        first = [(f, v) for f, v in zip(frames[keep], values[keep])][: 5]
        assert first, q
        for f, v in first:
            assert v == pytest.approx(by_frame[int(f)], abs=1e-9), (q, f)


def test_follow_transform_is_the_target_position_in_displayed_axes(data, full):
    """The per-target view origin moves with the target: translation = (x, -y) of the y-up source."""
    tracks = data["tracks"]
    tid = int(_selected(data)[schema.TRACK_ID][0])
    rows = []
    for c in full["chunks"]:
        if c.entity_path == f"/world/follow/{tid}":
            rb = c.to_record_batch()
            if "Transform3D:translation" in rb.schema.names:
                rows += list(zip(rb.column("frame").to_pylist(), rb.column("Transform3D:translation").to_pylist()))
    assert len(rows) > 10
    truth = tracks.filter(pl.col(schema.TRACK_ID) == tid)
    xy = dict(zip(truth[schema.FRAME].to_list(), zip(truth[schema.X_M].to_list(), truth[schema.Y_M].to_list())))
    for f, tr in rows:
        x, y = xy[f]
        # the vehicles come from --tracks derived.parquet, whose centres are the fixture's
        np.testing.assert_allclose(np.ravel(tr), [x, -y, 0.0], atol=1e-6)


def test_explicit_attention_without_predictions(data, tmp_path):
    out = _viz_args(["viz", "--windows", data["windows"], "--attention", sidecar_path(data["preds"][1]),
                     "--out", tmp_path / "att_only.rrd", "--scenarios", 2])
    ents = {c.entity_path for c in _chunks(out)}
    assert any(e.startswith("/world/attention/") and e.endswith("/xt/mean") for e in ents)
    assert not any(e.startswith("/world/predictions/") and not e.endswith("ground_truth") for e in ents)


def _viz_args(args: list) -> Path:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return Path(args[args.index("--out") + 1])


def test_stale_sidecar_and_foreign_windows_exit_2(data, tmp_path):
    import shutil

    # a sidecar whose predictions changed since: refused, naming the sidecar
    pred = tmp_path / "xt.parquet"
    shutil.copy(data["preds"][1], pred)
    shutil.copy(sidecar_path(data["preds"][1]), sidecar_path(pred))
    df, meta = io.read_parquet(pred)
    io.write_parquet(df.with_columns(pl.col(schema.X_M) + 0.5), pred, meta)
    out = tmp_path / "stale.rrd"
    _fails(["viz", "--windows", data["windows"], "--predictions", pred, "--out", out], "stale attention sidecar",
           out)
    # explicit attention of other windows: refused
    other = tmp_path / "w2.parquet"
    wdf, wmeta = io.read_parquet(data["windows"])
    io.write_parquet(wdf, other, dict(wmeta, note="another file"))
    _fails(["viz", "--windows", other, "--attention", sidecar_path(data["preds"][1]), "--out", out],
           "another windows file", out)


def test_blueprint_builds_for_many_targets_with_and_without_attention():
    bounds = {t: fit_box(np.array([[-75.0, 0.0], [125.0, 3.7]])) for t in range(30)}
    ranges = {t: [(-1.0, 1.0)] * 4 for t in range(30)}
    spans = {t: (10 * t, 10 * t + 125) for t in range(30)}
    assert build_blueprint(list(range(30)), "xt", bounds, ranges, spans) is not None
    assert build_blueprint([3], None, None) is not None


# ----------------------------------------------------------------------------------------------------
# Multi-modal predictions: each mode a line, opacity / width from its probability, the probability in
# its label.
@pytest.fixture(scope="module")
def modes_rec(data) -> dict:
    run = data["dir"] / "runs" / "mm"
    train(data["windows"], run, TrainConfig(model="x-track-lstm-lstm", modes=3, epochs=1, batch_size=32,
                                            device="cpu"))
    pred = data["dir"] / "mm.parquet"
    predict(data["windows"], pred, PredictConfig(source=str(run), split="all"))
    args = ["viz", "--windows", data["windows"], "--out", data["dir"] / "modes.rrd", "--scenarios", 4,
            "--predictions", data["preds"][0], "--predictions", pred, "--no-sidecars"]
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    chunks = _chunks(data["dir"] / "modes.rrd")
    return {"chunks": chunks, "entities": {c.entity_path for c in chunks}, "pred": pl.read_parquet(pred)}


def _strip_rows(chunks, path: str) -> list[dict]:
    """Every non-empty row of the LineStrips2D logged at ``path``: frame, labels, colors, radii."""
    rows = []
    for c in chunks:
        if c.entity_path != path:
            continue
        rb = c.to_record_batch()
        if "LineStrips2D:strips" not in rb.schema.names:
            continue
        cols = {k: rb.column(f"LineStrips2D:{k}").to_pylist() if f"LineStrips2D:{k}" in rb.schema.names else None
                for k in ("strips", "labels", "colors", "radii")}
        for i, f in enumerate(rb.column("frame").to_pylist()):
            if cols["strips"][i]:
                rows.append({"frame": f, **{k: None if v is None else v[i] for k, v in cols.items()}})
    return rows


def test_recording_with_modes_has_one_entity_per_mode(data, modes_rec):
    ents = modes_rec["entities"]
    for t in set(_selected(data)[schema.TRACK_ID].to_list()):
        assert _children(ents, f"/world/predictions/{t}/") == {"cv", "mm", "ground_truth"}
        # the most likely mode at the model's entity, the others below it; cv (single-mode) has none
        assert _children(ents, f"/world/predictions/{t}/mm/") == {"mode1", "mode2"}
        assert not _children(ents, f"/world/predictions/{t}/cv/")
        notes = [x for c in modes_rec["chunks"] if c.entity_path == f"/notes/{t}"
                 for row in c.to_record_batch().column("TextDocument:text").to_pylist() for x in row or []]
        assert notes and all("**Modes of mm**" in x and "**Modes of cv**" not in x for x in notes)


def test_mode_lines_carry_their_probability(data, modes_rec):
    sel = _selected(data)
    row = sel.row(0, named=True)
    tid, t0 = row[schema.TRACK_ID], row[schema.T0_FRAME]
    pred = modes_rec["pred"].filter((pl.col(schema.TRACK_ID) == tid) & (pl.col(schema.T0_FRAME) == t0)
                                    & (pl.col(schema.STEP) == 1))
    probs = dict(zip(pred[schema.MODE].to_list(), pred[schema.MODE_PROB].to_list()))
    alphas, radii, colors = [], [], []
    for k, path in enumerate([f"/world/predictions/{tid}/mm"] + [f"/world/predictions/{tid}/mm/mode{j}"
                                                                  for j in (1, 2)]):
        (r,) = [r for r in _strip_rows(modes_rec["chunks"], path) if r["frame"] == t0]
        assert r["labels"] == [("mm" if k == 0 else f"mm mode {k}") + f": p={probs[k]:.2f}"]
        alphas.append(r["colors"][0] & 0xFF)  # RGBA packed as 0xRRGGBBAA
        radii.append(r["radii"][0])
        assert alphas[-1] == round(255 * (0.35 + 0.65 * probs[k]))
        assert radii[-1] == pytest.approx(-(0.75 + 2.25 * probs[k]), rel=1e-6)  # UI points
        colors.append(r["colors"][0] >> 8)  # RGB
    # most likely first: opacity and width never grow with the mode number
    assert alphas == sorted(alphas, reverse=True) and radii == sorted(radii)
    assert len(set(colors)) == 3  # each mode its own shade of the model's colour


def test_mode_lines_end_at_each_modes_predicted_position(data, modes_rec):
    """Every selected window (several per target, several targets): a mode's line ends at that mode's last
    predicted source-frame position (the local -> source transform is the window's own)."""
    out = data["dir"] / "modes12.rrd"
    args = ["viz", "--windows", data["windows"], "--out", out, "--scenarios", 12, "--per-vehicle", 3,
            "--predictions", data["dir"] / "mm.parquet", "--no-sidecars"]
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    chunks = _chunks(out)
    pred = modes_rec["pred"]
    t_fut = int(pred[schema.STEP].max())
    sel = _selected(data, 12, per_vehicle=3)
    assert sel[schema.TRACK_ID].n_unique() < sel.height  # some target has several windows
    for row in sel.iter_rows(named=True):
        tid, t0 = row[schema.TRACK_ID], row[schema.T0_FRAME]
        last = pred.filter((pl.col(schema.TRACK_ID) == tid) & (pl.col(schema.T0_FRAME) == t0)
                           & (pl.col(schema.STEP) == t_fut)).sort(schema.MODE)
        for k, path in enumerate([f"/world/predictions/{tid}/mm"] + [f"/world/predictions/{tid}/mm/mode{j}"
                                                                      for j in (1, 2)]):
            (r,) = [r for r in _strip_rows(chunks, path) if r["frame"] == t0]
            end = r["strips"][0][-1]
            assert end == pytest.approx([last[schema.X_M][k], last[schema.Y_M][k]], abs=1e-3)


# ----------------------------------------------------------------------------------------------------
# Colours, plot ranges, framing, target choice.
def _static_color(chunks, path: str, component: str) -> int | None:
    for c in chunks:
        if c.entity_path == path:
            rb = c.to_record_batch()
            if component in rb.schema.names:
                v = rb.column(component).to_pylist()
                if v and v[0]:
                    return v[0][0]
    return None


def test_a_model_has_its_palette_colour_in_the_scene_and_every_plot(data, full):
    from xtrack.pipeline.palette import model_colors

    packed = {m: (r << 24) | (g << 16) | (b << 8) | 0xFF for m, (r, g, b) in model_colors(["cv", "xt"]).items()}
    for t in set(_selected(data)[schema.TRACK_ID].to_list()):
        for m in ("cv", "xt"):
            assert _static_color(full["chunks"], f"/world/predictions/{t}/{m}", "LineStrips2D:colors") == packed[m]
            for q in ("a_lon", "yaw_rate", "speed", "heading"):
                assert _static_color(full["chunks"], f"/plots/{t}/{q}/{m}", "SeriesLines:colors") == packed[m], q
    assert packed["cv"] != packed["xt"]


def test_plot_values_beyond_the_axis_are_drawn_on_its_edge_and_marked(data, tmp_path):
    """A prediction with a jump at its first step (an implied a_lon far beyond the physical bound) sets no
    axis: its a_lon is clipped to the plot range and the clipped points are marked; the truth is not."""
    from xtrack.viz.kinematics import plot_ranges

    df, meta = io.read_parquet(data["preds"][0])
    jump = pl.when(pl.col(schema.STEP) == 1).then(3.0).otherwise(0.0)
    spiky = tmp_path / "spiky.parquet"
    io.write_parquet(df.with_columns((pl.col(schema.X_LOCAL_M) + jump).alias(schema.X_LOCAL_M),
                                     pl.lit("spiky").alias(schema.MODEL)), spiky, dict(meta, model="spiky"))
    out = tmp_path / "spiky.rrd"
    r = runner.invoke(app, [str(a) for a in ["viz", "--windows", data["windows"], "--predictions", data["preds"][0],
                                             "--predictions", spiky, "--scenarios", 2, "--out", out]])
    assert r.exit_code == 0, r.output
    scene = load_scene(data["windows"], [data["preds"][0], spiky], cfg=VizConfig(scenarios=2))
    ranges = plot_ranges(scene)
    chunks = _chunks(out)
    for t in set(scene.track_ids.tolist()):
        lo, hi = ranges[t][0]
        assert -3.0 < lo < 0.0 < hi < 3.0  # the axis of constant-speed traffic, not the spike's +-150 m/s^2
        _, a = _series(chunks, f"/plots/{t}/a_lon/spiky")
        assert a.min() >= lo and a.max() <= hi and np.isclose(a, hi).any()
        f_mark, marks = _series(chunks, f"/plots/{t}/a_lon/spiky/beyond")
        assert marks.size >= 1 and np.allclose(np.abs(marks), np.maximum(abs(lo), abs(hi)))
        assert not _series(chunks, f"/plots/{t}/a_lon/cv/beyond")[1].size
        assert not _series(chunks, f"/plots/{t}/a_lon/ground_truth/beyond")[1].size


def test_scene_view_frames_the_history_and_the_whole_horizon(data):
    from xtrack.viz.recording import _follow_bounds

    scene = load_scene(data["windows"], data["preds"], cfg=VizConfig(scenarios=4))
    tids = [int(t) for t in np.unique(scene.track_ids)]
    bounds = _follow_bounds(scene, tids)
    for i, t in enumerate(scene.track_ids.tolist()):
        (x0, x1), (y0, y1) = bounds[t]
        t0 = scene.to_source(scene.batch.init_state[i:i + 1, None, :2].double().numpy())[0, 0]
        first = scene.to_source(scene.batch.hist_traj[i:i + 1, 0, :1, :2].double().numpy())[0, 0]
        last = scene.to_source(scene.batch.fut_xy[i:i + 1, -1:].double().numpy())[0, 0]
        for p in (first, last):
            d = (p - t0) * np.array([1.0, -1.0])  # displayed axes: the fixture is y-up
            assert x0 < d[0] < x1 and y0 < d[1] < y1
        assert x1 - x0 > 3.0 * 25.0 + 5.0 * 25.0  # 3 s of history + 5 s of horizon at 25 m/s


def test_one_tab_per_vehicle(data, full):
    sel = _selected(data)
    assert sel[schema.TRACK_ID].n_unique() == sel.height == 4  # 4 windows: 4 vehicles
