"""One convention across commands (README, "The stage chain"): inputs are arguments (WINDOWS first in
evaluate and viz, as in train and predict), `--device` defaults to auto wherever it exists, `--workers` is
`-j` wherever it exists. An old spelling still works and says so in one line on stderr (after the work: a
failed command's stderr stays its one error line)."""

from __future__ import annotations

import typer.main
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline.train_config import TrainConfig

RUNNER = CliRunner(env={"COLUMNS": "200"})


def _params() -> dict[str, list]:
    cmds = typer.main.get_command(app).commands
    return {name: cmd.params for name, cmd in cmds.items()}


def test_every_command_spells_windows_device_and_workers_alike():
    for name, params in _params().items():
        for p in params:
            opts = set(getattr(p, "opts", []))
            if "--windows" in opts:
                assert p.hidden, f"{name}: WINDOWS is an argument (--windows only as the hidden old spelling)"
            if "--device" in opts:
                assert p.default in (TrainConfig.device, None), (name, p.default)  # None: the config's, auto
            if "--workers" in opts:
                assert "-j" in opts, name


def _run(args: list) -> tuple[int, str, str]:
    r = RUNNER.invoke(app, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


def test_evaluate_takes_windows_first_and_the_old_spelling_with_one_warning(stage_artifacts, tmp_path):
    a = stage_artifacts
    code, out_new, err = _run(["evaluate", a["windows"], a["cv"], a["pred"], "--out", tmp_path / "new"])
    assert code == 0 and "deprecated" not in err, err
    code, out_old, err = _run(["evaluate", a["cv"], a["pred"], "--windows", a["windows"], "--out", tmp_path / "old"])
    assert code == 0, err
    warned = [ln for ln in err.splitlines() if "deprecated" in ln]
    assert warned == ["warning: `evaluate PREDICTIONS... --windows WINDOWS` is deprecated and will go; use "
                      "`xtrack evaluate WINDOWS PREDICTIONS...`"]
    assert "deprecated" not in out_old  # the result stream stays the report
    assert (tmp_path / "new" / "metrics.json").read_bytes() == (tmp_path / "old" / "metrics.json").read_bytes()
    # no predictions, or the windows given twice: one error line, exit 2, nothing written
    code, _, err = _run(["evaluate", a["windows"], "--out", tmp_path / "none"])
    assert code == 2 and err == "error: PREDICTIONS: missing: give one or more predictions.parquet files after WINDOWS\n"
    code, _, err = _run(["evaluate", a["windows"], a["cv"], "--windows", a["windows"], "--out", tmp_path / "twice"])
    assert code == 2 and err.startswith("error: --windows: give the windows once") and len(err.splitlines()) == 1
    assert not (tmp_path / "none").exists() and not (tmp_path / "twice").exists()


def test_viz_takes_windows_as_its_argument_and_the_old_spelling_with_one_warning(stage_artifacts, tmp_path):
    a = stage_artifacts
    code, out, err = _run(["viz", a["windows"], "--predictions", a["cv"], "--out", tmp_path / "new.rrd"])
    assert code == 0 and str(tmp_path / "new.rrd") in out and "deprecated" not in err, err
    code, out, err = _run(["viz", "--windows", a["windows"], "--predictions", a["cv"], "--out", tmp_path / "old.rrd"])
    assert code == 0 and str(tmp_path / "old.rrd") in out, err
    assert [ln for ln in err.splitlines() if "deprecated" in ln] == [
        "warning: `viz --windows WINDOWS` is deprecated and will go; use `xtrack viz WINDOWS`"]
    code, _, err = _run(["viz", "--out", tmp_path / "none.rrd"])
    assert code == 2 and err.startswith("error: WINDOWS: missing") and len(err.splitlines()) == 1
    assert not (tmp_path / "none.rrd").exists()


def test_predict_device_defaults_to_auto_like_train_and_run(stage_artifacts, tmp_path):
    """auto = the CPU on a machine without a GPU: the same bytes as --device cpu there."""
    import torch

    a = stage_artifacts
    assert _run(["predict", a["run"], a["windows"], "--out", tmp_path / "auto.parquet"])[0] == 0
    assert _run(["predict", a["run"], a["windows"], "--out", tmp_path / "cpu.parquet", "--device", "cpu"])[0] == 0
    if not torch.cuda.is_available():
        assert (tmp_path / "auto.parquet").read_bytes() == (tmp_path / "cpu.parquet").read_bytes()
    for cmd in ("predict", "train", "run", "crossval"):
        h = " ".join(RUNNER.invoke(app, [cmd, "--help"]).stdout.split())
        assert "(auto | cpu | cuda" in h and ("[default: auto]" in h or "default: auto)" in h), cmd


def test_run_takes_j_for_workers(tmp_path):
    """`-j 2` parses (the run then stops at its missing source, before any work)."""
    code, _, err = _run(["run", "--source", tmp_path / "missing", "--format", "highd", "--workdir", tmp_path / "w",
                         "-j", "2"])
    assert code == 2 and err.startswith("error: ") and "-j" not in err, err


def test_a_failing_old_spelling_keeps_stderr_to_its_one_error_line(tmp_path):
    for args in (["viz", "--windows", tmp_path / "missing.parquet", "--out", tmp_path / "v.rrd"],
                 ["evaluate", tmp_path / "p.parquet", "--windows", tmp_path / "missing.parquet", "--out", tmp_path / "r"]):
        code, _, err = _run(args)
        assert code == 2 and len(err.splitlines()) == 1 and err.startswith("error: ") and "missing.parquet" in err, err


def test_the_docs_spell_commands_in_the_convention():
    """README and docs/*.md show `xtrack evaluate WINDOWS PREDICTIONS...` and `xtrack viz WINDOWS`: no command
    they give uses the old `--windows` (the README's note on the old spelling names it in prose)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    bad = []
    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        text = doc.read_text()
        for m in re.finditer(r"--windows\b", text):
            # the command this option belongs to: from the last `xtrack ` / `python ` before it, same paragraph
            before = text[:m.start()]
            cmd = before[max(before.rfind("xtrack "), before.rfind("python ")):]
            if (re.match(r"xtrack (evaluate|viz)\b", cmd) and "\n\n" not in cmd and "`\n" not in cmd
                    and "deprecated" not in text[m.start():m.start() + 120]):
                bad.append(f"{doc.name}: {cmd.strip()}")
    assert not bad, bad


def test_run_and_crossval_still_predict_on_the_cpu_with_the_same_stage_config(tmp_path):
    """PredictConfig's device default is TrainConfig's (auto) since `predict --device` defaults to it; run and
    crossval keep predicting on the CPU (README) and stamp the same predict config as before."""
    from xtrack.orchestrate.run import predict_stages
    from xtrack.pipeline.predict_config import PredictConfig

    assert PredictConfig.device == TrainConfig.device == "auto"
    stages, _ = predict_stages(("cv", "x-track"), tmp_path / "w.parquet", tmp_path / "runs", tmp_path / "p", (0,),
                               "test", "")
    assert [s.config for s in stages] == [
        {"source": "cv", "split": "test", "name": "cv", "device": "cpu", "batch_size": 1024},
        {"split": "test", "name": "x-track", "device": "cpu", "batch_size": 1024}]
