"""Input checks shared by every ingest adapter; each failure is one ``InputError(file, problem)``.

Two kinds of check:

* on the *source* file before parsing: :func:`check_file` (missing / empty), :func:`check_columns`
  (missing or misspelt column names, with the closest name found), :func:`check_field_count`
  (wrong layout of a header-less text file);
* on the *source* rows an adapter parsed: :func:`check_text_complete` (a text file cut inside its last
  line), :func:`check_values` (missing values, NaN / inf under any spelling, named by source column),
  :func:`first_duplicate` (a key, e.g. vehicle and time, that two rows share);
* on the *canonical* frame an adapter produced: :func:`validate_tracks` (schema, NaN positions, missing
  values in non-nullable columns, non-finite floats, duplicate (track, frame) rows, frames that go
  backwards within a track). The dispatcher runs it on every frame of every adapter.
"""

from __future__ import annotations

import difflib
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from xml.parsers import expat

import polars as pl

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io import check_file  # noqa: F401  (re-exported for the adapters)
from xtrack.pipeline.io import sort_tracks as io_sort_tracks
from xtrack.pipeline.schema import (
    FRAME,
    LENGTH_M,
    RECORDING_ID,
    TRACK_ID,
    TRACKS,
    WIDTH_M,
    X_M,
    Y_M,
    RecordingMeta,
    names,
    polars_schema,
)

# ----------------------------------------------------------------------------------------------------
# XML: every XML source (SUMO FCD / net / vType files, CommonRoad) is read by expat with entity
# declarations refused outright: no source format declares entities, and a declared one is how a small file
# expands to gigabytes (expat would stop a "billion laughs" only after seconds of work) or names another file.
_XML_CHUNK = 1 << 16


class _Stop(Exception):
    """Raised by a handler to end an expat parse early (the prolog was read)."""


def _refuse_entities(path: Path) -> Callable[..., None]:
    def handler(name, *_) -> None:
        raise InputError(path, f"XML declares an entity ({name!r}): xtrack does not expand entities; "
                               "refusing the file")
    return handler


def xml_parser(path: str | Path) -> expat.XMLParserType:
    """An expat parser for ``path`` that refuses entity declarations (set its element handlers and call
    :func:`parse_xml_stream`). External entities are never resolved."""
    p = expat.ParserCreate()
    p.EntityDeclHandler = _refuse_entities(Path(path))
    p.SetParamEntityParsing(expat.XML_PARAM_ENTITY_PARSING_NEVER)
    return p


def parse_xml_stream(parser: expat.XMLParserType, path: str | Path, what: str) -> None:
    """Feed the file to ``parser`` in chunks (bounded memory); InputError naming the file when it is not
    well-formed XML (a cut file never is)."""
    path = check_file(path)
    try:
        with open(path, "rb") as f:
            while chunk := f.read(_XML_CHUNK):
                parser.Parse(chunk, False)
            parser.Parse(b"", True)
    except expat.ExpatError as e:
        where = f"{expat.ErrorString(e.code)} at line {e.lineno}, column {e.offset}"
        if (e.lineno, e.offset) == (1, 0):
            raise InputError(path, f"not a {what} (not a well-formed XML file: {where})") from None
        raise InputError(path, f"not a well-formed XML file ({where}): the {what} is cut short or damaged") from None


def parse_xml(path: str | Path, what: str) -> ET.Element:
    """The root element of an XML file, its prolog first checked by :func:`xml_parser` (no entities)."""
    path = check_file(path)
    p = xml_parser(path)

    def root(*_) -> None:
        raise _Stop

    p.StartElementHandler = root
    try:
        parse_xml_stream(p, path, what)
    except _Stop:
        pass  # the root element started: no declaration can follow
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as e:
        raise InputError(path, f"not a well-formed {what} ({e})") from None


def read_lines(path: str | Path, column: str = "line") -> pl.DataFrame:
    """Every line of a text file as one String column (no CSV parsing: \x1f never occurs in the formats
    read this way, quotes are not special). An empty file -> InputError."""
    try:
        return pl.read_csv(path, has_header=False, new_columns=[column], separator="\x1f", quote_char=None,
                           schema_overrides={column: pl.String})
    except pl.exceptions.NoDataError:
        raise InputError(path, "file is empty") from None


def read_header(path: str | Path, sep: str = ",") -> list[str]:
    """Column names of the first line of a delimited text file (empty file -> InputError)."""
    path = check_file(path)
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        line = f.readline().strip()
    if not line:
        raise InputError(path, "file is empty (no header line)")
    return [c.strip().strip('"') for c in line.split(sep)]


def check_columns(
    path: str | Path, found: Sequence[str], expected: Iterable[str], what: str = "file"
) -> None:
    """InputError naming the first expected column that is missing and the closest name in ``found``."""
    have = set(found)
    missing = [c for c in expected if c not in have]
    if not missing:
        return
    extra = [c for c in found if c not in set(expected)]
    parts = []
    for c in missing:
        close = difflib.get_close_matches(c, extra, n=1, cutoff=0.6) or difflib.get_close_matches(
            c.lower(), [e.lower() for e in extra], n=1, cutoff=0.6
        )
        parts.append(f"'{c}'" + (f" (found '{_original(close[0], extra)}')" if close else ""))
    raise InputError(path, f"not a valid {what}: missing column {', '.join(parts)}")


def _original(name: str, candidates: Sequence[str]) -> str:
    return next((c for c in candidates if c == name or c.lower() == name), name)


def check_field_count(path: str | Path, expected: int, what: str, sample_lines: int = 5) -> None:
    """InputError unless the first non-blank lines of a whitespace-separated file have ``expected`` fields."""
    path = check_file(path)
    seen = 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            n = len(line.split())
            if n != expected:
                raise InputError(path, f"not a {what}: line {lineno} has {n} fields, expected {expected}")
            seen += 1
            if seen == sample_lines:
                break
    if seen == 0:
        raise InputError(path, "file is empty")


def check_text_complete(path: str | Path, what: str) -> None:
    """InputError unless the text file ends with a newline.

    Every writer of the row-oriented text formats read here (highD CSVs, NGSIM) ends each line, the last
    one included, with a newline; a file that ends inside a line was cut (an interrupted copy or download),
    and its last value may be cut too (``2.5`` -> ``2.``) without any other sign. A file cut exactly at
    a line boundary looks like a shorter complete file: the highD reader catches that case with the
    per-track frame counts of tracksMeta; for NGSIM it is undetectable.
    """
    path = Path(path)
    with open(path, "rb") as f:
        f.seek(0, 2)
        if f.tell() == 0:
            raise InputError(path, "file is empty")
        f.seek(-1, 2)
        last = f.read(1)
    if last != b"\n":
        raise InputError(path, f"{what} ends inside a line (no newline at the end): the file looks cut short; "
                               "if it is complete, add a newline at its end")


def check_values(df: pl.DataFrame, path: str | Path, required: Iterable[str], floats: Iterable[str],
                 ident: Sequence[str] = ()) -> None:
    """Source rows: no missing value in ``required`` columns, no NaN / inf (any spelling the parser read:
    ``inf``, ``-Infinity``, ``1e999``, ``nan``, ...) in ``floats``. InputError names the source column,
    the count and the first row (by its ``ident`` columns, e.g. vehicle id and frame, and its row number)."""
    def where(bad: pl.DataFrame) -> str:
        r = bad.row(0, named=True)
        who = ", ".join(f"{c} {r[c]}" for c in ident)
        return f"first: {who + ', ' if who else ''}data row {r['__row'] + 1}"

    rows = df.with_row_index("__row")
    for c in required:
        if df[c].null_count():
            bad = rows.filter(pl.col(c).is_null())
            raise InputError(path, f"{bad.height} row(s) with an empty or missing {c} (the file is cut short "
                                   f"or damaged), {where(bad)}")
    floats = list(floats)
    # one pass over every float column (polars evaluates the expressions together), the row search only
    # for the first faulty column
    flags = df.select([(pl.col(c).is_nan() | pl.col(c).is_infinite()).any() for c in floats]).row(0) \
        if floats else ()
    for c, flagged in zip(floats, flags):
        if flagged:
            bad = rows.filter(pl.col(c).is_nan() | pl.col(c).is_infinite())
            raise InputError(path, f"{bad.height} row(s) where {c} is {bad[c][0]} (NaN or infinite: positions, "
                                   f"speeds and sizes must be finite numbers), {where(bad)}")


def first_duplicate(df: pl.DataFrame, keys: Sequence[str]) -> dict | None:
    """The first row (source order) whose ``keys`` columns another row repeats, by column name; None when
    every key is unique. (Each adapter words the error for its own key: a vehicle at a time, a track at a
    frame.)"""
    dup = df.filter(pl.struct(*keys).is_duplicated())
    return dup.row(0, named=True) if dup.height else None


def values_in_range(path: str | Path, frames: Iterable):
    """``frames`` (an adapter's ``read``) with every value that does not fit its column reported as one
    InputError naming the file: a strict cast that overflows (NGSIM Lane_ID 99999999999 into Int32, SUMO
    time 1e300 / 0.04 s into an Int64 frame, a lane index above 2^31, CommonRoad step 1e19) or a range too
    wide for the neighbour search. The one place that bounds the integers of every reader."""
    try:
        yield from frames
    except (pl.exceptions.InvalidOperationError, OverflowError) as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"a value does not fit its column ({text})") from None


def validate_meta(meta: RecordingMeta, path: str | Path) -> None:
    """Every adapter's RecordingMeta: the types of its fields and a frame rate that is a finite number of
    ``schema.FRAME_RATE_RANGE_HZ`` (checked once here, whatever the source says: a CSV column, an XML
    attribute, an mcap metadata record, a time step)."""
    why = meta.problem()
    if why is not None:
        raise InputError(path, why)


def validate_tracks(df: pl.DataFrame, path: str | Path) -> None:
    """Check a canonical TRACKS frame (one recording or several); InputError(path, problem) on the first fault.

    Requires exactly ``schema.TRACKS`` columns and dtypes, no NaN/null centre positions, and, with the rows
    in the order the source lists them (any grouping), strictly increasing frames within each track (a
    repeated frame is a duplicate (track, frame) row; a smaller one is a frame that goes backwards).
    """
    want = polars_schema(TRACKS)
    if list(df.columns) != names(TRACKS):
        check_columns(path, df.columns, names(TRACKS), what="tracks table")
        raise InputError(path, f"internal: tracks columns out of order: {df.columns}")
    bad = [f"{c} is {df.schema[c]}, expected {t}" for c, t in want.items() if df.schema[c] != t]
    if bad:
        raise InputError(path, f"wrong column type(s): {'; '.join(bad)}")
    if df.height == 0:
        raise InputError(path, "no rows (no vehicles in the recording)")

    nan = df.filter(
        pl.col(X_M).is_null() | pl.col(Y_M).is_null() | pl.col(X_M).is_nan() | pl.col(Y_M).is_nan()
    )
    if nan.height:
        r = nan.row(0, named=True)
        raise InputError(
            path,
            f"{nan.height} row(s) with NaN/missing position ({X_M}, {Y_M}), first: track {r[TRACK_ID]} "
            f"frame {r[FRAME]}",
        )
    # every adapter's safety net: what the schema says is never missing, is not; every float is finite
    # (the float columns scanned in one pass; the rows only searched for the first faulty column)
    floats = [c.name for c in TRACKS if c.dtype == pl.Float64]
    non_finite = dict(zip(floats, df.select(
        [(pl.col(c).is_nan() | pl.col(c).is_infinite()).any() for c in floats]).row(0)))
    for c in TRACKS:
        if not c.nullable and df[c.name].null_count():
            r = df.filter(pl.col(c.name).is_null()).row(0, named=True)
            raise InputError(path, f"{df[c.name].null_count()} row(s) with missing {c.name}, first: track "
                                   f"{r[TRACK_ID]} frame {r[FRAME]}")
        if non_finite.get(c.name):
            bad = df.filter(pl.col(c.name).is_nan() | pl.col(c.name).is_infinite())
            if bad.height:
                r = bad.row(0, named=True)
                raise InputError(path, f"{bad.height} row(s) with a non-finite {c.name} ({r[c.name]}), first: "
                                       f"track {r[TRACK_ID]} frame {r[FRAME]}")

    # every vehicle has a size (the neighbour search, the windows' slot sizes and the viz boxes use it)
    for c in (LENGTH_M, WIDTH_M):
        small = df.filter(pl.col(c) <= 0)
        if small.height:
            r = small.row(0, named=True)
            raise InputError(path, f"{small.height} row(s) with {c} {r[c]} (vehicle sizes must be > 0), first: "
                                   f"track {r[TRACK_ID]} frame {r[FRAME]}")
    # Frames in source order: the adapters yield their rows as the source lists them (the dispatcher sorts
    # after this check), so a frame smaller than the one before it *in the file*, within one track, is seen
    # here whatever the layout (track-major like highD / NGSIM, time-major like SUMO FCD and mcap) and
    # whatever the adapter (a new one gets the check for free).
    step = _frame_steps(df)
    dup = step.filter(pl.col("d") == 0)
    if dup.height:
        r = dup.row(0, named=True)
        raise InputError(
            path, f"{dup.height} duplicate (track, frame) row(s), first: track {r[TRACK_ID]} frame {r[FRAME]}"
        )
    back = step.filter(pl.col("d") < 0)
    if back.height:
        r = back.row(0, named=True)
        raise InputError(
            path, f"non-monotonic frames within track {r[TRACK_ID]}: frame {r[FRAME]} follows a later frame "
                  "(frames that go backwards are refused)"
        )


def _frame_steps(df: pl.DataFrame) -> pl.DataFrame:
    """Per row (source order): ``d`` = its frame minus the frame of the row before it of the same
    (recording, track) (null for a track's first row), with its ``track_id`` and ``frame``.

    Rows grouped track by track (one recording whose track ids never decrease: highD, NGSIM, CommonRoad)
    take the previous row's frame directly, the same values as the windowed difference that any layout
    needs (time-major SUMO FCD, mcap), without its grouping pass."""
    rec, track = df[RECORDING_ID], df[TRACK_ID]
    if rec[0] == rec[-1] and rec.is_sorted() and track.is_sorted():
        same = pl.col(TRACK_ID) == pl.col(TRACK_ID).shift(1)
        d = pl.when(same).then(pl.col(FRAME) - pl.col(FRAME).shift(1))
    else:
        d = (pl.col(FRAME) - pl.col(FRAME).shift(1)).over(RECORDING_ID, TRACK_ID)
    return df.select(d.alias("d"), pl.col(TRACK_ID), pl.col(FRAME))


def sort_tracks(df: pl.DataFrame) -> pl.DataFrame:
    """A validated frame sorted by (recording_id, track_id, frame), the order every artifact stores (no
    work when it already is)."""
    if df.height and df[RECORDING_ID].n_unique() == 1:
        return io_sort_tracks(df)
    return df.sort(RECORDING_ID, TRACK_ID, FRAME)
