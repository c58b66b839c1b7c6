"""`xtrack crossval`: grouped folds on a small multi-group table built from straight and lane-changing
tracks; every window is tested exactly once, by a fold that did not train on its group."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from test_derive import make_tracks, rec, write_tracks
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.orchestrate import stamps
from xtrack.pipeline import schema
from xtrack.pipeline.derive import derive

RUNNER = CliRunner(env={"COLUMNS": "300"})


def _scene(tmp_path):
    parts, recs = [], []
    frames = np.arange(0, 120)  # 12 s at 10 Hz
    t = frames / 10.0
    for g in range(6):
        rid = f"map{g}_1"
        recs.append(rec(rid, rate=10.0, y_up=True, split_group=f"map{g}"))
        for k in range(3):
            x = 20.0 * t + 30.0 * k
            lane_change = k == 1  # one vehicle per map changes lane to the left (y up, travel +x)
            y = np.where(t < 6.0, 0.0, 3.5) if lane_change else np.zeros_like(t)
            if lane_change:
                y = 3.5 / (1 + np.exp(-(t - 6.0) * 3))  # smooth left change, lane switch at 6 s
            lane = np.where(y > 1.75, 2, 1)
            parts.append(make_tracks(rid, 10 * g + k, frames, x, y, lane=lane, driving_dir=0.0))
    tracks = write_tracks(tmp_path / "tracks.parquet", parts, recs)
    derived = tmp_path / "derived.parquet"
    derive(tracks, derived)
    return derived


def test_every_window_tested_once_by_a_fold_that_never_trained_on_its_group(tmp_path):
    derived = _scene(tmp_path)
    wd = tmp_path / "cv"
    res = RUNNER.invoke(app, ["crossval", str(derived), "--workdir", str(wd), "--folds", "3", "--models", "cv",
                              "--stride-s", "0.5", "--balance-train"])
    assert res.exit_code == 0, res.output
    test_groups, seen = [], []
    for k in range(3):
        s = pl.read_parquet(wd / f"fold{k}" / "scenarios.parquet")
        groups = {sp: set(s.filter(pl.col(schema.SPLIT) == sp)[schema.SPLIT_GROUP]) for sp in schema.SPLITS}
        assert not groups["test"] & groups["train"] and not groups["val"] & groups["train"]
        test_groups += sorted(groups["test"])
        seen.append(s.select(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME).sort(pl.all()))
    assert sorted(test_groups) == [f"map{g}" for g in range(6)]
    # the balanced set is the same in every fold; the merged test windows are exactly that set, once each
    assert all(x.equals(seen[0]) for x in seen)
    merged = pl.read_parquet(wd / "test_windows.parquet")
    keys = merged.select(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME).sort(pl.all())
    assert keys.equals(seen[0])
    assert merged[schema.SCENARIO_ID].to_list() == list(range(merged.height))
    counts = merged.group_by(schema.MANEUVER).len()
    assert counts["len"].n_unique() == 1  # balanced: keep_lane == lane_change_left
    report = json.loads((wd / "report" / "metrics.json").read_text())
    assert json.dumps(report).count('"cv"') >= 1
    pred = pl.read_parquet(wd / "predictions" / "cv.parquet")
    assert pred.height == merged.height * 25


def test_crossval_rejects_too_few_folds(tmp_path):
    derived = _scene(tmp_path)
    res = RUNNER.invoke(app, ["crossval", str(derived), "--workdir", str(tmp_path / "cv"), "--folds", "2",
                              "--models", "cv"])
    assert res.exit_code == 2
    assert "--folds must be 0 (no cross-validation) or >= 3" in res.output
    assert not (tmp_path / "cv" / "fold0").exists()


def test_several_seeds_are_reported_each_and_as_a_spread(tmp_path):
    derived = _scene(tmp_path)
    wd = tmp_path / "cv"
    res = RUNNER.invoke(app, ["crossval", str(derived), "--workdir", str(wd), "--folds", "3", "--models",
                              "x-track-ctx,cv", "--stride-s", "0.5", "--seeds", "0,1", "--epochs", "1", "--min-epoch-steps", "0",
                              "--device", "cpu"])
    assert res.exit_code == 0, res.output
    report = json.loads((wd / "report" / "metrics.json").read_text())
    by = {m["model"]: m for m in report["models"]}
    assert set(by) == {"cv", "x-track-ctx@seed0", "x-track-ctx@seed1"}
    assert (wd / "fold0" / "runs" / "x-track-ctx@seed1" / "best.pt").exists()
    spread = report["seed_spread"]["x-track-ctx"]
    ades = [by[f"x-track-ctx@seed{s}"]["ade"] for s in (0, 1)]
    assert spread["seeds"] == [0, 1]
    assert spread["ade"]["mean"] == pytest.approx(sum(ades) / 2, abs=2e-6)
    assert spread["ade"]["min"] == pytest.approx(min(ades), abs=1e-6)
    assert spread["ade"]["std"] == pytest.approx(abs(ades[0] - ades[1]) / 2**0.5, abs=2e-6)
    assert "Table F: spread over training seeds" in (wd / "report" / "metrics.md").read_text()
    bad = RUNNER.invoke(app, ["crossval", str(derived), "--workdir", str(tmp_path / "cv2"), "--seeds", "0,0"])
    assert bad.exit_code == 2 and "--seeds" in bad.stderr


def test_merge_predictions_keeps_every_mode_in_window_mode_step_order(tmp_path):
    from xtrack.pipeline import io
    from xtrack.pipeline.predictions import merge_predictions as _merge_predictions

    def fold(track: int, seed: int) -> pl.DataFrame:
        rows = [("r", track, 10, mode, (0.7, 0.3)[mode], step, 10 + step, 0.2 * step, float(step), 0.0,
                 float(step), float(mode), "mm") for mode in (0, 1) for step in (1, 2, 3)]
        df = pl.DataFrame(rows, schema=schema.names(schema.PREDICTIONS), orient="row")
        return schema.conform(df, schema.PREDICTIONS).sample(fraction=1.0, shuffle=True, seed=seed)

    paths = []
    for k, track in enumerate((2, 1)):
        paths.append(tmp_path / f"fold{k}.parquet")
        io.write_parquet(fold(track, k), paths[-1], {"stage": "predict"})
    _merge_predictions(paths, tmp_path / "merged.parquet")
    m = pl.read_parquet(tmp_path / "merged.parquet")
    assert m.height == 12
    assert m.select(schema.TRACK_ID, schema.MODE, schema.STEP).rows() == [
        (t, mode, s) for t in (1, 2) for mode in (0, 1) for s in (1, 2, 3)]
    assert m.filter(pl.col(schema.MODE) == 1)[schema.MODE_PROB].unique().to_list() == [0.3]


def test_val_report_scores_every_folds_validation_split_with_that_folds_models(tmp_path):
    """Each fold is validation once: the merged validation windows are the balanced set again, CV scores the
    same on it as on the test folds, and a fold's validation predictions are its own run's."""
    import torch

    from xtrack.pipeline.checkpoint import load_model
    from xtrack.pipeline.windows import load_windows

    derived = _scene(tmp_path)
    wd = tmp_path / "cv"
    res = RUNNER.invoke(app, ["crossval", str(derived), "--workdir", str(wd), "--folds", "3", "--models",
                              "x-track-ctx,cv", "--stride-s", "0.5", "--epochs", "1", "--min-epoch-steps", "0", "--device", "cpu",
                              "--min-val-windows", "1", "--val-report"])
    assert res.exit_code == 0, res.output
    keys = [schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME]
    val = pl.read_parquet(wd / "val_windows.parquet")
    test = pl.read_parquet(wd / "test_windows.parquet")
    assert val[schema.SPLIT].unique().to_list() == ["val"]
    assert val.select(keys).sort(pl.all()).equals(test.select(keys).sort(pl.all()))
    by = {r: {m["model"]: m for m in json.loads((wd / r / "metrics.json").read_text())["models"]}
          for r in ("report", "report_val")}
    assert by["report_val"]["cv"]["ade"] == pytest.approx(by["report"]["cv"]["ade"], abs=1e-9)
    assert by["report_val"]["cv"]["fde"] == pytest.approx(by["report"]["cv"]["fde"], abs=1e-9)
    # fold 0's rows of the merged validation predictions are fold 0's run on fold 0's validation split
    batch, index, _ = load_windows(wd / "fold0" / "windows.parquet", "val")
    with torch.no_grad():
        ref = load_model(wd / "fold0" / "runs" / "x-track-ctx").eval()(batch).xy.double()
    got = (index.select(keys).with_row_index("_i")
           .join(pl.read_parquet(wd / "predictions_val" / "x-track-ctx.parquet"), on=keys)
           .sort("_i", schema.STEP).select(schema.X_LOCAL_M, schema.Y_LOCAL_M).to_numpy())
    assert torch.allclose(torch.from_numpy(got).view(ref.shape), ref, atol=1e-4)
    # every run picked its epoch on >= 1 validation window: the report says it flatters them
    assert "note: fold 0: x-track-ctx" in res.stderr and "flatters it" in res.stderr


def test_cslstm_protocol_trains_on_the_literature_samples_of_each_fold_and_scores_both(tmp_path):
    """--protocol cslstm: each fold's literature samples lie in the split of their map segment in that fold's
    paper split (so no test group is trained on), the learned run trains on them, and both reports exist:
    the paper's on the balanced windows, table L over every literature test sample."""
    derived = _scene(tmp_path)
    wd = tmp_path / "cv"
    res = RUNNER.invoke(app, ["crossval", str(derived), "--workdir", str(wd), "--folds", "3", "--models",
                              "x-track-ctx,cv", "--stride-s", "0.5", "--epochs", "1", "--min-epoch-steps", "0", "--device", "cpu",
                              "--protocol", "cslstm"])
    assert res.exit_code == 0, res.output
    for k in range(3):
        fd = wd / f"fold{k}"
        pap, lit = pl.read_parquet(fd / "scenarios.parquet"), pl.read_parquet(fd / "scenarios_cslstm.parquet")
        of = dict(pap.select(schema.SPLIT_GROUP, schema.SPLIT).unique().iter_rows())
        assert len(of) == 6 and lit.height > pap.height  # every frame with 3 s of history, not balanced anchors
        assert all(of[g] == sp for g, sp in lit.select(schema.SPLIT_GROUP, schema.SPLIT).iter_rows())
        # the run's training windows are the literature's: its stamp names the cslstm windows file
        stamp = json.loads(stamps.stamp_path(fd / "runs" / "x-track-ctx").read_text())
        assert stamp["inputs"] == {"windows": stamps.hash_file(fd / "windows_cslstm.parquet")}
    lit_test = pl.read_parquet(wd / "test_windows_cslstm.parquet")
    n_lit = sum(pl.read_parquet(wd / f"fold{k}" / "scenarios_cslstm.parquet")
                .filter(pl.col(schema.SPLIT) == "test").height for k in range(3))
    assert lit_test.height == n_lit and lit_test[schema.SPLIT].unique().to_list() == ["test"]
    paper = json.loads((wd / "report" / "metrics.json").read_text())
    lit_report = json.loads((wd / "report_cslstm" / "metrics.json").read_text())
    assert {m["model"] for m in paper["models"]} == {m["model"] for m in lit_report["models"]} == {"x-track-ctx", "cv"}
    assert (paper["protocol"], lit_report["protocol"]) == ("paper", "cslstm")  # table L on the literature's
    pred = pl.read_parquet(wd / "predictions_cslstm" / "cv.parquet")
    assert pred.select(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME).unique().height == n_lit
