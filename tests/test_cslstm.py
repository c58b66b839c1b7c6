"""The literature's protocol (balance --protocol cslstm), the CS-LSTM .mat layout (export-mat, ingest --format
cslstm-mat) and the windows' fut_mask on that sample set.

The reader ``mat_samples`` below is this test's own, written from the layout (docs: pipeline/mat_layout.py):
a sample's history is its track's rows from 3 s before t0 to t0, every other row (5 Hz at 10 Hz), its future
every other row after t0 up to 5 s or the track's end, both relative to the position at t0.
"""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
import scipy.io
from test_derive import make_tracks, write_tracks
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.model.constants import FT_M
from xtrack.pipeline import io, schema
from xtrack.pipeline.balance import BalanceConfig, balance
from xtrack.pipeline.derive import derive
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.export.mat import export_mat
from xtrack.pipeline.frames import local_to_source
from xtrack.pipeline.ingest import ingest
from xtrack.pipeline.schema import RecordingMeta
from xtrack.pipeline.window import window
from xtrack.pipeline.windows import load_windows

LEN_FT = 15.0  # every hand-built vehicle: 15 ft long, so front and centre differences agree
V = 4.0  # ft per frame (40 ft/s at 10 Hz)


def vehicle(tid, frames, x_ft, y_front_ft, lane, rec_id="ngsim-1"):
    """A vehicle of an NGSIM-like recording (y axis up, travel along +y, x to the right): x (ft), front y (ft)."""
    frames = np.asarray(frames)
    y_front = np.broadcast_to(np.asarray(y_front_ft, dtype=np.float64), frames.shape)
    return make_tracks(rec_id, tid, frames, np.asarray(x_ft, dtype=np.float64) * FT_M,
                       (y_front - LEN_FT / 2) * FT_M, lane=lane, driving_dir=math.pi / 2, length=LEN_FT * FT_M)


def scene() -> list[pl.DataFrame]:
    """Ten vehicles, 10 s at 10 Hz (frames 0..99) unless said otherwise, all at 40 ft/s except the braking one;
    lanes 12 ft wide (centres 6, 18, 30 ft), numbered from the left. Around the target 1 (lane 2): 2 in its
    lane 45 ft ahead, 3 in the left lane 20 ft behind, 4 in the right lane 7.5 ft ahead (a half: rounds up),
    5 in the right lane 100 ft ahead (outside the grid), 9 and 10 in the left lane 60 / 62 ft ahead (one cell:
    the larger id keeps it). Far from them: 6 changes from lane 1 to lane 2 at frame 50; 7 brakes from 40 to
    10 ft/s at frame 60; 8 has a short track (frames 20..60)."""
    f = np.arange(100)
    y = V * f
    y7 = np.where(f < 60, 1200 + V * f, 1200 + V * 60 + (f - 60) * 1.0)
    f8 = np.arange(20, 61)
    return [
        vehicle(1, f, 18, y, 2), vehicle(2, f, 18, y + 45, 2), vehicle(3, f, 6, y - 20, 1),
        vehicle(4, f, 30, y + 7.5, 3), vehicle(5, f, 30, y + 100, 3),
        vehicle(6, f, np.where(f < 50, 6, 18), y + 600, np.where(f < 50, 1, 2)),
        vehicle(7, f, 30, y7, 3), vehicle(8, f8, 18, V * f8 - 600, 2),
        vehicle(9, f, 6, y + 60, 1), vehicle(10, f, 6, y + 62, 1),
    ]


def write_scene(tmp_path, parts=None, recs=None):
    return write_tracks(tmp_path / "tracks.parquet", parts or scene(),
                        recs or [RecordingMeta("ngsim-1", 10.0, True, "synthetic")])


def export(tmp_path, tracks, **cfg):
    balance(tracks, tmp_path / "scen.parquet", BalanceConfig(protocol="cslstm", **cfg))
    export_mat(tracks, tmp_path / "scen.parquet", tmp_path / "mat")
    return {s: scipy.io.loadmat(tmp_path / "mat" / f"{name}.mat") for s, name in
            (("train", "TrainSet"), ("val", "ValSet"), ("test", "TestSet"))}


def rows_of(traj: np.ndarray, veh: int) -> np.ndarray:
    return traj[traj[:, 1] == veh]


def mat_samples(path) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """This test's reader: {(dsId, vehId, frame): (history (16, 2), future (k, 2) ft [X, Y] relative to t0,
    grid ids (39,))} of every traj row of a file (10 Hz: 30 rows of history, 50 of future, every 2nd)."""
    d = scipy.io.loadmat(path)
    traj, tracks = d["traj"], d["tracks"]
    out = {}
    for r in traj:
        ds, veh, t = int(r[0]), int(r[1]), int(r[2])
        tr = tracks[ds - 1, veh - 1]  # 3 x n: frame, X, Y
        i = int(np.flatnonzero(tr[0] == t)[0])
        ref = tr[1:3, i]
        hist = tr[1:3, i - 30:i + 1:2].T - ref
        fut = tr[1:3, i + 2:i + 51:2].T - ref
        out[(ds, veh, t)] = (hist, fut, r[8:])
    return out


# ----------------------------------------------------------------------------------------------------
def test_hand_built_scene_gives_the_expected_traj_rows(tmp_path):
    mats = export(tmp_path, write_scene(tmp_path))
    # split by vehicle id: ids 1..10 -> train <= round(0.7 * 10) = 7, val <= 8, test the rest
    assert sorted(np.unique(mats["train"]["traj"][:, 1])) == [1, 2, 3, 4, 5, 6, 7]
    assert sorted(np.unique(mats["val"]["traj"][:, 1])) == [8]
    assert sorted(np.unique(mats["test"]["traj"][:, 1])) == [9, 10]
    train = mats["train"]["traj"]
    assert train.shape[1] == 47 and train.dtype == np.float32
    # edge filter: >= 30 frames of history and the frame after next (the first 5 Hz step) in the track
    np.testing.assert_array_equal(rows_of(train, 1)[:, 2], np.arange(30, 98))
    np.testing.assert_array_equal(rows_of(mats["val"]["traj"], 8)[:, 2], np.arange(50, 59))
    # the target's row at frame 40: dsId 1, X 18 ft, front Y, lane 2, keep, normal, the grid of its neighbours
    r = rows_of(train, 1)[10]
    assert r[2] == 40
    np.testing.assert_allclose(r[:8], [1, 1, 40, 18, V * 40, 2, 1, 1], atol=1e-4)
    grid = {int(c): int(v) for c, v in enumerate(r[8:]) if v}
    # left column cells 0..12, own 13..25, right 26..38; 90 ft behind first; row = round((dY + 90) / 15)
    assert grid == {5: 3, 10: 10, 13 + 9: 2, 26 + 7: 4}
    # lane change right (lane 1 -> 2 at frame 50): 3 while it is within 4 s ahead or behind
    lat6 = rows_of(train, 6)
    np.testing.assert_array_equal(lat6[:, 6], np.where(lat6[:, 2] < 90, 3, 1))
    # braking: mean speed over the next 5 s < 0.8 x the past 3 s (40 -> 10 ft/s at frame 60)
    g = rows_of(train, 7)
    y7 = scene()[6][schema.Y_M].to_numpy() / FT_M + LEN_FT / 2
    expect = []
    for t in g[:, 2].astype(int):
        ub, lb = min(99, t + 50), t - 30
        expect.append(2 if ((y7[ub] - y7[t]) / (ub - t)) / ((y7[t] - y7[lb]) / (t - lb)) < 0.8 else 1)
    np.testing.assert_array_equal(g[:, 7], expect)
    assert set(g[:, 7]) == {1, 2} and (rows_of(train, 1)[:, 7] == 1).all()
    # every vehicle of the split has its whole track in the file, frames included
    tracks = mats["train"]["tracks"]
    assert tracks.shape == (1, 7)
    np.testing.assert_array_equal(tracks[0, 0][0], np.arange(100))
    np.testing.assert_allclose(tracks[0, 0][1:, 40], [18, V * 40], atol=1e-4)
    assert mats["val"]["tracks"][0, 7].shape == (3, 41) and mats["val"]["tracks"][0, 0].shape == (0, 0)


def test_reader_history_and_future_match_the_windows_and_futures_are_masked(tmp_path):
    tracks = write_scene(tmp_path)
    export(tmp_path, tracks)
    derive(tracks, tmp_path / "derived.parquet")
    balance(tmp_path / "derived.parquet", tmp_path / "scen_d.parquet", BalanceConfig(protocol="cslstm"))
    window(tmp_path / "derived.parquet", tmp_path / "scen_d.parquet", tmp_path / "win.parquet")
    batch, index, meta = load_windows(tmp_path / "win.parquet")
    assert meta["protocol"] == "cslstm" and batch.fut_mask is not None
    samples = {}
    for name in ("TrainSet", "ValSet", "TestSet"):
        samples.update(mat_samples(tmp_path / "mat" / f"{name}.mat"))
    assert len(samples) == batch.batch_size == 9 * 68 + 9
    hist, fut, mask = _windows_in_file_frame(batch, index, cos=0.0, sin=1.0, y_sign=-1.0)
    for b, (tid, t0) in enumerate(zip(index[schema.TRACK_ID], index[schema.T0_FRAME])):
        h, f, _ = samples[(1, tid, t0)]
        np.testing.assert_allclose(hist[b], h, atol=2e-3)
        assert mask[b].sum() == len(f) and mask[b, : len(f)].all()  # short futures: the first steps, masked after
        np.testing.assert_allclose(fut[b, : len(f)], f, atol=2e-3)
    # the track of vehicle 1 ends at frame 99: at t0 = 97 one 5 Hz step is left
    b = int(np.flatnonzero((index[schema.TRACK_ID] == 1).to_numpy() & (index[schema.T0_FRAME] == 97).to_numpy())[0])
    assert mask[b].tolist() == [True] + [False] * 24
    assert float(batch.fut_xy[b, 1:].abs().max()) == 0.0


def _windows_in_file_frame(batch, index, cos, sin, y_sign):
    """The target's history / future of xtrack's windows as the .mat has them: (X, Y) ft in the dataset frame
    (X = y_sign (-sin x + cos y), Y = cos x + sin y of source coordinates), relative to t0."""
    origin = np.stack([index["origin_x_m"].to_numpy(), index["origin_y_m"].to_numpy()], 1)
    rot = index[schema.ROT_RAD].to_numpy()
    ys = index[schema.Y_SIGN].to_numpy()

    def to_file(local):
        src = local_to_source(local.astype(np.float64), origin[:, None], rot[:, None], ys[:, None])
        return np.stack([y_sign * (-sin * src[..., 0] + cos * src[..., 1]), cos * src[..., 0] + sin * src[..., 1]],
                        -1) / FT_M

    h = to_file(batch.hist_traj[:, 0, :, :2].numpy())
    f = to_file(batch.fut_xy.numpy())
    ref = h[:, -1:]
    return h - ref, f - ref, batch.fut_mask.numpy()


def test_export_ingest_export_gives_identical_arrays(tmp_path):
    a = export(tmp_path / "a", write_scene(tmp_path))
    (tmp_path / "b").mkdir()
    ingest([tmp_path / "a" / "mat"], "cslstm-mat", tmp_path / "b" / "tracks.parquet")
    b = export(tmp_path / "b", tmp_path / "b" / "tracks.parquet")
    for s in a:
        for var in ("traj", "xtrack_vehicles"):
            np.testing.assert_array_equal(a[s][var], b[s][var])
            assert a[s][var].dtype == b[s][var].dtype
        for var in ("tracks", "xtrack_tracks"):
            assert a[s][var].shape == b[s][var].shape
            for x, y in zip(a[s][var].ravel(), b[s][var].ravel()):
                assert x.dtype == y.dtype
                np.testing.assert_array_equal(x, y)
    tr, meta = io.read_parquet(tmp_path / "b" / "tracks.parquet")
    rec = meta["recordings"]["TrainSet-ds1"]
    assert rec["split_group"] == "train" and rec["attributes"]["cslstm"]["ds_id"] == 1
    # back in metres, centres: vehicle 1 at frame 40 is at x = 18 ft, centre y = front - length / 2
    r = tr.filter((pl.col(schema.TRACK_ID) == 1) & (pl.col(schema.FRAME) == 40)).row(0, named=True)
    assert r[schema.X_M] == pytest.approx(18 * FT_M, abs=1e-5)
    assert r[schema.Y_M] == pytest.approx((V * 40 - LEN_FT / 2) * FT_M, abs=1e-5)
    assert r[schema.LENGTH_M] == pytest.approx(LEN_FT * FT_M) and r[schema.T_S] == pytest.approx(4.0)


def test_a_file_without_xtrack_variables_reads_with_the_lanes_of_its_samples(tmp_path):
    """The shared NGSIM files hold traj and tracks only: lanes come from the samples, sizes are nominal."""
    mats = export(tmp_path, write_scene(tmp_path))
    plain = tmp_path / "plain"
    plain.mkdir()
    for s, name in (("train", "TrainSet"), ("val", "ValSet"), ("test", "TestSet")):
        scipy.io.savemat(plain / f"{name}.mat", {"traj": mats[s]["traj"], "tracks": mats[s]["tracks"]})
    ingest([plain], "cslstm-mat", tmp_path / "t.parquet")
    df, meta = io.read_parquet(tmp_path / "t.parquet")
    assert sorted(meta["recordings"]) == ["TestSet-ds1", "TrainSet-ds1", "ValSet-ds1"]
    six = df.filter(pl.col(schema.TRACK_ID) == 6).sort(schema.FRAME)
    # the lane change at frame 50 survives: sample rows carry their lane, the first 3 s take the nearest lane by X
    np.testing.assert_array_equal(six[schema.LANE_ID].to_numpy(), np.where(np.arange(100) < 50, 1, 2))
    assert (df[schema.LENGTH_M] == 4.5).all() and (df[schema.VEHICLE_CLASS] == "car").all()


def _bad(tmp_path, name, variables):
    p = tmp_path / f"{name}.mat"
    scipy.io.savemat(p, variables)
    return p


def _cell(*arrays):
    c = np.empty((1, len(arrays)), dtype=object)
    for i, a in enumerate(arrays):
        c[0, i] = a
    return c


@pytest.mark.parametrize("case", ["no_traj", "no_tracks", "columns", "frame", "nan", "not_mat", "backwards"])
def test_bad_mat_files_exit_2_with_one_line_and_write_nothing(tmp_path, case):
    row = np.zeros((1, 47), np.float32)
    row[0, :8] = [1, 1, 31, 6, 100, 1, 1, 1]
    track = np.stack([np.arange(40.0), np.full(40, 6.0), np.arange(40.0)]).astype(np.float32)
    good = {"traj": row, "tracks": _cell(track)}
    variables = {
        "no_traj": {"tracks": good["tracks"]},
        "no_tracks": {"traj": row},
        "columns": {"traj": row[:, :40], "tracks": good["tracks"]},
        "frame": {"traj": np.where(np.arange(47) == 2, 77, row), "tracks": good["tracks"]},
        "nan": {"traj": np.where(np.arange(47) == 4, np.nan, row).astype(np.float32), "tracks": good["tracks"]},
        "backwards": {"traj": row, "tracks": _cell(track[:, ::-1].copy())},
    }
    if case == "not_mat":
        p = tmp_path / "TrainSet.mat"
        p.write_text("not a mat file\n")
    else:
        p = _bad(tmp_path, "TrainSet", variables[case])
    out = tmp_path / "tracks.parquet"
    r = CliRunner().invoke(app, ["ingest", str(p), "--format", "cslstm-mat", "--out", str(out)])
    assert r.exit_code == 2, r.output
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {p}") and "Traceback" not in r.output
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def test_highd_variant_25_hz_two_carriageways_and_mirrored_lanes(tmp_path):
    """highD axes (y down), 25 Hz: the lower roadway drives +x (lanes 6, 7 grow to the right of travel), the
    upper one -x (lanes 2, 3 grow to the left: mirrored). Every rule counts seconds: 3 s = 75 frames."""
    f = np.arange(250)
    x = 30.0 * f / 25.0
    parts = [make_tracks("01", 1, f, 10 + x, 20.0, lane=6, driving_dir=0.0),
             make_tracks("01", 2, f, 10 + x, 24.0, lane=7, driving_dir=0.0),
             make_tracks("01", 3, f, 380 - x, 8.0, lane=3, driving_dir=math.pi),
             make_tracks("01", 4, f, 400 - x, np.where(f < 125, 4.0, 8.0), lane=np.where(f < 125, 2, 3),
                         driving_dir=math.pi)]
    tracks = write_tracks(tmp_path / "tracks.parquet", parts, [RecordingMeta("01", 25.0, False, "synthetic")])
    meta = balance(tracks, tmp_path / "scen.parquet", BalanceConfig(protocol="cslstm", split=(1.0, 0.0, 0.0)))
    assert meta["protocol"]["loader"] == {"t_h": 75, "t_f": 125, "d_s": 5}
    assert [(d["ds_id"], d["carriageway"], d["cos"], d["sin"]) for d in meta["protocol"]["datasets"]] == [
        (1, 0, 1.0, 0.0), (2, 1, -1.0, 0.0)]
    export_mat(tracks, tmp_path / "scen.parquet", tmp_path / "mat")
    traj = scipy.io.loadmat(tmp_path / "mat" / "TrainSet.mat")["traj"]
    np.testing.assert_array_equal(rows_of(traj, 1)[:, 2], np.arange(75, 245))  # 3 s back, one 5 Hz step ahead
    assert set(rows_of(traj, 1)[:, 0]) == {1} and set(rows_of(traj, 3)[:, 0]) == {2}
    # lower roadway: lanes as they are, vehicle 2 to the right of 1 (X grows to the right of travel)
    r1, r2 = rows_of(traj, 1)[0], rows_of(traj, 2)[0]
    assert (r1[5], r2[5]) == (6, 7) and r2[3] - r1[3] == pytest.approx(4.0 / FT_M, abs=1e-3)
    # upper roadway (towards -x, y down): right of travel is -y, so highD's lanes 2 (y 4) and 3 (y 8) are
    # the file's 3 and 2, and 4's move from lane 2 to 3 is a move to the left
    r3, r4 = rows_of(traj, 3), rows_of(traj, 4)
    assert r3[0, 5] == 2 and r4[0, 5] == 3 and r4[-1, 5] == 2
    assert r4[0, 3] - r3[0, 3] == pytest.approx(4.0 / FT_M, abs=1e-3)  # 4 (y = 4) right of 3 (y = 8)
    t = r4[:, 2]
    np.testing.assert_array_equal(r4[:, 6], np.where(t < 225, 2, 1))  # the change at 125 is within 4 s = 100 frames
    # 3, 20 m ahead, is in 4's left lane before the change (cell round((65.6 + 90) / 15) = 10), its own after;
    # 1 and 2 are on the other roadway
    assert {int(c): int(v) for c, v in enumerate(r4[0, 8:]) if v} == {10: 3}
    assert {int(c): int(v) for c, v in enumerate(r4[-1, 8:]) if v} == {13 + 10: 3}


def test_protocol_refuses_folds_and_evaluate_refuses_balanced_windows(tmp_path):
    with pytest.raises(InputError, match="--folds"):
        BalanceConfig(protocol="cslstm", folds=5).validate()
    with pytest.raises(InputError, match="--protocol"):
        BalanceConfig(protocol="ngsim").validate()
    with pytest.raises(InputError, match="--cslstm-split"):
        BalanceConfig(protocol="cslstm", cslstm_split="lane").validate()
    BalanceConfig(protocol="cslstm", cslstm_split="groups", folds=5).validate()  # the folds' groups: allowed
    # a source without named split groups (its paper split is by time segment) cannot give whole groups
    tracks = write_scene(tmp_path)
    out = tmp_path / "g.parquet"
    with pytest.raises(InputError, match="split groups"):
        balance(tracks, out, BalanceConfig(protocol="cslstm", cslstm_split="groups"))
    assert not out.exists()
    from xtrack.pipeline.evaluate import resolve_protocol

    with pytest.raises(InputError, match="balanced"):
        resolve_protocol("cslstm", {"protocol": "paper"}, tmp_path / "w.parquet")
    assert resolve_protocol(None, {"protocol": "cslstm"}, tmp_path / "w.parquet") == "cslstm"


def test_export_refuses_scenarios_of_another_table_or_protocol(tmp_path):
    tracks = write_scene(tmp_path)
    derived = tmp_path / "derived.parquet"
    derive(tracks, derived)  # the paper's balance reads derived tables only
    balance(derived, tmp_path / "paper.parquet", BalanceConfig(balance=False, segment_s=9.0, stride_s=1.0))
    with pytest.raises(InputError, match="not a cslstm sample set"):
        export_mat(tracks, tmp_path / "paper.parquet", tmp_path / "m1")
    balance(tracks, tmp_path / "cs.parquet", BalanceConfig(protocol="cslstm"))
    other = write_tracks(tmp_path / "other.parquet", scene()[:5], [RecordingMeta("ngsim-1", 10.0, True, "synthetic")])
    with pytest.raises(InputError, match="content hash"):
        export_mat(other, tmp_path / "cs.parquet", tmp_path / "m2")
    assert not (tmp_path / "m1").exists() and not (tmp_path / "m2").exists()


# ----------------------------------------------------------------------------------------------------
# the 53 shared US-101 scenes
@pytest.fixture(scope="module")
def us101_export(us101_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("us101_cslstm")
    ingest([us101_dir], "commonroad", d / "tracks.parquet", workers=2)
    derive(d / "tracks.parquet", d / "derived.parquet")
    meta = balance(d / "derived.parquet", d / "scen.parquet", BalanceConfig(protocol="cslstm"))
    export_mat(d / "derived.parquet", d / "scen.parquet", d / "mat")
    return d, meta


def test_us101_export_reads_back_as_the_windows_of_the_same_samples(us101_export):
    d, meta = us101_export
    scen = pl.read_parquet(d / "scen.parquet")
    # a map segment's scenes share vehicles: each vehicle id is in one split in all of them
    per = scen.group_by(schema.SPLIT_GROUP, schema.TRACK_ID).agg(pl.col(schema.SPLIT).n_unique())
    assert per[schema.SPLIT].max() == 1
    samples = mat_samples(d / "mat" / "TestSet.mat")
    assert len(samples) == scen.filter(pl.col(schema.SPLIT) == "test").height
    # windows of the test samples of three map segments (the window stage is the slow part)
    keep = scen.filter((pl.col(schema.SPLIT) == "test")
                       & pl.col(schema.SPLIT_GROUP).is_in(["USA_US101-22", "USA_US101-8", "USA_US101-12"]))
    io.write_parquet(keep, d / "scen_test.parquet", io.read_meta(d / "scen.parquet"))
    window(d / "derived.parquet", d / "scen_test.parquet", d / "win.parquet")
    batch, index, _ = load_windows(d / "win.parquet")
    assert batch.batch_size == keep.height > 300
    axes = {ds["ds_id"]: ds for ds in meta["protocol"]["datasets"]}
    ids = keep.select(schema.DS_ID, schema.VEH_ID).to_numpy()
    mask = batch.fut_mask.numpy() if batch.fut_mask is not None else np.ones((batch.batch_size, 25), bool)
    for ds in np.unique(ids[:, 0]):
        rows = np.flatnonzero(ids[:, 0] == ds)
        sub = batch.index(rows)
        h, f, _ = _windows_in_file_frame(sub, index[rows], axes[ds]["cos"], axes[ds]["sin"], -1.0)
        for i, b in enumerate(rows):
            hm, fm, _ = samples[(int(ds), int(ids[b, 1]), int(index[schema.T0_FRAME][int(b)]))]
            np.testing.assert_allclose(h[i], hm, atol=2e-3)
            assert mask[b].sum() == len(fm)
            np.testing.assert_allclose(f[i, : len(fm)], fm, atol=2e-3)


def test_train_predict_evaluate_on_the_literature_sample_set(tmp_path):
    """A learned model trains on masked windows and table L comes first in the report, CV's row first."""
    from xtrack.pipeline.evaluate import evaluate
    from xtrack.pipeline.predict import predict
    from xtrack.pipeline.predict_config import PredictConfig
    from xtrack.pipeline.train import train
    from xtrack.pipeline.train_config import TrainConfig

    tracks = write_scene(tmp_path)
    derive(tracks, tmp_path / "derived.parquet")
    balance(tmp_path / "derived.parquet", tmp_path / "scen.parquet", BalanceConfig(protocol="cslstm", split=(1, 1, 1)))
    window(tmp_path / "derived.parquet", tmp_path / "scen.parquet", tmp_path / "win.parquet")
    train(tmp_path / "win.parquet", tmp_path / "run", TrainConfig(model="x-track", epochs=1, device="cpu"),
          progress=False)
    predict(tmp_path / "win.parquet", tmp_path / "m.parquet", PredictConfig(source=str(tmp_path / "run")))
    predict(tmp_path / "win.parquet", tmp_path / "cv.parquet", PredictConfig(source="cv"))
    report, md = evaluate([tmp_path / "m.parquet", tmp_path / "cv.parquet"], tmp_path / "win.parquet", tmp_path / "r")
    assert report["protocol"] == "cslstm"
    assert md.index("## Table L") < md.index("## Table A")
    table = md[md.index("## Table L"):md.index("## Table A")]
    assert table.index("| cv |") < table.index("| run |")
    cv = next(m for m in report["models"] if m["model"] == "cv")
    # split 1:1:1 by id: train <= round(10 / 3) = 3, val <= round(20 / 3) = 7; test 8 (9 samples, its track ends
    # after frame 60: none reaches 5 s), 9 and 10 (68 each; 5 s ahead exists for t0 30..49)
    assert cv["n_windows"] == 9 + 2 * 68 and cv["n_at"]["5s"] == 2 * 20
    assert all(v is not None and math.isfinite(v) for v in cv["rmse"].values())


def test_viz_draws_a_short_future_up_to_its_last_existing_step(tmp_path):
    """The missing steps of a short future (zeros in the windows) are neither drawn nor scored: the truth
    ends at the track's last frame and the errors average over the existing steps only."""
    from xtrack.pipeline.predict import predict
    from xtrack.pipeline.predict_config import PredictConfig
    from xtrack.viz.config import VizConfig
    from xtrack.viz.notes import errors_m
    from xtrack.viz.scene import load_scene

    tracks = write_scene(tmp_path)
    derive(tracks, tmp_path / "derived.parquet")
    balance(tmp_path / "derived.parquet", tmp_path / "scen.parquet", BalanceConfig(protocol="cslstm", split=(0, 0, 1)))
    window(tmp_path / "derived.parquet", tmp_path / "scen.parquet", tmp_path / "win.parquet")
    predict(tmp_path / "win.parquet", tmp_path / "cv.parquet", PredictConfig(source="cv"))
    scene = load_scene(tmp_path / "win.parquet", [tmp_path / "cv.parquet"],
                       cfg=VizConfig(scenarios=10_000, per_vehicle=10_000))
    ex = scene.fut_exists
    assert (~ex).any() and (scene.fut_len == ex.sum(1)).all()  # the existing steps are a prefix
    b = int(np.argmin(ex.sum(1)))
    truth = scene.truth_xy
    assert np.isnan(truth[b, ex[b].sum():]).all() and np.isfinite(truth[b, : ex[b].sum()]).all()
    ade, fde = errors_m(scene)
    d = np.hypot(*(scene.pred_xy[0, b, : ex[b].sum()] - truth[b, : ex[b].sum()]).T)
    assert ade[0, b] == pytest.approx(d.mean()) and fde[0, b] == pytest.approx(d[-1])
    # the target's drawn future ends at its track's last frame (vehicle 1: frame 99)
    last = scene.vehicles.filter(pl.col(schema.TRACK_ID) == 1)[schema.FRAME].max()
    assert last == 99
