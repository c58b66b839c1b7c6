"""The scripts behind the published figures, on small data: docs/figures.py (RMSE vs horizon: the README's
models, ablations apart, distinct colours, legend outside, y-axis fitted, outliers marked) on a hand-made
report and on a real one from the pipeline."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import matplotlib.image
import numpy as np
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
