"""``xtrack ingest`` end to end: a good run, and every kind of bad input -> exit 2, one line naming the
file and the problem, nothing at --out."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import ingest
from xtrack.pipeline.io import read_parquet

DATA = Path(__file__).parent / "data" / "highd"
runner = CliRunner(env={"COLUMNS": "300"})


def _recording(tmp_path: Path, edit=None, name: str = "07_tracks.csv") -> Path:
    """A copy of recording 07 in tmp_path with ``edit(lines) -> lines`` applied to the file ``name``."""
    d = tmp_path / "rec"
    d.mkdir(exist_ok=True)
    for p in DATA.glob("07_*"):
        shutil.copy(p, d / p.name)
    if edit is not None:
        p = d / name
        p.write_text("".join(edit(p.read_text().splitlines(keepends=True))))
    return d / "07_tracks.csv"


def _fails(args: list[str], out: Path, *needles: str) -> str:
    res = runner.invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in res.output, err
    for n in needles:
        assert n in err, (n, err)
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))  # no temp file left behind either
    return err


def test_good_run(tmp_path):
    out = tmp_path / "tracks.parquet"
    res = runner.invoke(app, ["ingest", str(DATA), "--format", "highd", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "11 rows, 4 tracks, 2 recording(s)" in res.stdout  # the result on stdout (README: output streams)
    df, meta = read_parquet(out)
    assert df.height == 11 and sorted(meta["recordings"]) == ["07", "08"]


def test_help_lists_every_format():
    res = runner.invoke(app, ["ingest", "--help"])
    assert res.exit_code == 0
    for fmt in ("highd", "ngsim", "commonroad", "sumo", "mcap", "--workers", "--location"):
        assert fmt in res.output


def test_misspelt_column(tmp_path):
    src = _recording(tmp_path, lambda ls: [ls[0].replace("xVelocity", "xVelocty")] + ls[1:])
    _fails(
        ["ingest", str(src), "--format", "highd"],
        tmp_path / "o.parquet",
        "07_tracks.csv",
        "'xVelocity'",
        "found 'xVelocty'",
    )


def test_missing_sibling_file(tmp_path):
    src = _recording(tmp_path)
    (src.parent / "07_tracksMeta.csv").unlink()
    _fails(
        ["ingest", str(src), "--format", "highd"],
        tmp_path / "o.parquet",
        "07_tracksMeta.csv",
        "file not found",
    )


def test_empty_file(tmp_path):
    src = _recording(tmp_path, lambda ls: [])
    _fails(["ingest", str(src), "--format", "highd"], tmp_path / "o.parquet", "07_tracks.csv", "empty")


def test_header_only_file(tmp_path):
    src = _recording(tmp_path, lambda ls: ls[:1])
    _fails(["ingest", str(src), "--format", "highd"], tmp_path / "o.parquet", "07_tracks.csv", "no rows")


def test_nan_position(tmp_path):
    src = _recording(tmp_path, lambda ls: ls[:2] + [ls[2].replace("11.00,15.60", "nan,15.60", 1)] + ls[3:])
    _fails(
        ["ingest", str(src), "--format", "highd"],
        tmp_path / "o.parquet",
        "07_tracks.csv",
        "x is nan (NaN or infinite",
        "id 1, frame 2",
    )


def test_non_monotonic_frames(tmp_path):
    src = _recording(tmp_path, lambda ls: [ls[0], ls[2], ls[1], *ls[3:]])
    _fails(
        ["ingest", str(src), "--format", "highd"],
        tmp_path / "o.parquet",
        "07_tracks.csv",
        "non-monotonic frames within track 1",
    )


def test_duplicate_rows(tmp_path):
    src = _recording(tmp_path, lambda ls: [*ls[:3], ls[2], *ls[3:]])
    _fails(
        ["ingest", str(src), "--format", "highd"],
        tmp_path / "o.parquet",
        "07_tracks.csv",
        "duplicate (track, frame)",
        "frame 2",
    )


def test_unknown_format(tmp_path):
    err = _fails(["ingest", str(DATA), "--format", "kitti"], tmp_path / "o.parquet", "kitti")
    assert "highd" in err
    with pytest.raises(InputError, match="unknown format 'kitti'"):
        ingest([DATA], "kitti", tmp_path / "o.parquet")


def test_ngsim_wrong_layout(tmp_path):
    p = tmp_path / "trajectories.txt"
    p.write_text("1 100 3 1113433136100 18.0 100.0 1 1 15.0 6.0 2 50.0 1.0 2 0 0 0.0\n")  # 17 fields
    _fails(
        ["ingest", str(p), "--format", "ngsim"],
        tmp_path / "o.parquet",
        "trajectories.txt",
        "17 fields, expected 18",
    )


def test_wrong_format_for_the_file(tmp_path):
    # a highD CSV given as SUMO FCD
    _fails(
        ["ingest", str(DATA / "07_tracks.csv"), "--format", "sumo"],
        tmp_path / "o.parquet",
        "07_tracks.csv",
        "not a SUMO FCD file",
    )


def test_missing_source(tmp_path):
    _fails(
        ["ingest", str(tmp_path / "nope.txt"), "--format", "ngsim"],
        tmp_path / "o.parquet",
        "nope.txt",
        "file not found",
    )


def test_bad_second_recording_leaves_nothing(tmp_path):
    # the first recording is fine, the second is broken: the whole output must not appear
    bad = _recording(tmp_path, lambda ls: [*ls[:3], ls[2], *ls[3:]])
    _fails(
        ["ingest", str(DATA / "08_tracks.csv"), str(bad), "--format", "highd"],
        tmp_path / "o.parquet",
        "duplicate",
    )
