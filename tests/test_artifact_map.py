"""Who writes and who reads each artifact (issue 24: "every artifact read and written in one module"),
measured by a scan of the source like ``tests/test_layers.py``'s import scan.

Every low-level file access of the production modules and the docs scripts is found in the syntax tree: a
read is a call of ``read_parquet`` / ``scan_parquet`` / ``read_meta`` / ``read_bytes`` / ``load`` /
``loads``, a write one of ``write_parquet`` / ``ParquetStreamWriter`` / ``save`` / ``atomic_path``. A call
touches an artifact when its text with the name of the function around it matches the artifact's pattern
in :data:`PATTERNS` (unless the call names another input, :data:`OTHER_INPUTS`) (``what="windows artifact"``, ``out / METRICS_JSON``, ...). Readers going
through the artifact's own module (``load_windows``, ``read_attention``, ``load_checkpoint``) are not file
accesses and do not count.

:data:`EXPECTED` states the map as it is; ``test_the_map_is_as_stated`` keeps the statement honest (a new
writer or reader fails it until stated here). The one-writer / one-reader tests hold for every artifact;
an artifact that gains a second writer or reader is either moved back into its module or stated in
:data:`GAPS` (a strict ``xfail`` naming what should move): the gap is measured, not hidden.
"""

from __future__ import annotations

import ast
import re

import polars as pl
import pytest
from test_layers import MODULES, REPO

from xtrack.pipeline import io, predictions, report, schema
from xtrack.pipeline.errors import InputError

READS = {"read_parquet", "scan_parquet", "read_meta", "read_bytes", "load", "loads"}
WRITES = {"write_parquet", "ParquetStreamWriter", "save", "atomic_path"}
PATTERNS = {
    "windows": r"window",
    "predictions": r"pred",
    "attention": r"attention|\batt",
    "checkpoint": r"checkpoint|BytesIO|\bBEST\b|\bLAST\b",
    "report": r"METRICS_JSON|metrics\.json|report|_models\b",  # (docs/results_tables.py: ``_models(path)``)
}
#: the files besides the five artifacts that the same functions read
OTHER_INPUTS = r"derived|scenarios|tracks|CONFIG_FILE|train_config|stamp"
#: artifact -> (writer modules, reader modules), as the code stands
EXPECTED: dict[str, tuple[set[str], set[str]]] = {
    "windows": ({"xtrack.pipeline.window"}, {"xtrack.pipeline.windows"}),
    "predictions": ({"xtrack.pipeline.predictions"}, {"xtrack.pipeline.predictions"}),
    "attention": ({"xtrack.pipeline.attention"}, {"xtrack.pipeline.attention"}),
    "checkpoint": ({"xtrack.pipeline.checkpoint"}, {"xtrack.pipeline.checkpoint"}),
    "report": ({"xtrack.pipeline.report"}, {"xtrack.pipeline.report"}),
}
#: what the issue still wants moved, per artifact and direction (none now: every artifact has one writer and
#: one reader module; a gap found later is stated here, as a strict xfail, until it is fixed)
GAPS: dict[tuple[str, str], str] = {}


def _sources() -> dict[str, object]:
    return dict(MODULES) | {f"docs.{p.stem}": p for p in sorted((REPO / "docs").glob("*.py"))}


def _scan() -> dict[str, tuple[set[str], set[str]]]:
    found: dict[str, tuple[set[str], set[str]]] = {a: (set(), set()) for a in PATTERNS}

    def visit(node: ast.AST, func: str, mod: str) -> None:
        for child in ast.iter_child_nodes(node):
            inner = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else func
            if isinstance(child, ast.Call):
                f = child.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
                if name in READS or name in WRITES:
                    write = name in WRITES
                    call = ast.unparse(child)
                    # a call's file is often just ``out`` or ``p``: the function around it says what it is,
                    # unless the call names another table (``window`` reads the derived one)
                    text = call if re.search(OTHER_INPUTS, call) else f"{inner} {call}"
                    for art, rx in PATTERNS.items():
                        if re.search(rx, text):
                            found[art][0 if write else 1].add(mod)
            visit(child, inner, mod)

    for mod, path in _sources().items():
        visit(ast.parse(path.read_text(), str(path)), "", mod)
    return found


SCAN = _scan()


def test_the_map_is_as_stated():
    assert SCAN == EXPECTED


def _cases(direction: str):
    i = 0 if direction == "writers" else 1
    for art in PATTERNS:
        gap = GAPS.get((art, direction))
        marks = [pytest.mark.xfail(strict=True, reason=f"issue 24: {gap}")] if gap else []
        yield pytest.param(art, i, id=art, marks=marks)


@pytest.mark.parametrize(("artifact", "i"), list(_cases("writers")))
def test_one_writer(artifact, i):
    assert len(SCAN[artifact][i]) == 1, sorted(SCAN[artifact][i])


@pytest.mark.parametrize(("artifact", "i"), list(_cases("readers")))
def test_one_reader(artifact, i):
    assert len(SCAN[artifact][i]) == 1, sorted(SCAN[artifact][i])


# ----------------------------------------------------------------------------------------------------
# Each artifact module's writer and reader agree (the windows' round trip: tests/test_window.py).
def _predictions(track: int, model: str) -> pl.DataFrame:
    """Two modes x three steps of one window, in the schema's columns."""
    rows = [("r", track, 10, mode, (0.7, 0.3)[mode], step, 10 + step, 0.2 * step, float(step), 0.5, float(step),
             float(mode), model) for mode in (0, 1) for step in (1, 2, 3)]
    return schema.conform(pl.DataFrame(rows, schema=schema.names(schema.PREDICTIONS), orient="row"),
                          schema.PREDICTIONS)


def test_predictions_round_trip(tmp_path):
    p, q = tmp_path / "a.parquet", tmp_path / "b.parquet"
    meta = {"stage": predictions.STAGE, "model": "m"}
    predictions.check_predictions_output(p)
    predictions.write_predictions(_predictions(1, "m"), p, meta)
    back, seen = predictions.read_predictions([p])
    assert back.equals(_predictions(1, "m")) and seen == {"m": p}
    assert predictions.read_predictions_meta(p) == meta
    scored = predictions.read_scored(p, schema.names(schema.PREDICTIONS), [schema.SCALE_X_LOCAL_M])
    assert scored[schema.SCALE_X_LOCAL_M].null_count() == scored.height == 6  # absent optional column: null
    predictions.write_predictions(_predictions(2, "m"), q, meta)
    with pytest.raises(InputError, match="model 'm' also appears in") as e:
        predictions.read_predictions([p, q])
    assert str(q) in str(e.value)
    both, _ = predictions.read_predictions([p, q], one_file_per_model=False)  # (export-mcap's reading)
    assert both.height == 12
    predictions.write_predictions(_predictions(3, "m").head(0), q, meta)
    with pytest.raises(InputError, match="has no rows") as e:
        predictions.read_scored(q, schema.names(schema.PREDICTIONS), [])
    assert str(q) in str(e.value)
    tracks = tmp_path / "t.parquet"
    io.write_parquet(_predictions(1, "m"), tracks, {"stage": "ingest"})
    with pytest.raises(InputError, match="an xtrack ingest artifact, not an xtrack predictions file"):
        predictions.check_predictions_output(tracks)  # a predictions path holds only predictions


def test_report_round_trip(tmp_path):
    hs = [1, 2, 3, 4, 5]
    rep = {"windows": {"file": "w.parquet", "hash": "0"}, "dt_s": 0.2, "horizons_s": hs, "same_window_set": True,
           "models": [{"model": "cv", "n_windows": 3, "rmse": {f"{h}s": 0.5 * h for h in hs}}]}
    out = tmp_path / "report"
    report.check_report_output(out)
    md = report.write_report(rep, out)
    assert report.read_report(out / report.METRICS_JSON) == rep
    assert (out / report.METRICS_MD).read_text() == md == report.render_markdown(rep)
    assert sorted(p.name for p in out.iterdir()) == sorted([io.MANIFEST, report.METRICS_JSON, report.METRICS_MD,
                                                            report.PLOT])
    report.check_report_output(out)  # its own earlier report may be replaced
