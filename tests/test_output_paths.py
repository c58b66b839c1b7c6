"""Every command that takes ``--out`` / ``--workdir`` goes through ``io.check_output`` before any work: an
output path that would lose data (a directory with someone's files, a file xtrack did not write, a FIFO
or device, a symbolic link, one of the command's own inputs, a path below a file) is refused with exit 2
and one line, and nothing anywhere is created, changed or removed. An output xtrack wrote before is
replaced; of a directory output only the files its manifest lists.

Also here: what a kill leaves (temporary files and spools of dead processes are removed by the next run
for the same output; pool workers die with their parent).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest
from test_train_predict_evaluate import MODEL
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io

runner = CliRunner(env={"COLUMNS": "300"})
HIGHD = Path(__file__).parent / "data" / "highd"


@pytest.fixture(scope="module")
def art(stage_artifacts, tmp_path_factory) -> dict[str, Path]:
    """A copy of the session's stage artifacts (tests here add a report beside them)."""
    d = tmp_path_factory.mktemp("art") / "a"
    shutil.copytree(stage_artifacts["dir"], d, symlinks=True)
    return {k: d / v.relative_to(stage_artifacts["dir"]) for k, v in stage_artifacts.items() if k != "dir"} | {"dir": d}


# name -> (argument list with OUT where the output goes, kind of output)
COMMANDS: dict[str, tuple[list[str], str]] = {
    "ingest": (["ingest", str(HIGHD), "--format", "highd", "--out", "OUT"], "file"),
    "derive": (["derive", "{tracks}", "--out", "OUT"], "file"),
    "balance": (["balance", "{derived}", "--out", "OUT"], "file"),
    "window": (["window", "{derived}", "{scenarios}", "--out", "OUT"], "file"),
    "predict": (["predict", "cv", "{windows}", "--out", "OUT"], "file"),
    "export-mcap": (["export-mcap", "{tracks}", "--out", "OUT"], "file"),
    "viz": (["viz", "--windows", "{windows}", "--predictions", "{pred}", "--out", "OUT"], "file"),
    "train": (["train", "{windows}", "--model", MODEL, "--epochs", "1", "--out", "OUT"], "dir"),
    "evaluate": (["evaluate", "{cv}", "--windows", "{windows}", "--out", "OUT"], "dir"),
    "simulate": (["simulate", "--minutes", "0.1", "--out", "OUT"], "dir"),
    "run": (["run", "--source", str(HIGHD), "--format", "highd", "--models", "cv", "--workdir", "OUT"], "workdir"),
    "crossval": (["crossval", "{derived}", "--models", "cv", "--workdir", "OUT"], "workdir"),
    "demo": (["demo", "--models", "cv", "--workdir", "OUT"], "workdir"),
}
SUFFIX = {"export-mcap": ".mcap", "viz": ".rrd"}


def _args(name: str, art: dict, out: Path) -> list[str]:
    args, _ = COMMANDS[name]
    return [str(out) if a == "OUT" else a.format(**{k: str(v) for k, v in art.items()}) for a in args]


def _tree(root: Path) -> dict[str, object]:
    """Everything below ``root`` (following no links): file bytes, link targets, FIFOs, directories."""
    out: dict[str, object] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            key = str(p.relative_to(root))
            if p.is_symlink():
                out[key] = ("link", os.readlink(p))
            elif p.is_fifo():
                out[key] = "fifo"
            elif p.is_dir():
                out[key] = "dir"
            else:
                out[key] = p.read_bytes()
    return out


def _refused(args: list[str], watch: Path, *needles: str) -> str:
    """Run the command: exit 2, one stderr line, no traceback, nothing below ``watch`` changed."""
    before = _tree(watch)
    res = runner.invoke(app, args)
    assert res.exit_code == 2, (args, res.output)
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in res.output, (args, res.output)
    for n in needles:
        assert n in err, (n, err)
    assert _tree(watch) == before, args
    return err


def _bad_outputs(kind: str, base: Path, suffix: str, art: dict) -> dict[str, Path]:
    """Output paths that must all be refused for an output of ``kind``, made under ``base``."""
    base.mkdir()
    user = base / "notes.txt"
    user.write_text("a user's file\n")
    fifo = base / f"pipe{suffix}"
    os.mkfifo(fifo)
    cases = {"below a file": user / f"x{suffix}", "FIFO": fifo}
    if kind != "workdir":  # (a work directory may hold anything: each artifact in it is checked)
        full = base / f"full_dir{suffix}"
        full.mkdir()
        (full / "data.csv").write_text("1,2,3\n")
        cases["non-empty directory"] = full
    if kind == "file":
        foreign = base / f"foreign{suffix}"
        foreign.write_text("not written by xtrack\n")
        link = base / f"link{suffix}"
        link.symlink_to(foreign)
        cases |= {"foreign file": foreign, "symbolic link": link}
        if not suffix:
            other = base / "other_stage.parquet"
            # an xtrack artifact, but of another stage
            shutil.copy(art["tracks" if base.name == "window" else "windows"], other)
            cases["another stage's artifact"] = other
    else:
        cases["regular file"] = user
    if kind == "dir":
        cases["another stage's directory"] = art["run"] if base.name != "train" else art["dir"] / "report"
    return cases


@pytest.fixture(scope="module")
def report(art) -> Path:
    res = runner.invoke(app, ["evaluate", str(art["cv"]), "--windows", str(art["windows"]), "--out",
                              str(art["dir"] / "report")])
    assert res.exit_code == 0, res.output
    return art["dir"] / "report"


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_unacceptable_output_paths_are_refused_before_any_work(name, art, report, tmp_path):
    kind = COMMANDS[name][1]
    base = tmp_path / name
    cases = _bad_outputs(kind, base, SUFFIX.get(name, ""), art)
    # keep a FIFO's other end open: a wrong open() of it then fails the test instead of hanging it
    fd = os.open(cases["FIFO"], os.O_RDWR | os.O_NONBLOCK)
    try:
        for case, out in cases.items():
            watch = tmp_path if out.is_relative_to(tmp_path) else out
            err = _refused(_args(name, art, out), watch)
            assert str(out if case != "below a file" else base / "notes.txt") in err, (case, err)
    finally:
        os.close(fd)
    assert cases["FIFO"].is_fifo()


@pytest.mark.parametrize("name", ["derive", "balance", "window", "predict", "export-mcap", "viz"])
def test_output_equal_to_an_input_is_refused(name, art, tmp_path):
    args = _args(name, art, tmp_path / "unused")
    i = args.index(str(tmp_path / "unused"))
    inp = next(a for a in args if a.startswith(str(art["dir"])))  # the first input file
    args[i] = inp
    err = _refused(args, art["dir"], "is also an input")
    assert inp in err


def test_workdir_artifact_paths_are_checked_before_anything_runs(art, tmp_path):
    """A foreign file where a later stage's artifact goes stops `run` / `crossval` before the first stage."""
    wd = tmp_path / "wd"
    wd.mkdir()
    (wd / "viz.rrd").write_text("my own notes, not a recording\n")
    _refused(_args("run", art, wd), tmp_path, "viz.rrd", "refusing to replace it")
    cv = tmp_path / "cv"
    (cv / "report").mkdir(parents=True)
    (cv / "report" / "figure.png").write_bytes(b"\x89PNG user figure")
    _refused(_args("crossval", art, cv), tmp_path, "report", "no .xtrack-manifest.json")
    demo = tmp_path / "demo"
    (demo / "sim").mkdir(parents=True)
    (demo / "sim" / "01_tracks.csv").write_text("real recording\n")
    _refused(_args("demo", art, demo), tmp_path, "sim", "no .xtrack-manifest.json")


def test_evaluate_dot_and_into_a_folder_of_inputs_deletes_nothing(art, tmp_path, monkeypatch):
    """The issue's case: `evaluate --out .` (or onto the folder holding the inputs) used to rmtree it."""
    d = tmp_path / "inputs"
    d.mkdir()
    for k in ("cv", "windows"):
        shutil.copy(art[k], d / art[k].name)
    monkeypatch.chdir(d)
    _refused(["evaluate", "cv.parquet", "--windows", "windows.parquet", "--out", "."], d, "refusing")
    _refused(["evaluate", str(d / "cv.parquet"), "--windows", str(d / "windows.parquet"), "--out", str(d)], d)


def test_own_outputs_are_replaced_and_nothing_else_is_touched(art, tmp_path):
    """Each output xtrack wrote may be rewritten; in a report directory the user's own files survive."""
    for name in ("derive", "predict", "export-mcap", "viz"):
        out = tmp_path / f"{name}{SUFFIX.get(name, '.parquet')}"
        for _ in range(2):
            res = runner.invoke(app, _args(name, art, out))
            assert res.exit_code == 0, (name, res.output)
    rep = tmp_path / "report"
    for i in range(2):
        res = runner.invoke(app, _args("evaluate", art, rep))
        assert res.exit_code == 0, res.output
        if i == 0:
            (rep / "my_notes.md").write_text("keep me\n")
    assert (rep / "my_notes.md").read_text() == "keep me\n"
    assert io.read_manifest(rep) == {"stage": "evaluate", "files": sorted(["metrics.json", "metrics.md",
                                                                           "reliability.png", "rmse_vs_horizon.png"])}
    assert sorted(p.name for p in rep.iterdir()) == sorted(
        [".xtrack-manifest.json", "metrics.json", "metrics.md", "my_notes.md", "rmse_vs_horizon.png"])
    # a report file the manifest does not list (the user's, in a folder xtrack wrote) is not replaced
    (rep / ".xtrack-manifest.json").write_text('{"stage": "evaluate", "files": ["metrics.md"]}\n')
    _refused(_args("evaluate", art, rep), tmp_path, "metrics.json", "not written by xtrack evaluate")


def test_recordings_and_logs_of_other_programs_are_not_replaced(art, tmp_path):
    """.rrd / .mcap outputs: only files xtrack wrote (its application id / mcap library) are replaced."""
    import rerun as rr
    from mcap.writer import Writer

    rrd = tmp_path / "theirs.rrd"
    rec = rr.RecordingStream("someone-else", recording_id="r")
    rec.save(rrd)
    rec.log("p", rr.Points2D([[0.0, 0.0]]))
    rec.flush()
    rec.disconnect()
    _refused(_args("viz", art, rrd), tmp_path, "not an xtrack Rerun recording")
    log = tmp_path / "theirs.mcap"
    with open(log, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="another-tool")
        w.finish()
    _refused(_args("export-mcap", art, log), tmp_path, "not an xtrack mcap log")


def test_atomic_path_never_replaces_a_special_file_or_a_full_directory(tmp_path):
    fifo = tmp_path / "p"
    os.mkfifo(fifo)
    with pytest.raises(io.InputError, match="FIFO"), io.atomic_path(fifo) as tmp:
        tmp.write_text("x")
    full = tmp_path / "d"
    full.mkdir()
    (full / "keep").write_text("k")
    with pytest.raises(io.InputError, match="not an empty directory"), io.atomic_path(full, is_dir=True) as tmp:
        (tmp / "a").write_text("a")
    assert fifo.is_fifo() and (full / "keep").read_text() == "k"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "p"]  # no temporary left either


# ----------------------------------------------------------------------------------------------------
# What a kill leaves
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporaries_of_dead_processes_are_removed_live_ones_kept(art, tmp_path):
    out = tmp_path / "derived.parquet"
    dead, live = _dead_pid(), os.getppid()
    stale = tmp_path / f".derived.parquet.{dead}.abcd_123.tmp"
    stale_dir = tmp_path / f".derived.parquet.{dead}.zz99zz99.tmp"
    busy = tmp_path / f".derived.parquet.{live}.abcd_123.tmp"
    other = tmp_path / f".other.parquet.{dead}.abcd_123.tmp"  # another target's: not ours to judge
    for p in (stale, busy, other):
        p.write_text("partial")
    stale_dir.mkdir()
    spool = Path(io.temps._spool_base()) / f"xtrack-spool-{io.temps._target_tag(out)}-{dead}-ab12cd34"
    spool.mkdir()
    try:
        res = runner.invoke(app, ["derive", str(art["tracks"]), "--out", str(out)])
        assert res.exit_code == 0, res.output
        assert not stale.exists() and not stale_dir.exists() and not spool.exists()
        assert busy.exists() and other.exists()
    finally:
        shutil.rmtree(spool, ignore_errors=True)


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _highd_copies(folder: Path, n: int) -> None:
    """``n`` highD recordings (copies of test recording 07 under ids 11, 12, ...)."""
    folder.mkdir()
    for k in range(n):
        rid = 11 + k
        for part in ("tracks", "tracksMeta"):
            shutil.copy(HIGHD / f"07_{part}.csv", folder / f"{rid}_{part}.csv")
        meta = (HIGHD / "07_recordingMeta.csv").read_text().splitlines()
        meta[1] = f"{rid}," + meta[1].split(",", 1)[1]
        (folder / f"{rid}_recordingMeta.csv").write_text("\n".join(meta) + "\n")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the workers")
def test_kill_9_of_a_parallel_ingest_leaves_no_worker_and_the_next_run_cleans_up(tmp_path):
    src, out = tmp_path / "src", tmp_path / "tracks.parquet"
    _highd_copies(src, 6)
    cmd = [sys.executable, "-m", "xtrack.cli.main", "ingest", str(src), "--format", "highd", "-j", "2",
           "--out", str(out)]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    workers: list[int] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        # the pool workers (spawn: "... -c from multiprocessing.spawn import spawn_main ...")
        workers = [k for k in _children(proc.pid) if b"spawn_main" in _cmdline(k)]
        if len(workers) >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None and len(workers) >= 2, "ingest ended before its workers could be seen"
    spools = list(Path(io.temps._spool_base()).glob(f"xtrack-spool-{io.temps._target_tag(out)}-{proc.pid}-*"))
    temps = list(tmp_path.glob(f".tracks.parquet.{proc.pid}.*.tmp"))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert spools and temps, "the killed run had not created its spool and temporary file yet"
    t0 = time.monotonic()
    # a worker seen while still importing (spawn) arms its parent watch only when its initializer runs: on a
    # loaded machine that is seconds away (5 s was too short at a load of 8 on 2 cores), so the deadline is
    # generous; the property is that no worker outlives the kill, not how fast it goes
    while any(io.pid_alive(w) for w in workers) and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    assert not any(io.pid_alive(w) for w in workers), f"workers alive {time.monotonic() - t0:.1f} s after the kill"
    assert all(p.exists() for p in spools + temps)  # what a kill leaves, until the next run for this output
    rerun = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert not any(p.exists() for p in spools + temps)
    assert not list(tmp_path.glob(".tracks.parquet.*.tmp"))
    rows = len((HIGHD / "07_tracks.csv").read_text().splitlines()) - 1
    assert pl.read_parquet(out).height == 6 * rows  # every recording, from the rerun
