"""`xtrack run`: every stage in order on a small simulated highD recording; content-hash skipping; failure
leaves earlier artifacts and removes later ones."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from rerun.chunk import RrdReader
from test_simulate import HAVE_SUMO
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.orchestrate.run import artifact_paths
from xtrack.orchestrate.stamps import stamp_path
from xtrack.pipeline.attention import sidecar_path
from xtrack.pipeline.sim import SimConfig, simulate

pytestmark = pytest.mark.skipif(not HAVE_SUMO, reason="SUMO not installed (pip install 'xtrack[sim]')")
RUNNER = CliRunner(env={"COLUMNS": "300"})
MODELS = "x-track,cv"


@pytest.fixture(scope="module")
def highd_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "highd"
    simulate(SimConfig(minutes=1.5, seed=3), out)
    return out


def _run(src: Path, workdir: Path, *extra: str):
    return RUNNER.invoke(app, ["run", "--source", str(src), "--format", "highd", "--workdir", str(workdir),
                               "--models", MODELS, "--epochs", "1", "--segment-s", "15", *extra])


def _stage_lines(output: str, tag: str) -> list[str]:
    return [ln.split("]", 1)[1].split(":")[0].split("->")[0].strip() for ln in output.splitlines()
            if ln.startswith(f"[{tag}")]


def _printed_once(res, md: Path) -> None:
    """The report is printed once, on stdout (each of its tables once), and the stage lines on stderr."""
    tables = re.findall(r"^## Table \w+", md.read_text(), re.M)
    assert tables and len(set(tables)) == len(tables)
    for t in tables:
        assert res.stdout.count(t) == 1 and t not in res.stderr, (t, res.stdout)
    assert "[run " not in res.stdout and "[skip]" not in res.stdout
    assert res.stdout.rstrip().endswith(f"(open with: rerun {md.parent.parent / 'viz.rrd'})")


def test_run_twice_skips_everything_and_a_source_change_reruns_from_ingest(highd_dir, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(highd_dir, src)
    wd = tmp_path / "wd"
    first = _run(src, wd)
    assert first.exit_code == 0, first.output
    p = artifact_paths(wd)
    for key in ("tracks", "derived", "scenarios", "windows", "report", "viz"):
        assert p[key].exists(), key
        assert stamp_path(p[key]).exists(), key
    assert (p["runs"] / "x-track" / "best.pt").exists()
    # predict wrote X-TRACK's attention beside its predictions (cv has none); viz drew it from there
    assert sidecar_path(p["predictions"] / "x-track.parquet").is_file()
    assert not sidecar_path(p["predictions"] / "cv.parquet").exists()
    ents = {c.entity_path for c in RrdReader(str(p["viz"])).stream().collect().stream()}
    assert any(e.startswith("/world/attention/") and e.endswith("/x-track/mean") for e in ents)
    report = json.loads((p["report"] / "metrics.json").read_text())
    _printed_once(first, p["report"] / "metrics.md")
    ran = _stage_lines(first.output, "run ")
    assert ran[:4] == ["ingest", "derive", "balance", "window"]

    second = _run(src, wd)
    assert second.exit_code == 0, second.output
    _printed_once(second, p["report"] / "metrics.md")  # a skipped evaluate still shows its report, once
    assert _stage_lines(second.output, "run ") == []
    skipped = _stage_lines(second.output, "skip")
    assert skipped[:4] == ["ingest", "derive", "balance", "window"]
    assert len(skipped) == len(ran)
    # nothing was rewritten: same report bytes
    assert json.loads((p["report"] / "metrics.json").read_text()) == report

    # a copied workdir is as fresh as the original; a stage re-run there writes the same bytes, so the
    # stages after it stay fresh (no artifact holds the workdir's own path)
    moved = tmp_path / "elsewhere" / "wd"
    shutil.copytree(wd, moved)
    stamp_path(moved / "predictions" / "x-track.parquet").unlink()
    third = _run(src, moved)
    assert third.exit_code == 0, third.output
    assert _stage_lines(third.output, "run ") == ["predict"]  # (predict:x-track; the name is cut at ":")
    assert (moved / "predictions" / "x-track.parquet").read_bytes() == (p["predictions"] / "x-track.parquet").read_bytes()

    # change the source's content (one position by 1 cm): everything re-runs, starting at ingest
    tracks_csv = next(src.glob("*_tracks.csv"))
    lines = tracks_csv.read_text().splitlines()
    cols = lines[1].split(",")
    cols[2] = f"{float(cols[2]) + 0.01:.4f}"
    lines[1] = ",".join(cols)
    tracks_csv.write_text("\n".join(lines) + "\n")
    fourth = _run(src, wd)
    assert fourth.exit_code == 0, fourth.output
    assert _stage_lines(fourth.output, "run ")[:2] == ["ingest", "derive"]
    assert _stage_lines(fourth.output, "skip") == []


def _snapshot(wd: Path) -> dict[str, bytes]:
    return {str(f.relative_to(wd)): f.read_bytes() for f in sorted(wd.rglob("*")) if f.is_file()}


def test_bad_options_are_refused_before_anything_is_removed(highd_dir, tmp_path):
    """A bad value of any stage's option (a negative seed, a device that is not there) stops `run` before
    it runs or removes anything: every artifact and stamp stays byte-identical."""
    import torch

    wd = tmp_path / "wd"
    ok = _run(highd_dir, wd)
    assert ok.exit_code == 0, ok.output
    before = _snapshot(wd)
    assert "windows.parquet" in before and "viz.rrd" in before
    bad_opts = [("--seed", "-1")] + ([] if torch.cuda.is_available() else [("--device", "cuda")])
    for opt in bad_opts:
        bad = _run(highd_dir, wd, *opt)
        assert bad.exit_code == 2, bad.output
        assert "Traceback" not in bad.output and "[run ]" not in bad.output, bad.output
        assert _snapshot(wd) == before, opt


def test_failed_stage_keeps_earlier_artifacts_and_removes_later(highd_dir, tmp_path):
    wd = tmp_path / "wd"
    ok = _run(highd_dir, wd)
    assert ok.exit_code == 0, ok.output
    p = artifact_paths(wd)
    assert (p["predictions"] / "x-track.parquet").exists()
    # A recording of 6 s holds no 8 s window: ingest and derive re-run on it, balance fails at run time.
    short = tmp_path / "short"
    simulate(SimConfig(minutes=0.1, seed=3), short)
    bad = _run(short, wd)
    assert bad.exit_code == 2, bad.output
    assert "Traceback" not in bad.output and "no track holds a full" in bad.output
    assert [s.split(" in ")[0] for s in _stage_lines(bad.output, "done")] == ["ingest", "derive"]
    for key in ("tracks", "derived"):  # the earlier artifacts: rebuilt from the new source and stamped
        assert p[key].exists() and stamp_path(p[key]).exists()
    for key in ("scenarios", "windows", "report", "viz"):  # the failed stage and everything after it
        assert not p[key].exists() and not stamp_path(p[key]).exists(), key
    assert not (p["runs"] / "x-track").exists()
    assert not (p["predictions"] / "x-track.parquet").exists()


def test_unknown_model_is_a_clear_error(tmp_path, highd_dir):
    res = RUNNER.invoke(app, ["run", "--source", str(highd_dir), "--format", "highd", "--workdir",
                              str(tmp_path / "wd"), "--models", "x-track,nope"])
    assert res.exit_code == 2
    assert "unknown model(s) nope" in res.output
    assert not (tmp_path / "wd" / "tracks.parquet").exists()
