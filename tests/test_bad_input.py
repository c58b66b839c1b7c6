"""No bad input is accepted: cut files, non-finite numbers, bad option values. Each is refused with one
line naming the file (or the option) and the problem.

Cut files: a row-oriented text file cut *inside* a line is always refused (it has no final newline); a
highD tracks file cut at a line boundary is refused too (its tracks are shorter than tracksMeta says);
SUMO FCD and CommonRoad XML are refused at every cut point (the root element is not closed). An NGSIM
file cut exactly at a line boundary is indistinguishable from a shorter file and is read as one.

Non-finite numbers: every spelling the parsers accept (``inf``, ``-Infinity``, ``1e999``, ``nan``, ...)
in positions, speeds, sizes, rates and lane markings, in every format.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import polars as pl
import pytest
from test_ingest_commonroad import scene_xml
from test_ingest_ngsim import write_csv, write_text
from test_ingest_sumo import VTYPES
from test_ingest_sumo import write_xml as write_fcd
from test_train_predict_evaluate import REC, _tracks
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import ingest, ngsim
from xtrack.pipeline.ingest.validate import validate_tracks
from xtrack.pipeline.predict import predict
from xtrack.pipeline.predict_config import PredictConfig
from xtrack.pipeline.schema import RecordingMeta

runner = CliRunner(env={"COLUMNS": "300"})


@pytest.fixture
def art(stage_artifacts) -> dict[str, Path]:
    return stage_artifacts  # (read-only here)


HIGHD = Path(__file__).parent / "data" / "highd"
#: every spelling of a non-finite number that polars' CSV reader, float() and numpy accept
NON_FINITE = ("inf", "-inf", "+inf", "INF", "Inf", "infinity", "Infinity", "-Infinity", "+Infinity", "1e999",
              "-1e999", "nan", "NaN", "NAN", "+nan", "-nan")


def _refused(fn, path: Path, *needles: str) -> str:
    """``fn()`` raises InputError naming ``path`` (and ``needles``), with a one-line message."""
    with pytest.raises(InputError) as e:
        fn()
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def _cut_points(data: bytes, start: int, step: int) -> list[int]:
    """Every ``step``-th offset from ``start``, every line boundary and the last 40 bytes (the last line)."""
    ends = {i + 1 for i, b in enumerate(data) if b == ord("\n")}
    return sorted(({*range(start, len(data), step), *range(max(start, len(data) - 40), len(data))} | ends)
                  - {len(data)})


# ----------------------------------------------------------------------------------------------------
# cut files
def _highd(tmp_path: Path) -> Path:
    d = tmp_path / "rec"
    d.mkdir(exist_ok=True)
    for p in HIGHD.glob("07_*"):
        shutil.copy(p, d / p.name)
    return d / "07_tracks.csv"


@pytest.mark.parametrize("part", ["tracks", "tracksMeta", "recordingMeta"])
def test_highd_file_cut_anywhere_is_refused(part, tmp_path):
    unit = _highd(tmp_path)
    f = unit.parent / f"07_{part}.csv"
    data = f.read_bytes()
    for cut in _cut_points(data, 0, 5):
        f.write_bytes(data[:cut])
        _refused(lambda: ingest([unit], "highd", tmp_path / "o.parquet"), f)
    f.write_bytes(data)
    assert ingest([unit], "highd", tmp_path / "o.parquet")["rows"] > 0  # the whole file is fine


def test_issue_example_cut_inside_a_tracks_line(tmp_path):
    """The reported case: a line cut inside a number (height "1.90" -> "1.") ingested with exit 0, a wrong
    width and nulls in vx and lane."""
    unit = _highd(tmp_path)
    text = unit.read_text()
    cut = text[: text.rindex(",1.90,") + 3]  # ..., x, y, width, height "1."
    unit.write_text(cut)
    res = runner.invoke(app, ["ingest", str(unit), "--format", "highd", "--out", str(tmp_path / "o.parquet")])
    assert res.exit_code == 2 and "ends inside a line" in res.stderr and str(unit) in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o.parquet").exists()


@pytest.mark.parametrize("layout", ["text", "csv"])
def test_ngsim_file_cut_inside_a_line_is_refused(layout, tmp_path):
    f = (write_text if layout == "text" else write_csv)(tmp_path / f"t.{'txt' if layout == 'text' else 'csv'}")
    data = f.read_bytes()
    ends = {i + 1 for i, b in enumerate(data) if b == ord("\n")}
    first = data.index(b"\n") + 1  # after the header (csv) / the first row (text)
    for cut in _cut_points(data, first, 3):
        f.write_bytes(data[:cut])
        if cut in ends and (layout == "text" or cut > first):
            # at a line boundary: a shorter but complete file (undetectable, documented), read as such
            ((df, _),) = ngsim.read(f, location="us-101")
            validate_tracks(df, f)
        else:
            _refused(lambda: ingest([f], "ngsim", tmp_path / "o.parquet", location="us-101"), f)


def test_sumo_fcd_cut_anywhere_is_refused(tmp_path):
    vt = tmp_path / "vtypes.json"
    vt.write_text(json.dumps(VTYPES))
    f = write_fcd(tmp_path / "fcd.xml")
    data = f.read_bytes()
    for cut in _cut_points(data, data.index(b"<fcd-export"), 11):
        if data[:cut].rstrip() == data.rstrip():
            continue  # only the final newline cut: the document is complete
        f.write_bytes(data[:cut])
        _refused(lambda: ingest([f], "sumo", tmp_path / "o.parquet", vtypes=vt), f)


def test_commonroad_cut_anywhere_is_refused(tmp_path):
    f = tmp_path / "TST_Road-7_2_T-1.xml"
    data = scene_xml().encode()
    for cut in range(1, len(data), 97):
        f.write_bytes(data[:cut])
        _refused(lambda: ingest([f], "commonroad", tmp_path / "o.parquet"), f)


# ----------------------------------------------------------------------------------------------------
# non-finite numbers
def _replace_field(f: Path, line: int, col: str, value: str) -> None:
    lines = f.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line].split(",")
    fields[header.index(col)] = value
    lines[line] = ",".join(fields)
    f.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("col", ["x", "y", "width", "height", "xVelocity", "yAcceleration"])
def test_highd_non_finite_tracks_values_are_refused(col, tmp_path):
    unit = _highd(tmp_path)
    orig = unit.read_text()
    for v in NON_FINITE:
        unit.write_text(orig)
        _replace_field(unit, 2, col, v)
        _refused(lambda: ingest([unit], "highd", tmp_path / "o.parquet"), unit, f"{col} is ", "id 1, frame 2")


def test_highd_non_finite_rate_and_markings_are_refused(tmp_path):
    unit = _highd(tmp_path)
    meta = unit.parent / "07_recordingMeta.csv"
    orig = meta.read_text()
    for v in NON_FINITE:
        for col, value in (("frameRate", v), ("upperLaneMarkings", f"1.00;{v};8.00")):
            meta.write_text(orig)
            _replace_field(meta, 1, col, value)
            _refused(lambda: ingest([unit], "highd", tmp_path / "o.parquet"), meta)


@pytest.mark.parametrize("field", [4, 5, 8, 11])  # Local_X, Local_Y, v_Length, v_Vel
def test_ngsim_non_finite_values_are_refused(field, tmp_path):
    f = write_text(tmp_path / "t.txt")
    lines = f.read_text().splitlines()
    for v in NON_FINITE:
        parts = lines[1].split()
        parts[field] = v
        f.write_text("\n".join([lines[0], "   ".join(parts), *lines[2:]]) + "\n")
        _refused(lambda: ingest([f], "ngsim", tmp_path / "o.parquet"), f, "NaN or infinite")


@pytest.mark.parametrize("tag, needle", [("<x>", "non-finite position/point/x"),
                                         ("<velocity><exact>", "non-finite velocity/exact"),
                                         ("<orientation><exact>", "non-finite orientation/exact"),
                                         ("<length>", "length/width must be finite and > 0")])
def test_commonroad_non_finite_values_are_refused(tag, needle, tmp_path):
    f = tmp_path / "TST_Road-7_2_T-1.xml"
    xml = scene_xml()
    i = xml.index(tag, xml.index("<obstacle")) + len(tag)
    j = xml.index("<", i)
    for v in NON_FINITE:
        f.write_text(xml[:i] + v + xml[j:])
        _refused(lambda: ingest([f], "commonroad", tmp_path / "o.parquet"), f, needle)


def test_commonroad_bad_time_steps_are_refused(tmp_path):
    f = tmp_path / "TST_Road-7_2_T-1.xml"
    xml = scene_xml()
    for dt in ("0", "-0.1", "inf", "nan", ""):
        f.write_text(xml.replace('timeStepSize="0.1"', f'timeStepSize="{dt}"'))
        _refused(lambda: ingest([f], "commonroad", tmp_path / "o.parquet"), f, "timeStepSize > 0")
    i = xml.index("<time><exact>", xml.index("<trajectory>")) + len("<time><exact>")
    f.write_text(xml[:i] + "-3" + xml[xml.index("<", i):])
    _refused(lambda: ingest([f], "commonroad", tmp_path / "o.parquet"), f, "negative time step -3")


@pytest.mark.parametrize("attr", ["x", "y", "speed", "acceleration"])
def test_sumo_non_finite_values_are_refused(attr, tmp_path):
    vt = tmp_path / "vtypes.json"
    vt.write_text(json.dumps(VTYPES))
    f = write_fcd(tmp_path / "fcd.xml")
    orig = f.read_text()
    for v in NON_FINITE:
        i = orig.index(f' {attr}="') + len(attr) + 3
        f.write_text(orig[:i] + v + orig[orig.index('"', i):])
        _refused(lambda: ingest([f], "sumo", tmp_path / "o.parquet", vtypes=vt), f)
    for v in ("inf", "nan", "0", "-4"):
        vt.write_text(json.dumps({**VTYPES, "car": {"length": float(v), "width": 1.8}}))
        f.write_text(orig)
        _refused(lambda: ingest([f], "sumo", tmp_path / "o.parquet", vtypes=vt), vt, "finite and > 0")


def _canonical() -> pl.DataFrame:
    return _tracks().head(20)


@pytest.mark.parametrize("col", [c.name for c in schema.TRACKS if c.dtype == pl.Float64])
def test_validate_tracks_refuses_non_finite_floats_in_every_column(col):
    """The safety net every adapter's frames go through (mcap logs included)."""
    df = _canonical().with_columns(pl.col(col).fill_null(0.0))
    for v in (math.inf, -math.inf, math.nan):
        bad = df.with_columns(pl.when(pl.int_range(pl.len()) == 3).then(v).otherwise(pl.col(col)).alias(col))
        _refused(lambda bad=bad: validate_tracks(bad, "src.x"), Path("src.x"), col)


@pytest.mark.parametrize("col", [c.name for c in schema.TRACKS if not c.nullable])
def test_validate_tracks_refuses_missing_values_where_the_schema_has_none(col):
    df = _canonical()
    bad = df.with_columns(pl.when(pl.int_range(pl.len()) == 3).then(None).otherwise(pl.col(col)).alias(col))
    _refused(lambda: validate_tracks(bad, "src.x"), Path("src.x"), col)


def test_derive_refuses_an_infinite_position_in_a_tracks_table(tmp_path):
    """The issue's case: derive turned an infinite x into infinite speeds with exceeds_bounds false."""
    recs = {REC: RecordingMeta(REC, 10.0, True, "synthetic").to_json()}
    df = _tracks().with_columns(pl.when(pl.int_range(pl.len()) == 5).then(math.inf).otherwise(pl.col("x_m"))
                                .alias("x_m"))
    tracks = tmp_path / "tracks.parquet"
    io.write_parquet(df, tracks, {"stage": "ingest", "recordings": recs})
    res = runner.invoke(app, ["derive", str(tracks), "--out", str(tmp_path / "d.parquet")])
    assert res.exit_code == 2 and "non-finite or missing position" in res.stderr, res.output
    assert "track 1 frame 5" in res.stderr and not (tmp_path / "d.parquet").exists()


# ----------------------------------------------------------------------------------------------------
# bad option values: one line, exit 2, before any work
@pytest.mark.parametrize("args, needle", [
    (["balance", "{derived}", "--seed", "-1"], "--seed must be an integer >= 0"),
    (["balance", "{derived}", "--stride-s", "inf"], "--stride-s must be a finite number > 0"),
    (["balance", "{derived}", "--history-s", "nan"], "--history-s must be a finite number > 0"),
    (["derive", "{tracks}", "--window-s", "inf"], "--window-s must be a finite number > 0"),
    (["derive", "{tracks}", "--standstill-mps", "nan"], "--standstill-mps must be a finite number >= 0"),
    (["window", "{derived}", "{scenarios}", "--rate-hz", "inf"], "--rate-hz must be a finite number > 0"),
    (["train", "{windows}", "--seed", "-1"], "--seed"),
])
def test_bad_option_values_are_one_line(args, needle, art, tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(app, [a.format(**{k: str(v) for k, v in art.items()}) for a in args] + ["--out", str(out)])
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.output
    assert not out.exists()


# ----------------------------------------------------------------------------------------------------
# smaller items of the issue
def test_predictions_do_not_depend_on_where_the_workdir_lies(art, tmp_path):
    """A copied workdir keeps its content hashes: predictions record the run's name and checkpoint hash."""
    outs = []
    for name in ("a", "b"):
        wd = tmp_path / name / "deep" if name == "b" else tmp_path / name
        (wd / "predictions").mkdir(parents=True)
        shutil.copy(art["windows"], wd / "windows.parquet")
        shutil.copytree(art["run"], wd / "runs" / "m")
        out = wd / "predictions" / "m.parquet"
        predict(wd / "windows.parquet", out, PredictConfig(source=str(wd / "runs" / "m"), split="all"))
        outs.append(out)
    assert io.read_meta(outs[0])["source"]["run"] == "m"
    assert outs[0].read_bytes() == outs[1].read_bytes()
    assert io.hash_file(outs[0].with_suffix("").with_suffix(".attention.parquet")) == io.hash_file(
        outs[1].with_suffix("").with_suffix(".attention.parquet"))


def test_predict_evaluate_viz_warn_nothing_and_leave_nothing_in_the_temp_folder(art, tmp_path):
    """In a fresh process (torch warns once per process): no UserWarning (torch's non-writable-array warning
    was printed by evaluate and viz) and no file left in the temporary folder (torch-geometric's generated
    ``GATConv_propagate_*.py``). torch's own per-user cache folder ``torchinductor_<user>`` (created empty
    by ``import torch._dynamo``, shared by every process of the user) is the only thing allowed there."""
    tmp = tmp_path / "tmpdir"
    tmp.mkdir()
    run = art["run"]
    script = textwrap.dedent(f"""
        import warnings
        warnings.simplefilter("error", UserWarning)
        from xtrack.cli.main import app
        for args in (["predict", {str(run)!r}, {str(art['windows'])!r}, "--out", {str(tmp_path / 'p.parquet')!r}],
                     ["viz", "--windows", {str(art['windows'])!r}, "--predictions", {str(tmp_path / 'p.parquet')!r},
                      "--out", {str(tmp_path / 'v.rrd')!r}],
                     ["evaluate", {str(tmp_path / 'p.parquet')!r}, "--windows", {str(art['windows'])!r},
                      "--out", {str(tmp_path / 'rep')!r}]):
            try:
                app(args)
            except SystemExit as e:
                assert e.code in (0, None), (args, e.code)
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                         env=dict(os.environ, TMPDIR=str(tmp)))
    assert res.returncode == 0, res.stderr
    assert "Warning" not in res.stderr, res.stderr
    left = [p for p in tmp.rglob("*") if not (p.is_dir() and p.name.startswith("torchinductor_"))]
    assert left == [], left
    assert (tmp_path / "v.rrd").is_file() and (tmp_path / "rep" / "metrics.json").is_file()


def test_a_checkpoint_that_does_not_fit_its_model_is_one_whole_line(art, tmp_path):
    """torch's state-dict errors span lines; they used to be cut at 200 characters, mid-word."""
    import torch

    ck = torch.load(art["run"] / "best.pt", weights_only=True)
    sd = ck["state_dict"]
    first = next(iter(sd))
    cases = {
        "missing": {k: v for k, v in sd.items() if k != first},
        "unexpected": {**sd, "extra.weight": torch.zeros(1)},
        "shape": {**sd, first: torch.zeros(*(s + 1 for s in sd[first].shape))},
    }
    for name, state in cases.items():
        bad = tmp_path / f"{name}.pt"
        torch.save({**ck, "state_dict": state}, bad)
        res = runner.invoke(app, ["predict", str(bad), str(art["windows"]), "--out", str(tmp_path / "p.parquet")])
        assert res.exit_code == 2, res.output
        err = res.stderr.strip()
        assert len(err.splitlines()) == 1 and "checkpoint weights do not fit its model config" in err, err
        assert err.endswith((")", " ...)")) and (name == "shape" or f"1 {name} (first: " in err), err


def test_frame_steps_of_grouped_rows_equal_the_windowed_difference():
    """validate_tracks' per-row frame steps: rows grouped track by track (one recording, track ids never
    decreasing: the fast path) and any other layout give the windowed difference within each (recording,
    track), repeated and backward frames included."""
    import numpy as np

    from xtrack.pipeline.ingest.validate import _frame_steps
    from xtrack.pipeline.schema import FRAME, RECORDING_ID, TRACK_ID

    rng = np.random.default_rng(0)
    for trial in range(30):
        n = int(rng.integers(1, 60))
        track = rng.integers(0, 5, size=n)
        rec = rng.choice(["01", "02"], size=n) if trial % 3 == 2 else np.full(n, "01")
        if trial % 3 == 0:
            track = np.sort(track)  # grouped: the fast path
        df = pl.DataFrame({RECORDING_ID: rec, TRACK_ID: track.astype(np.int64),
                           FRAME: rng.integers(0, 8, size=n).astype(np.int64)})  # repeats and steps back
        want = df.select((pl.col(FRAME) - pl.col(FRAME).shift(1)).over(RECORDING_ID, TRACK_ID).alias("d"),
                         pl.col(TRACK_ID), pl.col(FRAME))
        assert _frame_steps(df).equals(want), trial
