"""The scripts behind the published figures, on small data: docs/figures.py (RMSE vs horizon: the README's
models, ablations apart, distinct colours, legend outside, y-axis fitted, outliers marked) on a hand-made
report and on a real one from the pipeline."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import matplotlib.image
import numpy as np
import polars as pl
import pytest

from xtrack.pipeline.evaluate import evaluate, fitted_top, plot_rmse
from xtrack.pipeline.palette import FIXED, PALETTE, model_colors

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, DOCS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _report(rmse_5s: dict[str, float]) -> dict:
    """A report whose models' RMSE grows linearly to ``rmse_5s`` at 5 s (the fields plot_rmse reads)."""
    hs = [1, 2, 3, 4, 5]
    return {"horizons_s": hs, "models": [{"model": m, "rmse": {f"{h}s": v * h / 5 for h in hs}}
                                         for m, v in rmse_5s.items()]}


def test_fitted_top_ignores_an_outlier_series():
    # last values 3, 4, 40: median 4, so 40 > 2.5 x 4 sets no axis; the rest peak at 4
    assert fitted_top([[1, 2, 3], [1, 2, 4], [5, 20, 40]]) == pytest.approx(1.08 * 4)
    assert fitted_top([[1, 2, 3], [np.nan, np.nan, np.nan]]) == pytest.approx(1.08 * 3)
    assert fitted_top([]) == 1.0


def test_readme_figure_and_ablations_figure(tmp_path):
    rmse = {"x-track-ctx": 2.4, "x-track": 3.4, "x-traj": 3.6, "cv": 4.6, "ca": 6.0, "ctra": 6.9, "cs-lstm": 35.6,
            "cs-lstm-cv": 3.9, "x-track-ctx@seed0": 2.4, "x-track-lstm-lstm": 3.7, "x-track-rel": 3.5,
            "x-track-ctx-noint": 2.6}
    rep = _report({k: v for k, v in rmse.items() if k != "x-track-ctx"})  # x-track-ctx comes as its seed 0
    rep["models"].append({"model": "x-track-ctx@seed1", "rmse": {f"{h}s": 9.0 for h in rep["horizons_s"]}})
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(rep))
    figs = _script("figures")
    out = tmp_path / "img" / "rmse.png"
    out.parent.mkdir()
    assert figs.main([str(path), "--out", str(out), "--title", "test"]) == 0
    drawn = figs.figures(path, out, "test")
    main, abl = drawn[out], drawn[tmp_path / "img" / "rmse_ablations.png"]
    # the README's models only, in the README table's order (seed 0 under the model's name)
    assert main["models"] == [m for m in FIXED if m in {"x-track-ctx", "x-track", "x-traj", "cv", "ca", "ctra",
                                                          "cs-lstm", "cs-lstm-cv"}]
    assert abl["models"] == ["x-track", "x-track-ctx", "cv", "x-track-ctx-noint", "x-track-lstm-lstm", "x-track-rel"]
    for d in (main, abl):
        assert len(set(d["colors"].values())) == len(d["models"])  # one colour each
    # a model keeps its colour in both figures, and it is its palette slot
    for m in ("x-track", "x-track-ctx", "cv"):
        assert main["colors"][m] == abl["colors"][m] == PALETTE[FIXED.index(m)]
    # the original-output baseline (35.6 m) sets no axis: it is marked beyond the top instead
    assert main["ylim"][1] == pytest.approx(1.08 * 6.9) and main["beyond"] == {
        "cs-lstm": [(h, pytest.approx(35.6 * h / 5)) for h in (2, 3, 4, 5)]}
    assert abl["beyond"] == {} and abl["ylim"][1] == pytest.approx(1.08 * 4.6)
    for png in drawn:
        img = matplotlib.image.imread(png)
        assert img.shape[1] > img.shape[0] and img.std() > 0.05  # a landscape figure, not a blank page


def test_figures_of_a_real_report(stage_artifacts, tmp_path):
    a = stage_artifacts
    report, _ = evaluate([a["cv"], a["pred"]], a["windows"], tmp_path / "report")
    out = tmp_path / "rmse.png"
    drawn = _script("figures").figures(tmp_path / "report" / "metrics.json", out)
    # cv is a README model; the fixture's run (named after its directory) is drawn with the ablations
    assert drawn[out]["models"] == ["cv"]
    assert drawn[tmp_path / "rmse_ablations.png"]["models"] == ["cv", "run"]
    assert drawn[tmp_path / "rmse_ablations.png"]["colors"] == model_colors(["cv", "run"])
    # evaluate's own figure: every model, the same colours
    assert plot_rmse(report, tmp_path / "all.png")["colors"] == model_colors(["cv", "run"])


# ----------------------------------------------------------------------------------------------------
# docs/render_screenshot.py: the Rerun screenshots (demo.png, modes.png), headless.
def test_render_screenshot_of_a_small_recording(stage_artifacts, tmp_path):
    shot = _script("render_screenshot")
    if shot.missing_packages() or shot.rerun_executable() is None:
        pytest.skip("headless rendering needs Debian's mesa-vulkan-drivers and libvulkan1 and the rerun viewer")
    from typer.testing import CliRunner

    from xtrack.cli.main import app
    from xtrack.viz.scene import load_scene

    a = stage_artifacts
    rrd = tmp_path / "v.rrd"
    r = CliRunner().invoke(app, ["viz", "--windows", str(a["windows"]), "--predictions", str(a["cv"]),
                                 "--predictions", str(a["pred"]), "--out", str(rrd)])
    assert r.exit_code == 0, r.output
    track = int(load_scene(a["windows"], [a["cv"], a["pred"]]).track_ids.max())  # not the first tab
    png = tmp_path / "shot.png"
    assert shot.main([str(rrd), "--out", str(png), "--size", "640x400", "--track", str(track), "--port", "9893"]) == 0
    img = matplotlib.image.imread(png)
    assert img.shape[:2] == (400, 640) and img.std() > 0.02
    assert shot.main([str(rrd), "--out", str(tmp_path / "x.png"), "--track", "999999", "--port", "9893"]) == 1
    assert shot.main([str(tmp_path / "missing.rrd"), "--out", str(png)]) == 2


def test_relabel_predictions_rewrites_the_attention_sidecar_for_the_relabelled_file(tmp_path):
    # docs/relabel_predictions.py on a predictions file and its sidecar, both from the artifacts' writers:
    # the copy's sidecar must name the copy (its content hash), or evaluate / viz would take it as stale
    from xtrack.pipeline import attention as attn
    from xtrack.pipeline import io, schema
    from xtrack.pipeline.predictions import predictions_frame, read_predictions_meta, write_predictions
    from xtrack.viz.scene import VizConfig, attention_inputs

    S, n = schema.N_SLOTS, 2
    index = pl.DataFrame({
        schema.RECORDING_ID: ["r"] * n, schema.TRACK_ID: [1, 2], schema.T0_FRAME: [100, 101],
        schema.ORIGIN_X_M: [0.0, 5.0], schema.ORIGIN_Y_M: [0.0, 0.0], schema.ROT_RAD: [0.0, 0.0],
        schema.Y_SIGN: [1.0, 1.0], schema.FUT_FRAMES: [[101, 102], [102, 103]],
        schema.SLOT_TRACK_ID: [[1, 2] + [-1] * (S - 2), [2] + [-1] * (S - 1)]})
    pred, out = tmp_path / "xt.parquet", tmp_path / "sim2real.parquet"
    write_predictions(predictions_frame(index, np.ones((n, 2, 2)), None, 0.2, "xt"), pred,
                      {"stage": "predict", "model": "xt", "windows": "w", "split": "test"})
    valid = np.zeros((n, S), bool)
    valid[:, 0] = valid[0, 1] = True
    weights = np.zeros((n, S, 2))
    weights[0, :2] = [[0.75, 0.5], [0.25, 0.5]]
    weights[1, 0] = 1.0
    attn.write_attention(attn.attention_frame(index, [weights], valid, "xt"), attn.sidecar_path(pred), "xt", "w",
                         io.hash_file(pred), layers=1, heads=2)

    _script("relabel_predictions").relabel(pred, "sim2real-", out)
    df, src = pl.read_parquet(out), pl.read_parquet(pred)
    assert df[schema.MODEL].unique().to_list() == ["sim2real-xt"]
    assert df.drop(schema.MODEL).equals(src.drop(schema.MODEL))
    assert read_predictions_meta(out) == read_predictions_meta(pred)
    side, meta = attn.read_attention(attn.sidecar_path(out))
    before, _ = attn.read_attention(attn.sidecar_path(pred))
    assert meta["predictions"] == io.hash_file(out) != io.hash_file(pred)
    assert meta["model"] == "sim2real-xt" and side[schema.MODEL].unique().to_list() == ["sim2real-xt"]
    assert side.drop(schema.MODEL).equals(before.drop(schema.MODEL))
    # viz takes the sidecar as the copy's own (it refuses a stale one)
    [(path, _, _)] = attention_inputs([out], [], tmp_path / "unused.parquet", VizConfig())
    assert path == attn.sidecar_path(out)
