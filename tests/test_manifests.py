"""A directory output's ``.xtrack-manifest.json`` is input: anyone can edit it. Every reader of one
(``io.remove_written``, ``io.check_output``, ``io.write_manifest``'s merge, ``evaluate``, ``run``'s clean-up)
trusts an entry only when it is a plain file name inside the directory that names one of the stage's own
files (``io.MANIFEST_RULES``) whose content is what that stage writes. Whatever else a manifest lists is
refused: never deleted, never replaced, said in one line.

The property test generates manifests from hostile entries (``..``, absolute paths, symbolic links out of
the directory, names inside a symlinked directory, nested names, unicode, NUL, non-strings, a ``files`` that
is a string) and checks that nothing outside the directory, and no file of anyone else inside it, changes.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io
from xtrack.pipeline.errors import InputError

runner = CliRunner()
RUN_FILES = ("best.pt", "last.pt", "metrics.parquet", "train_config.json")


def _tree(root: Path) -> dict[str, object]:
    """Bytes of every file below ``root`` (links: their target text), following no link."""
    out: dict[str, object] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            key = str(p.relative_to(root))
            out[key] = ("link", os.readlink(p)) if p.is_symlink() else "dir" if p.is_dir() else p.read_bytes()
    return out


def _own_run_files(d: Path) -> None:
    """The four files of a train run directory, with the content train writes."""
    torch.save({"state_dict": {}, "config": {}}, d / "best.pt")
    shutil.copy(d / "best.pt", d / "last.pt")
    io.write_parquet(pl.DataFrame({"epoch": [1]}), d / "metrics.parquet", {"stage": "train"})
    (d / "train_config.json").write_text(json.dumps({"train": {}}))


def _world(tmp: Path) -> tuple[Path, Path, list[str]]:
    """(the run directory, the folder outside it, the hostile entries) below ``tmp``."""
    outside = tmp / "outside"
    (outside / "deep").mkdir(parents=True)
    (outside / "victim.txt").write_text("someone's file\n")
    (outside / "deep" / "victim.txt").write_text("someone's nested file\n")
    torch.save({"state_dict": {}, "config": {}}, outside / "best.pt")  # looks exactly like one of ours
    run = tmp / "work" / "run"
    (run / "nested").mkdir(parents=True)
    _own_run_files(run)
    (run / "notes.txt").write_text("the user's notes\n")
    (run / "résumé-ü✓.txt").write_text("unicode name\n")
    (run / "nested" / "train_config.json").write_text(json.dumps({"train": {}}))
    (run / "link.txt").symlink_to(outside / "victim.txt")
    (run / "sub").symlink_to(outside, target_is_directory=True)
    entries = [
        "../outside/victim.txt", "../../outside/victim.txt", "../" * 8 + str(outside)[1:] + "/victim.txt",
        str(outside / "victim.txt"), str(outside / "best.pt"), "sub/victim.txt", "sub/best.pt",
        "sub/deep/victim.txt", "sub", "link.txt", "nested/train_config.json", "nested", "./best.pt",
        "best.pt/", "best.pt/../../outside/victim.txt", "notes.txt", "résumé-ü✓.txt", "", ".", "..",
        "a\0b", "x" * 300, io.MANIFEST, "..\\outside\\victim.txt", "~/victim.txt", "$HOME/x", None, 3, ["best.pt"],
        {"f": "best.pt"}, *RUN_FILES,
    ]
    return run, outside, entries


def _manifest(run: Path, rng: random.Random, entries: list) -> None:
    pick = rng.sample(entries, rng.randint(1, len(entries)))
    # now and then replace the best.pt of the run with a link to the look-alike outside
    if rng.random() < 0.3:
        (run / "best.pt").unlink()
        (run / "best.pt").symlink_to(run.parent.parent / "outside" / "best.pt")
    files = pick if rng.random() < 0.9 else "../outside/victim.txt"  # a string, not a list
    (run / io.MANIFEST).write_text(json.dumps({"stage": "train", "files": files}))


@pytest.mark.parametrize("reader", ["remove_written", "check_output", "write_manifest"])
def test_no_manifest_entry_touches_anything_outside_or_anyone_elses(reader, tmp_path):
    """Property over 40 generated manifests per reader: outside the directory nothing changes; inside,
    every file but the stage's own (by name and content) stays as it was."""
    rng = random.Random(27)
    for case in range(40):
        base = tmp_path / f"c{case}"
        run, outside, entries = _world(base)
        _manifest(run, rng, entries)
        before_out, before_in = _tree(outside), _tree(run)
        try:
            if reader == "remove_written":
                io.remove_written(run)
            elif reader == "check_output":
                io.check_output(run, "train", "run directory", kind="dir", files=RUN_FILES)
            else:
                io.write_manifest(run, "train", RUN_FILES)
        except InputError:
            pass  # a refusal is fine; what matters is what it left
        assert _tree(outside) == before_out, case
        after = _tree(run)
        for name, content in before_in.items():
            own = name in RUN_FILES and not isinstance(content, tuple)
            if not own and name != io.MANIFEST:
                assert after.get(name) == content, (case, name)
        shutil.rmtree(base)


def test_remove_written_deletes_only_own_files_and_says_what_it_refused(tmp_path, capsys):
    run, outside, _ = _world(tmp_path)
    (run / io.MANIFEST).write_text(json.dumps({"stage": "train", "files": [
        "../outside/victim.txt", str(outside / "deep" / "victim.txt"), "link.txt", "sub/best.pt", "notes.txt",
        *RUN_FILES]}))
    io.remove_written(run)
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not removed" in err and "../outside/victim.txt" in err
    left = sorted(p.name for p in run.iterdir())
    assert left == sorted(["nested", "notes.txt", "résumé-ü✓.txt", "link.txt", "sub"])  # the 4 own files went
    assert (outside / "victim.txt").read_text() == "someone's file\n"
    assert (outside / "deep" / "victim.txt").exists() and (outside / "best.pt").exists()


def test_own_name_with_foreign_content_is_neither_replaced_nor_deleted(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.pt").write_text("my own notes, named like a checkpoint\n")
    (run / io.MANIFEST).write_text(json.dumps({"stage": "train", "files": ["best.pt"]}))
    with pytest.raises(InputError, match="content is not what xtrack train writes"):
        io.check_output(run, "train", "run directory", kind="dir", files=RUN_FILES)
    io.remove_written(run)
    assert (run / "best.pt").read_text().startswith("my own notes")


def test_merged_manifest_drops_foreign_names(tmp_path, capsys):
    rep = tmp_path / "report"
    rep.mkdir()
    (rep / io.MANIFEST).write_text(json.dumps({"stage": "evaluate", "files": ["../x.txt", "/etc/passwd",
                                                                              "metrics.md"]}))
    io.write_manifest(rep, "evaluate", ["metrics.json"])
    assert io.read_manifest(rep) == {"stage": "evaluate", "files": ["metrics.json", "metrics.md"]}
    assert "dropped entries" in capsys.readouterr().err
    with pytest.raises(ValueError):  # a stage only ever lists its own names
        io.write_manifest(rep, "evaluate", ["../x.txt"])


def test_a_file_output_that_is_not_ours_is_not_removed(tmp_path, capsys):
    f = tmp_path / "tracks.parquet"
    f.write_text("not a parquet file\n")
    link = tmp_path / "viz.rrd"
    link.symlink_to(f)
    io.remove_written(f)
    io.remove_written(link)
    assert f.exists() and link.is_symlink()
    assert capsys.readouterr().err.count("not removed") == 2


def test_stage_names_match_their_manifest_rules():
    """Every file name the stages list in their manifests is one of their own by ``io.MANIFEST_RULES``, and
    every directory-writing stage has rules."""
    from xtrack.pipeline.export.mat import OUT_FILES as MAT_FILES
    from xtrack.pipeline.report import REPORT_FILES
    from xtrack.pipeline.sim.config import SimConfig
    from xtrack.pipeline.sim.run import output_paths
    from xtrack.pipeline.train import RUN_FILES as TRAIN_FILES

    names = {"train": list(TRAIN_FILES), "evaluate": list(REPORT_FILES), "export-mat": list(MAT_FILES),
             "simulate": [p.name for fmt in ("highd", "sumo") for d in (2, 3)
                          for p in output_paths(SimConfig(recording_id=7), Path("x"), fmt, d)]}
    for stage, files in names.items():
        for f in files:
            assert io.name_problem(f) is None and io.manifests._rule(stage, f) is not None, (stage, f)
    assert set(names) == set(io.MANIFEST_RULES)


def test_crafted_report_manifest_is_refused_and_deletes_nothing(stage_artifacts, tmp_path):
    """The issue's case: a report's manifest given a relative and an absolute name outside its work
    directory. Writing the report again refuses (exit 2, one line naming the entry) and the clean-up
    `run` does before rebuilding a stage (``stamps.remove``) deletes only the report's own files."""
    from xtrack.orchestrate import stamps

    wd, victims = tmp_path / "wd", tmp_path / "victims"
    victims.mkdir()
    args = ["evaluate", str(stage_artifacts["cv"]), "--windows", str(stage_artifacts["windows"]), "--out",
            str(wd / "report")]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    (victims / "rel.txt").write_text("relative\n")
    (victims / "abs.txt").write_text("absolute\n")
    man = wd / "report" / io.MANIFEST
    d = json.loads(man.read_text())
    d["files"] += ["../../victims/rel.txt", str(victims / "abs.txt")]
    man.write_text(json.dumps(d))
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and "rel.txt" in res.output
    stamps.remove(wd / "report")
    assert (victims / "rel.txt").read_text() == "relative\n" and (victims / "abs.txt").read_text() == "absolute\n"
    assert not (wd / "report" / "metrics.md").exists()  # its own files went
