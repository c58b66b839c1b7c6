"""End to end: tracks -> derive -> (scenarios) -> window -> train -> predict -> evaluate, through the CLI.

The fixture is a synthetic y-up recording (10 Hz) on a road rotated by 0.4 rad, eight vehicles with
constant acceleration, two of them changing lanes, run through the real derive / balance / window
stages: 40 windows (25 train, 10 val, 5 test).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io, schema
from xtrack.pipeline.balance import BalanceConfig, balance
from xtrack.pipeline.derive import derive
from xtrack.pipeline.schema import RecordingMeta
from xtrack.pipeline.train import METRICS_FILE, RUN_METRICS
from xtrack.pipeline.window import window
from xtrack.pipeline.windows import load_windows

RATE = 10.0
ROT = 0.4
REC = "r1"
runner = CliRunner(env={"COLUMNS": "300"})
# X-TRACK with plain LSTM encoder/decoder: same kinematic layer and outputs, several times faster on CPU
MODEL = "x-track-lstm-lstm"


def _tracks() -> pl.DataFrame:
    """Eight vehicles of 10 s each, one after the other (so each is its own 10 s split group); positions
    in a y-up source frame whose road runs at ROT rad. Vehicles 4 and 6 change lanes to the left."""
    parts = []
    for k in range(8):
        frames = np.arange(100 * k, 100 * k + 100, dtype=np.int64)
        t = (frames - frames[0]) / RATE
        v0, a = 20.0 + k, (-1) ** k * 0.3
        s = 10.0 * k + v0 * t + 0.5 * a * t**2
        lane = 1 + k % 2
        lat = np.full_like(t, -3.7 * (lane - 1))  # +lat = left of travel (y-up); lane 2 is right of lane 1
        lane_id = np.full(t.size, lane, dtype=np.int32)
        if k in (3, 5):  # smooth lane change from lane 2 to lane 1 around t = 6 s
            lat = lat + 3.7 / (1 + np.exp(-(t - 6.0) * 2.0))
            lane_id = np.where(lat > -3.7 / 2, 1, 2).astype(np.int32)
        x = s * math.cos(ROT) - lat * math.sin(ROT)
        y = s * math.sin(ROT) + lat * math.cos(ROT)
        n = frames.size
        cols = {
            schema.RECORDING_ID: [REC] * n, schema.TRACK_ID: np.full(n, k + 1), schema.FRAME: frames,
            schema.T_S: frames / RATE, schema.X_M: x, schema.Y_M: y,
            schema.VX_MPS: [None] * n, schema.VY_MPS: [None] * n, schema.AX_MPS2: [None] * n,
            schema.AY_MPS2: [None] * n, schema.LENGTH_M: np.full(n, 4.5), schema.WIDTH_M: np.full(n, 1.8),
            schema.VEHICLE_CLASS: ["car"] * n, schema.LANE_ID: lane_id, schema.DRIVING_DIR_RAD: np.full(n, ROT),
        }
        for c in schema.NEIGHBOUR_COLUMNS:
            cols[c] = [None] * n
        parts.append(schema.conform(pl.DataFrame(cols, strict=False), schema.TRACKS))
    return pl.concat(parts)


def build_windows(d: Path) -> Path:
    """The fixture's tracks through ingest-format Parquet, derive, balance and window in folder ``d``;
    returns ``d / "windows.parquet"`` (also used by test_distributed, test_cuda and bench/gpu_check.sh)."""
    recs = {REC: RecordingMeta(REC, RATE, True, "synthetic").to_json()}
    io.write_parquet(_tracks(), d / "tracks.parquet", {"stage": "ingest", "config": {}, "recordings": recs,
                                                       "inputs": {}})
    derive(d / "tracks.parquet", d / "derived.parquet")
    balance(d / "derived.parquet", d / "scenarios.parquet",
            BalanceConfig(segment_s=10.0, stride_s=0.4, balance=False, split=(5.0, 2.0, 1.0)))
    window(d / "derived.parquet", d / "scenarios.parquet", d / "windows.parquet")
    return d / "windows.parquet"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("e2e")
    tracks = _tracks()
    build_windows(d)
    _, idx, _ = load_windows(d / "windows.parquet")
    counts = dict(idx.group_by(schema.SPLIT).len().iter_rows())
    assert counts == {"train": 25, "val": 10, "test": 5}  # 5 anchors per vehicle, whole vehicles per split
    return {"dir": d, "windows": d / "windows.parquet", "tracks": tracks}


def _ok(args: list[str]):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r


def _fails(args: list[str], needle: str, out: Path):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 2, r.output
    assert needle in r.stderr, r.stderr
    assert "Traceback" not in r.output
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()
    return r


def _train(data, name: str, *extra) -> Path:
    out = data["dir"] / "runs" / name
    _ok(["train", data["windows"], "--model", MODEL, "--out", out, "--epochs", 1, "--batch-size", 32,
         "--device", "cpu", *extra])
    return out


@pytest.fixture(scope="module")
def run_a(data) -> Path:
    return _train(data, "a")


def test_train_writes_checkpoints_loadable_weights_only(data, run_a):
    for f in ("best.pt", "last.pt"):
        ck = torch.load(run_a / f, weights_only=True)
        assert set(ck) >= {"state_dict", "config", "epoch", "optimizer", "metrics", "rng"}
        assert ck["config"]["arch"] == "xnet" and ck["epoch"] == 1
        assert "traj_mean" in ck["state_dict"]  # normalisation travels inside the state dict
    m, meta = io.read_parquet(run_a / METRICS_FILE)
    assert m.columns == [c.name for c in RUN_METRICS] and m.height == 1
    assert meta["stage"] == "train"
    cfg = json.loads((run_a / "train_config.json").read_text())
    assert cfg["train"]["model"] == MODEL and cfg["train"]["batch_size"] == 32
    # normalisation fitted on the train split only
    train_b, _, _ = load_windows(data["windows"], "train")
    sd = torch.load(run_a / "best.pt", weights_only=True)["state_dict"]
    mask = train_b.hist_mask & ~train_b.slot_ghost[:, :, None]
    assert torch.allclose(sd["kin_mean"], train_b.hist_kin[mask].mean(0), atol=1e-5)


def test_predict_contract_and_source_coordinates(data, run_a):
    out = data["dir"] / "pred_a.parquet"
    _ok(["predict", run_a, data["windows"], "--out", out])
    df, meta = io.read_parquet(out)
    assert df.columns[: len(schema.PREDICTIONS)] == schema.names(schema.PREDICTIONS)
    assert {schema.A_LON_MPS2, schema.YAW_RATE_RPS} <= set(df.columns)  # X-TRACK outputs controls
    assert df.height == 5 * 25 and set(df[schema.MODEL]) == {"a"}
    # single-mode contract: every row is mode 0 with probability 1
    assert df[schema.MODE].unique().to_list() == [0] and df[schema.MODE_PROB].unique().to_list() == [1.0]
    assert meta["stage"] == "predict" and meta["split"] == "test" and meta["windows"] == io.hash_file(data["windows"])
    assert df[schema.STEP].min() == 1 and df[schema.STEP].max() == 25
    assert np.allclose(df[schema.T_S].to_numpy(), df[schema.STEP].to_numpy() * 0.2)
    # frame = t0 + 2 * step at 10 Hz -> 5 Hz
    assert (df[schema.FRAME] == df[schema.T0_FRAME] + 2 * df[schema.STEP]).all()

    # independent check of the source transform: the distance to the raw source track at that frame
    # must equal the local-frame distance to fut_xy (rigid transform, possibly mirrored)
    b, idx, _ = load_windows(data["windows"], "test")
    tr = data["tracks"].select(schema.TRACK_ID, schema.FRAME, schema.X_M, schema.Y_M)
    j = df.join(tr, on=[schema.TRACK_ID, schema.FRAME], suffix="_true").sort(schema.TRACK_ID, schema.T0_FRAME,
                                                                             schema.STEP)
    d_src = np.hypot(j[schema.X_M] - j[f"{schema.X_M}_true"], j[schema.Y_M] - j[f"{schema.Y_M}_true"])
    order = idx.with_row_index("i").sort(schema.TRACK_ID, schema.T0_FRAME)["i"].to_numpy()
    fut = b.fut_xy.numpy()[order].reshape(-1, 2)
    d_loc = np.hypot(j[schema.X_LOCAL_M] - fut[:, 0], j[schema.Y_LOCAL_M] - fut[:, 1])
    assert np.allclose(d_src, d_loc, atol=1e-3)
    # and by hand for one row: y-up source, so local +y (right of travel) is -normal of the road
    r = df.row(7, named=True)
    w = idx.filter((pl.col(schema.TRACK_ID) == r[schema.TRACK_ID]) & (pl.col(schema.T0_FRAME) == r[schema.T0_FRAME]))
    ox, oy = w["origin_x_m"][0], w["origin_y_m"][0]
    lx, ly = r[schema.X_LOCAL_M], r[schema.Y_LOCAL_M]
    assert r[schema.X_M] == pytest.approx(ox + lx * math.cos(ROT) + ly * math.sin(ROT), abs=1e-6)
    assert r[schema.Y_M] == pytest.approx(oy + lx * math.sin(ROT) - ly * math.cos(ROT), abs=1e-6)


def test_evaluate_baselines_and_run_hand_checked(data, run_a):
    d = data["dir"]
    preds = []
    for name in ("cv", "ctra"):
        p = d / f"pred_{name}.parquet"
        _ok(["predict", name, data["windows"], "--out", p, "--split", "all"])
        preds.append(p)
    pa = d / "pred_a2.parquet"
    _ok(["predict", run_a, data["windows"], "--out", pa, "--name", "xt", "--split", "all"])
    out = d / "report"
    r = _ok(["evaluate", *preds, pa, "--windows", data["windows"], "--out", out])
    assert "Table A" in r.stdout and "Table B" in r.stdout
    rep = json.loads((out / "metrics.json").read_text())
    assert [m["model"] for m in rep["models"]] == ["ctra", "cv", "xt"]
    assert rep["same_window_set"] is True
    assert (out / "rmse_vs_horizon.png").stat().st_size > 1000
    md = (out / "metrics.md").read_text()
    assert "| Horizon (s) | ctra | cv | xt |" in md
    # CV ADE / FDE / RMSE(1 s) by hand from the predictions and the windows' ground truth
    cv = pl.read_parquet(preds[0]).sort(schema.TRACK_ID, schema.T0_FRAME, schema.STEP)
    b, idx, _ = load_windows(data["windows"])
    order = idx.with_row_index("i").sort(schema.TRACK_ID, schema.T0_FRAME)["i"].to_numpy()
    fut = b.fut_xy.numpy().astype(np.float64)[order]
    err = np.hypot(cv[schema.X_LOCAL_M].to_numpy().reshape(-1, 25) - fut[..., 0],
                   cv[schema.Y_LOCAL_M].to_numpy().reshape(-1, 25) - fut[..., 1])
    m = rep["models"][1]
    assert m["n_windows"] == 40
    assert m["ade"] == pytest.approx(err.mean(), abs=2e-6)
    assert m["fde"] == pytest.approx(err[:, -1].mean(), abs=2e-6)
    assert m["rmse"]["1s"] == pytest.approx(np.sqrt((err[:, 4] ** 2).mean()), abs=2e-6)
    man = idx[schema.MANEUVER].to_numpy()[order]
    lcl = man == schema.LANE_CHANGE_LEFT
    assert m["per_maneuver"][schema.LANE_CHANGE_LEFT]["n"] == lcl.sum() > 0
    assert m["per_maneuver"][schema.LANE_CHANGE_LEFT]["ade"] == pytest.approx(err[lcl].mean(), abs=2e-6)
    assert m["per_maneuver"][schema.LANE_CHANGE_RIGHT]["ade"] is None  # no such windows
    # the smooth synthetic tracks are physically feasible under CV
    assert m["feasibility"]["infeasible_share"] == 0.0


def test_same_seed_gives_identical_metrics_json(data, run_a):
    run_b = _train(data, "b")
    reports = []
    for run in (run_a, run_b):
        p = data["dir"] / f"det_{run.name}.parquet"
        _ok(["predict", run, data["windows"], "--out", p, "--name", "xt", "--split", "all"])
        out = data["dir"] / f"det_report_{run.name}"
        _ok(["evaluate", p, "--windows", data["windows"], "--out", out])
        reports.append((out / "metrics.json").read_bytes())
    assert reports[0] == reports[1]
    assert json.loads(reports[0])["models"][0]["n_windows"] == 40


def test_resume_equals_uninterrupted(data, run_a):
    full = data["dir"] / "runs" / "full2"
    _ok(["train", data["windows"], "--model", MODEL, "--out", full, "--epochs", 2, "--batch-size", 32,
         "--device", "cpu"])
    part = data["dir"] / "runs" / "part"
    shutil.copytree(run_a, part)
    _ok(["train", data["windows"], "--out", part, "--epochs", 2, "--resume"])
    a = torch.load(full / "last.pt", weights_only=True)
    b = torch.load(part / "last.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    ma = pl.read_parquet(full / METRICS_FILE)
    mb = pl.read_parquet(part / METRICS_FILE)
    assert ma["val_ade"].to_list() == mb["val_ade"].to_list()
    assert ma["train_loss"].to_list() == mb["train_loss"].to_list()
    # a resumed run must keep its trajectory-defining options
    r = runner.invoke(app, ["train", str(data["windows"]), "--out", str(part), "--epochs", "3", "--lr", "0.5",
                            "--resume"])
    assert r.exit_code == 2 and "differs from the run being resumed" in r.stderr


def test_resume_on_another_windows_file_needs_allow_other_data(data, run_a, tmp_path):
    """--resume on other data would claim epochs the run never trained on it: exit 2, run untouched."""
    from xtrack.pipeline.window import WindowConfig

    run = tmp_path / "run"
    shutil.copytree(run_a, run)
    other = tmp_path / "windows_mask.parquet"
    window(data["dir"] / "derived.parquet", data["dir"] / "scenarios.parquet", other, WindowConfig(neighbours="mask"))
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    r = runner.invoke(app, ["train", str(other), "--out", str(run), "--resume", "--epochs", "2"])
    assert r.exit_code == 2 and "is not the windows file" in r.stderr and "--allow-other-data" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    _ok(["train", other, "--out", run, "--resume", "--epochs", "2", "--allow-other-data"])
    cfg = json.loads((run / "train_config.json").read_text())
    assert cfg["inputs"]["windows"] == io.hash_file(other)
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 2


def test_max_minutes_stops_cleanly_says_so_records_it_and_the_report_marks_it(data):
    """A run the wall-clock cap ends: one line on stderr with the epoch reached of the planned ones, a
    ``time_cap`` record in train_config.json, carried by predict into the predictions and marked in every
    table of the report; the few-validation-windows warning says only what is true of such a run."""
    out = data["dir"] / "runs" / "short"
    # 10 val windows < --min-val-windows 50: no early stopping, best.pt = the last epoch trained
    r = _ok(["train", data["windows"], "--model", MODEL, "--out", out, "--epochs", 5, "--batch-size", 4,
             "--max-minutes", 0, "--min-val-windows", 50, "--device", "cpu"])
    assert "max_minutes" in r.stdout
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["epoch"] == 1 and ck["stop_reason"] == "max_minutes"
    assert (out / "best.pt").exists()
    few = [ln for ln in r.stderr.splitlines() if "too few to pick an epoch" in ln]
    assert len(few) == 1 and "10 val windows (< 50)" in few[0] and "best.pt is the last epoch trained" in few[0]
    assert "all 5 epochs" not in r.stderr  # the old warning promised epochs the cap then did not train
    capped = [ln for ln in r.stderr.splitlines() if "wall-clock cap" in ln]
    # the cap (0 minutes) is checked before every mini-batch but the first: epoch 1 ran 1 of its 7 steps
    assert capped == [f"warning: {out}: the wall-clock cap (max_minutes 0) stopped training at epoch 1 of 5 "
                      "(step 1 of 35), so the result depends on this machine's speed; best.pt is epoch 1 (the "
                      "last trained)"]
    rec = json.loads((out / "train_config.json").read_text())
    assert rec["time_cap"] == {"max_minutes": 0.0, "epoch": 1, "epochs": 5, "steps": 1, "planned_steps": 35}

    pred = data["dir"] / "pred_short.parquet"
    _ok(["predict", out, data["windows"], "--out", pred])
    assert io.read_meta(pred)["source"]["time_cap"] == rec["time_cap"]
    _ok(["predict", "cv", data["windows"], "--out", data["dir"] / "pred_cv_short.parquet"])
    rep = data["dir"] / "rep_short"
    r = _ok(["evaluate", pred, data["dir"] / "pred_cv_short.parquet", "--windows", data["windows"], "--out", rep])
    rows = {m["model"]: m for m in json.loads((rep / "metrics.json").read_text())["models"]}
    assert rows["short"]["time_cap"] == rec["time_cap"] and "time_cap" not in rows["cv"]
    md = (rep / "metrics.md").read_text()
    assert r.stdout.strip() == md.strip()
    assert md.count("**Warning:** short (time-capped): the wall-clock cap (max_minutes 0) stopped training at "
                    "epoch 1 of 5") == 1
    table_b = md.split("## Table B")[1].split("##")[0]
    assert "| short (time-capped) |" in table_b and "| cv |" in table_b and "| short |" not in table_b


def test_a_cap_that_passes_after_the_last_epoch_stops_nothing(data):
    """The cap is checked between epochs too; one that passes after the last epoch ended nothing, so the
    run records no time cap."""
    out = data["dir"] / "runs" / "fits"
    r = _ok(["train", data["windows"], "--model", MODEL, "--out", out, "--epochs", 1, "--batch-size", 32,
             "--max-minutes", 0, "--device", "cpu"])  # one epoch of one step: the cap is never checked inside
    assert "wall-clock cap" not in r.stderr and "stop: epochs" in r.stdout
    assert "time_cap" not in json.loads((out / "train_config.json").read_text())


def test_bad_inputs_exit_2_and_write_nothing(data, run_a):
    d = data["dir"]
    w = data["windows"]
    _fails(["train", w, "--model", "no-such-model", "--out", d / "runs" / "bad"], "unknown model preset", d / "runs" / "bad")
    _fails(["train", w, "--out", d / "runs" / "nores", "--resume"], "nothing to resume", d / "runs" / "nores")
    _fails(["train", d / "missing.parquet", "--out", d / "runs" / "nofile"], "file not found", d / "runs" / "nofile")
    r = _fails(["predict", d / "no_such_run", w, "--out", d / "p_bad.parquet"], "no such run, checkpoint or model",
               d / "p_bad.parquet")
    # every valid source is named: the presets (to train first), the shipped model, the physics baselines
    words = set(r.stderr.replace("(", " ").replace(")", " ").replace(",", " ").replace(":", " ").split())
    assert {"x-track", "x-traj", "cs-lstm", "x-track-ctx", "'pretrained'", "cv", "ca", "ctra"} <= words
    r = _fails(["predict", "x-track", w, "--out", d / "p_bad.parquet"], "x-track: a model preset, not a trained run",
               d / "p_bad.parquet")
    (d / "empty_run").mkdir()
    _fails(["predict", d / "empty_run", w, "--out", d / "p_bad.parquet"], "best.pt missing", d / "p_bad.parquet")
    # predictions for windows that are not in the windows file
    good = d / "pred_cv_bad_src.parquet"
    _ok(["predict", "cv", w, "--out", good])
    df, meta = io.read_parquet(good)
    bad = d / "pred_orphan.parquet"
    io.write_parquet(df.with_columns(pl.col(schema.T0_FRAME) + 1), bad, meta)
    r = _fails(["evaluate", bad, "--windows", w, "--out", d / "rep_bad"], "have no window", d / "rep_bad")
    assert str(bad) in r.stderr
    # the already-used run directory is not overwritten without --resume
    r = runner.invoke(app, ["train", str(w), "--out", str(run_a), "--epochs", "1"])
    assert r.exit_code == 2 and "already holds a run" in r.stderr


def test_different_window_sets_warn_but_evaluate(data):
    d = data["dir"]
    pv = d / "pred_ca_val.parquet"
    pt = d / "pred_cv_test.parquet"
    _ok(["predict", "ca", data["windows"], "--out", pv, "--split", "val"])
    _ok(["predict", "cv", data["windows"], "--out", pt])
    r = _ok(["evaluate", pv, pt, "--windows", data["windows"], "--out", d / "rep_mixed"])
    assert "different window sets" in r.stderr
    rep = json.loads((d / "rep_mixed" / "metrics.json").read_text())
    assert rep["same_window_set"] is False
    assert {m["model"]: m["n_windows"] for m in rep["models"]} == {"ca": 10, "cv": 5}


# ----------------------------------------------------------------------------------------------------
# Multi-modal: train --modes, the predictions contract with modes, evaluate's multi-modal metrics.
@pytest.fixture(scope="module")
def run_modes(data) -> dict[str, Path]:
    return {"free": _train(data, "mm", "--modes", 3), "maneuver": _train(data, "man", "--mode-kind", "maneuver")}


def _by_window(df: pl.DataFrame) -> pl.DataFrame:
    return df.group_by(schema.TRACK_ID, schema.T0_FRAME, schema.MODE).agg(
        pl.col(schema.MODE_PROB).first(), pl.col(schema.MODE_PROB).n_unique().alias("n_prob"), pl.len().alias("n"))


def test_train_modes_records_the_multi_modal_model(run_modes):
    from xtrack.model.registry import preset

    cfg = json.loads((run_modes["free"] / "train_config.json").read_text())
    assert cfg["train"]["modes"] == 3 and cfg["model"]["modes"] == 3 and cfg["model"]["mode_kind"] == "free"
    assert torch.load(run_modes["free"] / "best.pt", weights_only=True)["config"]["modes"] == 3
    # --mode-kind maneuver implies its 6 modes; the preset itself stays the paper's single-mode model
    cfg = json.loads((run_modes["maneuver"] / "train_config.json").read_text())
    assert (cfg["model"]["modes"], cfg["model"]["mode_kind"]) == (6, "maneuver")
    assert preset(MODEL).modes == 1


def test_predict_writes_every_mode_most_likely_first(data, run_modes):
    out = data["dir"] / "pred_mm.parquet"
    _ok(["predict", run_modes["free"], data["windows"], "--out", out, "--split", "all"])
    df, _ = io.read_parquet(out)
    assert df.height == 40 * 3 * 25
    w = _by_window(df)
    assert (w["n"] == 25).all() and (w["n_prob"] == 1).all()  # one probability per (window, mode)
    per = w.group_by(schema.TRACK_ID, schema.T0_FRAME).agg(
        pl.col(schema.MODE_PROB).sum().alias("total"), pl.col(schema.MODE).sort().alias("modes"),
        pl.col(schema.MODE_PROB).sort_by(schema.MODE).alias("p"))
    assert np.allclose(per["total"].to_numpy(), 1.0, atol=1e-12, rtol=0)  # sums to 1 per window
    assert all(m == [0, 1, 2] for m in per["modes"].to_list())
    assert all(all(a >= b for a, b in zip(p, p[1:])) for p in per["p"].to_list())  # most likely first
    assert (df[schema.SCALE_X_LOCAL_M] > 0).all() and (df[schema.SCALE_Y_LOCAL_M] > 0).all()
    # every mode's controls within the bounds; mode 0 is the model's point forecast
    assert (df[schema.A_LON_MPS2].abs() <= schema.A_LON_MAX_MPS2).all()
    assert (df[schema.YAW_RATE_RPS].abs() <= schema.YAW_RATE_MAX_RPS).all()
    from xtrack.pipeline.checkpoint import load_model

    b, idx, _ = load_windows(data["windows"])
    model = load_model(run_modes["free"])
    with torch.no_grad():
        xy = model(b).xy.numpy()
    order = idx.with_row_index("i").sort(schema.TRACK_ID, schema.T0_FRAME)["i"].to_numpy()
    m0 = df.filter(pl.col(schema.MODE) == 0).sort(schema.TRACK_ID, schema.T0_FRAME, schema.STEP)
    assert np.allclose(m0[schema.X_LOCAL_M].to_numpy().reshape(-1, 25), xy[order, :, 0], atol=1e-4)


def test_evaluate_scores_mode_0_and_every_mode(data, run_modes):
    d = data["dir"]
    paths = {}
    for kind, run in run_modes.items():
        paths[kind] = d / f"pred_{kind}_all.parquet"
        _ok(["predict", run, data["windows"], "--out", paths[kind], "--name", kind, "--split", "all"])
    cv = d / "pred_cv_modes.parquet"
    _ok(["predict", "cv", data["windows"], "--out", cv, "--split", "all"])
    out = d / "report_modes"
    r = _ok(["evaluate", cv, *paths.values(), "--windows", data["windows"], "--out", out])
    assert "Table M" in r.stdout and (out / "reliability.png").stat().st_size > 1000
    rep = {m["model"]: m for m in json.loads((out / "metrics.json").read_text())["models"]}
    assert (rep["cv"]["modes"], rep["free"]["modes"], rep["maneuver"]["modes"]) == (1, 3, 6)
    assert rep["cv"]["min_ade"] == rep["cv"]["ade"] and "reliability" not in rep["cv"]
    # the point metrics are mode 0's: evaluating mode 0 alone as a single-mode file gives the same ADE
    df, meta = io.read_parquet(paths["free"])
    only0 = d / "pred_free_mode0.parquet"
    io.write_parquet(df.filter(pl.col(schema.MODE) == 0).with_columns(pl.lit(1.0).alias(schema.MODE_PROB),
                                                                      pl.lit("free0").alias(schema.MODEL)), only0, meta)
    _ok(["evaluate", only0, "--windows", data["windows"], "--out", d / "report_mode0"])
    m0 = json.loads((d / "report_mode0" / "metrics.json").read_text())["models"][0]
    for k in ("ade", "fde"):
        assert rep["free"][k] == m0[k]
    assert rep["free"]["min_ade"] <= rep["free"]["ade"] and rep["free"]["min_fde"] <= rep["free"]["fde"]
    assert rep["free"]["nll"] is not None and rep["free"].get("maneuver_brier") is None
    assert "modes" in rep["free"]["reliability"] and "maneuver" not in rep["free"]["reliability"]
    # maneuver-conditioned modes give a maneuver probability: its Brier score and the class-frequency one
    man = rep["maneuver"]
    assert 0.0 <= man["maneuver_brier"] <= 2.0 and man["maneuver_brier_climatology"] is not None
    assert sum(man["reliability"]["maneuver"]["n"]) == 40 * 3  # every window and class
    df, _ = io.read_parquet(paths["maneuver"])
    kinds = df.group_by(schema.TRACK_ID, schema.T0_FRAME).agg(
        pl.struct(schema.MODE_MANEUVER, schema.MODE_BRAKING).unique().len().alias("n"))
    assert (kinds["n"] == 6).all()  # each window: the 6 (lateral, braking) modes


def test_bad_mode_options_and_probabilities_exit_2(data, run_modes):
    d, w = data["dir"], data["windows"]
    _fails(["train", w, "--model", "x-traj", "--modes", 3, "--out", d / "runs" / "bad_traj"],
           "kinematic layer", d / "runs" / "bad_traj")
    _fails(["train", w, "--model", MODEL, "--mode-kind", "maneuver", "--modes", 4, "--out", d / "runs" / "bad_k"],
           "6 modes", d / "runs" / "bad_k")
    _fails(["train", w, "--model", MODEL, "--modes", 0, "--out", d / "runs" / "bad_0"], "out of range",
           d / "runs" / "bad_0")
    src = d / "pred_free_all.parquet"
    if not src.exists():
        _ok(["predict", run_modes["free"], w, "--out", src, "--name", "free", "--split", "all"])
    df, meta = io.read_parquet(src)
    for name, bad_df, needle in (
        ("sum", df.with_columns(pl.col(schema.MODE_PROB) * 0.9), "do not sum to 1"),
        ("order", df.with_columns((2 - pl.col(schema.MODE)).alias(schema.MODE)), "most likely first"),
        ("gap", df.filter(pl.col(schema.MODE) != 1), "incomplete predictions"),
    ):
        bad = d / f"pred_bad_{name}.parquet"
        io.write_parquet(bad_df, bad, meta)
        _fails(["evaluate", bad, "--windows", w, "--out", d / f"rep_bad_{name}"], needle, d / f"rep_bad_{name}")
