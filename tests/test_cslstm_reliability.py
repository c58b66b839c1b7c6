"""Issue 27's shared checks on the literature's stages (issue 25): ``balance --protocol cslstm``, ``export-mat``
and ``ingest --format cslstm-mat``. A .mat file and a scenarios table's metadata are input: out-of-range
numbers, crafted metadata and variables that expand beyond memory are one line (exit 2); a NaN in an edited
table goes no further; an input replaced while a stage runs fails it; exit 2 leaves nothing written; an
export folder's manifest is trusted only with the stage's own files.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import scipy.io
from test_cslstm import _cell, write_scene
from test_reliability import _error_line, _one_line, _tamper
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io

runner = CliRunner()


@pytest.fixture(scope="module")
def cs(tmp_path_factory) -> dict[str, Path]:
    """derived table, its cslstm scenarios, the export folder (read-only for the tests)."""
    d = tmp_path_factory.mktemp("cslstm_rel")
    from xtrack.pipeline.derive import derive

    derive(write_scene(d), d / "derived.parquet")
    for args in (["balance", str(d / "derived.parquet"), "--protocol", "cslstm", "--out", str(d / "scen.parquet")],
                 ["export-mat", str(d / "derived.parquet"), str(d / "scen.parquet"), "--out", str(d / "mat")]):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
    return {"derived": d / "derived.parquet", "scen": d / "scen.parquet", "mat": d / "mat"}


def _copy(cs, tmp: Path) -> dict[str, Path]:
    out = {}
    for k, p in cs.items():
        out[k] = tmp / p.name
        (shutil.copytree if p.is_dir() else shutil.copy)(p, out[k])
    return out


def _edit_meta(src: Path, dst: Path, edit) -> Path:
    """A copy of an artifact with its xtrack metadata edited (the rows as they were)."""
    md = dict(pq.read_metadata(src).metadata)
    m = json.loads(md[b"xtrack"])
    edit(m)
    md[b"xtrack"] = json.dumps(m).encode()
    pq.write_table(pq.read_table(src).replace_schema_metadata(md), dst)
    return dst


# ----------------------------------------------------------------------------------------------------
# 7. inputs replaced, rewritten or deleted while the stage reads them
@pytest.mark.parametrize("how", ["replace", "rewrite", "delete"])
@pytest.mark.parametrize("stage", ["balance", "export-mat", "ingest"])
def test_input_changed_while_a_cslstm_stage_runs_writes_nothing(stage, how, cs, tmp_path, monkeypatch):
    import xtrack.pipeline.ingest as ingest_mod

    a = _copy(cs, tmp_path)
    out = tmp_path / ("out" if stage == "export-mat" else "out.parquet")
    args, victim = {
        "balance": (["balance", str(a["derived"]), "--protocol", "cslstm"], a["derived"]),
        "export-mat": (["export-mat", str(a["derived"]), str(a["scen"])], a["derived"]),
        "ingest": (["ingest", str(a["mat"]), "--format", "cslstm-mat"], a["mat"] / "ValSet.mat"),
    }[stage]
    real, act = io.hash_file, _tamper(how)

    def hash_then_tamper(p, *args, **kw):
        h = real(p, *args, **kw)
        if Path(p) == victim and victim.exists():
            act(victim)
        return h

    monkeypatch.setattr(io, "hash_file", hash_then_tamper)
    monkeypatch.setattr(ingest_mod, "hash_file", hash_then_tamper)
    res = runner.invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    line = _error_line(res.stderr)
    assert str(victim) in line, line
    problem = line.split(str(victim), 1)[-1]
    gone = ("deleted", "not found", "No such file")
    assert any(g in problem for g in gone) if how == "delete" else "changed" in problem, line
    assert not out.exists()  # export-mat: not even the folder with its manifest


# ----------------------------------------------------------------------------------------------------
# 11 / 12. crafted scenarios metadata, a failing export: one line, no folder left
@pytest.mark.parametrize("edit", [
    lambda m: m.pop("config"), lambda m: m["protocol"].pop("rate_hz"), lambda m: m["protocol"].update(rate_hz="fast"),
    lambda m: m["protocol"].update(datasets="x"), lambda m: m["protocol"].update(datasets=[{"ds_id": "1"}]),
    lambda m: m["config"].update(split=3), lambda m: m.update(protocol=[1]), lambda m: m["config"].update(max_lane="x"),
    lambda m: m["config"].update(history_s=1e300), lambda m: m["config"].update(future_s=float("nan")),
], ids=["no-config", "no-rate", "rate-str", "datasets-str", "ds-id-str", "split-int", "protocol-list",
        "max-lane-str", "history-huge", "future-nan"])
def test_export_mat_refuses_crafted_scenarios_metadata(edit, cs, tmp_path):
    scen = _edit_meta(cs["scen"], tmp_path / "scen.parquet", edit)
    out = tmp_path / "mat"
    res = runner.invoke(app, ["export-mat", str(cs["derived"]), str(scen), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert _one_line(res.stderr).startswith(f"error: {scen}")
    assert not out.exists()


@pytest.mark.parametrize("earlier", [False, True])
def test_export_mat_failing_in_a_job_leaves_the_folder_as_it_was(earlier, cs, tmp_path):
    """Scenarios whose rows disagree with the table fail inside the export's jobs: no new folder, and an
    earlier export's files and manifest stay as they were."""
    t = pq.read_table(cs["scen"])
    df = pl.from_arrow(t)
    df = df.with_columns(pl.when(pl.int_range(pl.len()) == 3).then(pl.col("veh_id") + 1).otherwise(pl.col("veh_id"))
                         .alias("veh_id"))
    scen = tmp_path / "scen.parquet"
    pq.write_table(df.to_arrow().replace_schema_metadata(pq.read_metadata(cs["scen"]).metadata), scen)
    out = tmp_path / "mat"
    if earlier:
        shutil.copytree(cs["mat"], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()} if earlier else None
    res = runner.invoke(app, ["export-mat", str(cs["derived"]), str(scen), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "disagree" in _one_line(res.stderr)
    if earlier:
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    else:
        assert not out.exists()


# ----------------------------------------------------------------------------------------------------
# 10. NaN / inf in an edited table stop at the stage that reads it
@pytest.mark.parametrize("col,value", [("x_m", float("nan")), ("y_m", float("inf")), ("length_m", float("-inf"))])
def test_nan_in_the_table_is_refused_by_balance_cslstm(col, value, cs, tmp_path):
    t = pq.read_table(cs["derived"])
    df = pl.from_arrow(t)
    df = df.with_columns(pl.when(pl.int_range(pl.len()) == 77).then(value).otherwise(pl.col(col)).alias(col))
    bad = tmp_path / "derived.parquet"
    pq.write_table(df.to_arrow().replace_schema_metadata(pq.read_metadata(cs["derived"]).metadata), bad)
    out = tmp_path / "scen.parquet"
    res = runner.invoke(app, ["balance", str(bad), "--protocol", "cslstm", "--out", str(out)])
    assert res.exit_code == 2, res.output
    line = _one_line(res.stderr)
    assert str(bad) in line and col in line and not out.exists()


# ----------------------------------------------------------------------------------------------------
# 9 / 11. a .mat's numbers: whole, in range, finite; its metadata as xtrack writes it
_ROW = np.zeros((1, 47))
_ROW[0, :8] = [1, 1, 31, 6, 100, 1, 1, 1]
_TRACK = np.stack([np.arange(40.0), np.full(40, 6.0), np.arange(40.0)])


def _col(c, v):
    return np.where(np.arange(47) == c, v, _ROW)


@pytest.mark.parametrize("variables,needle", [
    ({"traj": _col(0, 1e300)}, "2^31"), ({"traj": _col(1, 2.0**63)}, "2^31"), ({"traj": _col(5, 1e12)}, "2^31"),
    ({"traj": _col(30, 3e9)}, "2^31"),
    ({"tracks": _cell(np.stack([np.arange(40.0) + 1e19, _TRACK[1], _TRACK[2]]))}, "2^31"),
    ({"xtrack": "[1, 2]"}, "'xtrack'"), ({"xtrack": '{"rate_hz": "fast"}'}, "'xtrack'"),
    ({"xtrack": '{"rate_hz": 1e300}'}, "frame rate"), ({"xtrack": '{"rate_hz": 0}'}, "frame rate"),
    ({"xtrack": '{"datasets": [{}]}'}, "'xtrack'"), ({"xtrack": '{"datasets": [1]}'}, "'xtrack'"),
    ({"xtrack_vehicles": np.array([[1, 1, 1, np.nan]])}, "xtrack_vehicles"),
    ({"xtrack_vehicles": np.array([[1, 1, 1, 99]])}, "xtrack_vehicles"),
    ({"xtrack_vehicles": np.array([[1, 1, 1, -3]])}, "xtrack_vehicles"),
    ({"xtrack_vehicles": "abc"}, "xtrack_vehicles"),
    ({"xtrack_tracks": _cell(np.stack([np.full(40, 1e12), np.full(40, 4.0), np.full(40, 2.0)]))}, "lane"),
    ({"xtrack_tracks": _cell(np.stack([np.full(40, 2.0), np.full(40, 0.0), np.full(40, 2.0)]))}, "length_m"),
], ids=lambda v: v if isinstance(v, str) else None)
def test_mat_numbers_and_metadata_out_of_range_are_one_line(variables, needle, tmp_path):
    p = tmp_path / "TrainSet.mat"
    scipy.io.savemat(p, {"traj": _ROW, "tracks": _cell(_TRACK), **variables})
    out = tmp_path / "t.parquet"
    res = runner.invoke(app, ["ingest", str(p), "--format", "cslstm-mat", "--out", str(out)])
    assert res.exit_code == 2, res.output
    line = _one_line(res.stderr)
    assert line.startswith(f"error: {p}") and needle in line, line
    assert not out.exists()


def test_mat_variables_that_expand_beyond_memory_are_refused_before_loading(tmp_path, monkeypatch):
    """A compressed variable of 48 MB of zeros (a file of ~50 KB) against 12 MB of memory: refused while the
    variable is counted in bounded pieces (scipy never inflates it); a small compressed file still reads."""
    import time

    big = tmp_path / "big" / "TrainSet.mat"
    big.parent.mkdir()
    scipy.io.savemat(big, {"traj": _ROW, "tracks": _cell(_TRACK), "pad": np.zeros((6 << 20,))}, do_compression=True)
    assert big.stat().st_size < 1 << 20
    small = tmp_path / "small" / "TrainSet.mat"
    small.parent.mkdir()
    scipy.io.savemat(small, {"traj": _ROW, "tracks": _cell(_TRACK)}, do_compression=True)
    monkeypatch.setattr(io.guards, "memory_available", lambda: 12 << 20)
    t = time.perf_counter()
    res = runner.invoke(app, ["ingest", str(big), "--format", "cslstm-mat", "--out", str(tmp_path / "b.parquet")])
    assert res.exit_code == 2, res.output
    assert "needs about" in _one_line(res.stderr) and time.perf_counter() - t < 30
    res = runner.invoke(app, ["ingest", str(small), "--format", "cslstm-mat", "--out", str(tmp_path / "s.parquet")])
    assert res.exit_code == 0, res.output


# ----------------------------------------------------------------------------------------------------
# 1. an export folder's manifest is input
def test_export_folder_manifest_entries_outside_or_foreign_are_refused(cs, tmp_path):
    victims = tmp_path / "victims"
    victims.mkdir()
    (victims / "rel.txt").write_text("relative\n")
    (victims / "abs.txt").write_text("absolute\n")
    out = _copy(cs, tmp_path)["mat"]
    (out / "notes.txt").write_text("mine\n")
    man = out / io.MANIFEST
    d = json.loads(man.read_text())
    d["files"] += ["../victims/rel.txt", str(victims / "abs.txt"), "notes.txt"]
    man.write_text(json.dumps(d))
    res = runner.invoke(app, ["export-mat", str(cs["derived"]), str(cs["scen"]), "--out", str(out)])
    assert res.exit_code == 2 and "rel.txt" in _one_line(res.stderr), res.output
    io.remove_written(out)
    assert (victims / "rel.txt").read_text() == "relative\n" and (victims / "abs.txt").read_text() == "absolute\n"
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]  # the three .mat files and the manifest went


# ----------------------------------------------------------------------------------------------------
# 13. same inputs, same bytes, whatever the number of workers
def test_export_mat_writes_the_same_bytes_with_two_workers(cs, tmp_path):
    out = tmp_path / "mat"
    res = runner.invoke(app, ["export-mat", str(cs["derived"]), str(cs["scen"]), "--out", str(out), "-j", "2"])
    assert res.exit_code == 0, res.output
    for name in ("TrainSet.mat", "ValSet.mat", "TestSet.mat"):
        assert (out / name).read_bytes() == (cs["mat"] / name).read_bytes(), name
