"""One output convention for every command: the result (what was written, the report) on stdout, progress,
warnings and diagnostics on stderr; help text as a person would write it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from xtrack.cli.main import app

RUNNER = CliRunner(env={"COLUMNS": "200"})
HIGHD = Path(__file__).parent / "data" / "highd"


def _ok(args: list) -> tuple[list[str], str]:
    r = RUNNER.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return [ln for ln in r.stdout.splitlines() if ln.strip()], r.stderr


def test_every_stage_writes_its_result_on_stdout_and_diagnostics_on_stderr(stage_artifacts, tmp_path):
    a = stage_artifacts
    one_line = {  # command -> (args, output path): each prints exactly one result line, naming its output
        "ingest": (["ingest", HIGHD, "--format", "highd", "--out", tmp_path / "t.parquet"], tmp_path / "t.parquet"),
        "derive": (["derive", a["tracks"], "--out", tmp_path / "d.parquet"], tmp_path / "d.parquet"),
        "balance": (["balance", a["derived"], "--out", tmp_path / "s.parquet", "--segment-s", 10, "--stride-s", 0.4,
                     "--no-balance", "--split", "5:2:1"], tmp_path / "s.parquet"),
        "window": (["window", a["derived"], a["scenarios"], "--out", tmp_path / "w.parquet"], tmp_path / "w.parquet"),
        "train": (["train", a["windows"], "--model", "x-track-lstm-lstm", "--epochs", 1, "--device", "cpu",
                   "--out", tmp_path / "run"], tmp_path / "run"),
        "predict": (["predict", "cv", a["windows"], "--out", tmp_path / "p.parquet"], tmp_path / "p.parquet"),
        "viz": (["viz", "--windows", a["windows"], "--predictions", a["cv"], "--out", tmp_path / "v.rrd"],
                tmp_path / "v.rrd"),
        "export-mcap": (["export-mcap", a["tracks"], "--out", tmp_path / "m.mcap"], tmp_path / "m.mcap"),
    }
    for cmd, (args, out) in one_line.items():
        lines, err = _ok(args)
        assert len(lines) == 1 and str(out) in lines[0], (cmd, lines)
        assert str(out) not in err or cmd in ("train",), (cmd, err)  # (train's stderr names its run directory)
        assert not any(w in lines[0] for w in ("warning", "[run ]", "Savitzky")), (cmd, lines)
    # diagnostics went to stderr
    assert "Savitzky-Golay window" in _ok(one_line["derive"][0][:2] + ["--out", tmp_path / "d2.parquet"])[1]
    # evaluate: the report is the result
    lines, err = _ok(["evaluate", a["cv"], "--windows", a["windows"], "--out", tmp_path / "rep"])
    out = "\n".join(lines)
    assert out.count("## Table A") == 1 and "## Table" not in err
    assert out.strip() == "\n".join(ln for ln in (tmp_path / "rep" / "metrics.md").read_text().splitlines() if ln.strip())
    lines, err = _ok(["models"])
    assert any(ln.startswith("x-track-ctx (default)") for ln in lines) and err == ""


def _commands() -> list[str]:
    import typer.main

    return sorted(typer.main.get_command(app).commands)


@pytest.mark.parametrize("cmd", _commands())
def test_help_reads_as_written_by_a_person(cmd):
    """Usage names arguments in capitals (``xtrack train [OPTIONS] WINDOWS``, not ``{windows}``); a flag
    shows no value type (no ``--help <bool>``); types read ``<path>``, ``<int>``, not ``<list[Path]>``."""
    r = RUNNER.invoke(app, [cmd, "--help"])
    assert r.exit_code == 0, r.output
    usage = next(ln for ln in r.stdout.splitlines() if "Usage:" in ln).split("Usage:")[1].strip()
    assert re.fullmatch(rf"xtrack {cmd} \[OPTIONS\]( \[?[A-Z_]+\]?(\.\.\.)?)*", usage), usage
    assert "<bool>" not in r.stdout and "list[" not in r.stdout and " range>" not in r.stdout
    assert re.search(r"--help\s+Show this message", r.stdout)
