"""NGSIM (US-101, I-80) adapter: both published layouts -> TRACKS.

Layouts (``/work/shared/docs/FORMATS.md``), told apart by the first line:

* the combined CSV with a header (``Vehicle_ID,Frame_ID,...,Location``); header names are matched
  case-insensitively (the published file spells ``v_length`` where the text files say ``v_Length``).
  ``location=`` keeps one ``Location``; a file with several locations needs it. recording_id = the location.
* the per-period text files, 18 whitespace-separated columns, no header; recording_id = the file stem.

Conversions and choices:

* feet -> metres (0.3048), also ft/s and ft/s^2;
* the source frame is NGSIM's local frame: x = Local_X (lateral, to the right of travel), y = Local_Y
  (forward). ``RecordingMeta.y_axis_up = True`` and ``driving_dir_rad = pi/2`` (travel along +y);
* Local_Y is the *front* centre, so the centre is ``y = Local_Y - v_Length/2``; x = Local_X;
* NGSIM gives only the speed and acceleration along the road: ``vx = 0, vy = v_Vel``, ``ax = 0,
  ay = v_Acc`` (derive re-computes motion from positions anyway);
* ``t_s = Frame_ID / 10`` (10 Hz), the schema's frame / frame_rate definition;
* v_Class 1 motorcycle, 2 car, 3 truck, else other; ``lane_id = Lane_ID`` (1 = leftmost);
* all eight neighbours come from :func:`pipeline.neighbours.find_neighbours` with ``lon_m`` = centre y,
  ``lane_rank = Lane_ID`` (numbers grow to the right) and one carriageway; NGSIM's own
  Preceding/Following columns are not used (they exist only for the same lane). Ramp lanes (US-101 7, 8)
  are treated as numbered, which is what Lane_ID says.

Duplicate (Vehicle_ID, Frame_ID) rows and ids reused by a second vehicle (more rows than the vehicle's
Total_Frames) are input errors.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import polars as pl

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.validate import (
    check_columns,
    check_file,
    check_text_complete,
    check_values,
    first_duplicate,
    read_header,
    read_lines,
)
from xtrack.pipeline.neighbours import CARRIAGEWAY, LANE_RANK, LON_M, find_neighbours

FORMAT = "ngsim"
FT_M = 0.3048
FRAME_RATE_HZ = 10.0

#: the 18 columns of the header-less text files, in file order
TEXT_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
#: the columns the adapter uses, with their dtypes
USED_DTYPES: dict[str, pl.DataType] = {
    "Vehicle_ID": pl.Int64,
    "Frame_ID": pl.Int64,
    "Total_Frames": pl.Int64,
    "Local_X": pl.Float64,
    "Local_Y": pl.Float64,
    "v_Length": pl.Float64,
    "v_Width": pl.Float64,
    "v_Class": pl.Int64,
    "v_Vel": pl.Float64,
    "v_Acc": pl.Float64,
    "Lane_ID": pl.Int64,
}
LOCATION = "Location"
CLASS_MAP = {1: "motorcycle", 2: "car", 3: "truck"}


def discover(source: Path) -> list[Path]:
    """The file itself, or every ``*.txt`` / ``*.csv`` in a directory (sorted by name)."""
    source = Path(source)
    if source.is_dir():
        units = sorted(p for p in source.iterdir() if p.suffix.lower() in (".txt", ".csv") and p.is_file())
        if not units:
            raise InputError(source, "no NGSIM files (*.txt, *.csv) in this directory")
        return units
    return [check_file(source)]


def _is_headered(path: Path) -> bool:
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for line in f:
            if line.strip():
                return any(c.isalpha() for c in line.split(",")[0] + line.split()[0])
    raise InputError(path, "file is empty")


def _read_text(path: Path) -> pl.DataFrame:
    """The 18-column text layout, split with polars string ops (runs of blanks are one separator)."""
    lines = read_lines(path, "line")
    norm = (
        lines.with_row_index("lineno", offset=1)
        .with_columns(pl.col("line").str.replace_all(r"\s+", " ").str.strip_chars())
        .filter(pl.col("line") != "")
    )
    if norm.height == 0:
        raise InputError(path, "file is empty")
    nf = norm.select("lineno", (pl.col("line").str.count_matches(" ") + 1).alias("n"))
    bad = nf.filter(pl.col("n") != len(TEXT_COLUMNS))
    if bad.height:
        r = bad.row(0, named=True)
        raise InputError(
            path,
            f"not an NGSIM trajectories file: line {r['lineno']} has {r['n']} fields, expected {len(TEXT_COLUMNS)}",
        )
    parts = norm.select(
        pl.col("line").str.split_exact(" ", len(TEXT_COLUMNS) - 1).struct.rename_fields(list(TEXT_COLUMNS))
    )
    parts = parts.unnest("line").select(list(USED_DTYPES))
    try:
        return parts.select(
            pl.col(c).cast(pl.Float64).cast(t) if t == pl.Int64 else pl.col(c).cast(t)
            for c, t in USED_DTYPES.items()
        )
    except pl.exceptions.PolarsError as e:
        raise InputError(path, f"cannot parse NGSIM trajectories file: {str(e).splitlines()[0]}") from None


def _read_csv(path: Path, location: str | None) -> tuple[pl.DataFrame, str]:
    header = read_header(path)
    by_lower = {h.lower(): h for h in header}
    want = [*USED_DTYPES, LOCATION]
    check_columns(
        path, [next((w for w in want if w.lower() == h.lower()), h) for h in header], want, "NGSIM CSV"
    )
    rename = {by_lower[w.lower()]: w for w in want}
    try:
        lf = pl.scan_csv(
            path,
            schema_overrides={by_lower[c.lower()]: pl.Float64 for c in USED_DTYPES}
            | {by_lower["location"]: pl.String},
        )
        df = lf.select(list(rename)).rename(rename).collect()
    except pl.exceptions.PolarsError as e:
        raise InputError(path, f"cannot parse NGSIM CSV: {str(e).splitlines()[0]}") from None
    locs = sorted(df[LOCATION].drop_nulls().unique().to_list())
    if location is None:
        if len(locs) != 1:
            raise InputError(
                path, f"file holds {len(locs)} locations ({', '.join(locs)}): choose one with --location"
            )
        location = locs[0]
    match = [loc for loc in locs if loc.lower() == location.lower()]
    if not match:
        raise InputError(path, f"no rows with Location '{location}' (found: {', '.join(locs)})")
    location = match[0]  # the file's own spelling becomes the recording id
    df = df.filter(pl.col(LOCATION) == location)
    df = df.drop(LOCATION).with_columns(pl.col(c).cast(t) for c, t in USED_DTYPES.items() if t == pl.Int64)
    return df, location


def _check_ids(df: pl.DataFrame, path: Path) -> None:
    if (r := first_duplicate(df, ("Vehicle_ID", "Frame_ID"))) is not None:
        raise InputError(
            path,
            f"duplicate (Vehicle_ID, Frame_ID) rows: vehicle {r['Vehicle_ID']} frame {r['Frame_ID']} appears twice "
            "(id reused by another vehicle or period?)",
        )
    reuse = (
        df.group_by("Vehicle_ID")
        .agg(pl.len().alias("n"), pl.col("Total_Frames").max().alias("total"))
        .filter(pl.col("n") > pl.col("total"))
        .sort("Vehicle_ID")
    )
    if reuse.height:
        r = reuse.row(0, named=True)
        raise InputError(
            path, f"Vehicle_ID {r['Vehicle_ID']} is reused: {r['n']} rows but Total_Frames is {r['total']}"
        )


def read(unit: Path, location: str | None = None, **opts) -> Iterator[tuple[pl.DataFrame, S.RecordingMeta]]:
    """One (TRACKS frame, RecordingMeta) for an NGSIM file (one location of a combined CSV)."""
    unit = check_file(unit)
    headered = _is_headered(unit)
    check_text_complete(unit, "NGSIM CSV" if headered else "NGSIM trajectories file")
    if headered:
        raw, rec_id = _read_csv(unit, location)
    else:
        raw, rec_id = _read_text(unit), unit.stem
    # every used value present (a cut line of the combined CSV leaves empty fields) and finite
    check_values(raw, unit, USED_DTYPES, [c for c, t in USED_DTYPES.items() if t == pl.Float64],
                 ident=("Vehicle_ID", "Frame_ID"))
    _check_ids(raw, unit)

    df = raw.select(
        pl.lit(rec_id).alias(S.RECORDING_ID),
        pl.col("Vehicle_ID").alias(S.TRACK_ID),
        pl.col("Frame_ID").alias(S.FRAME),
        (pl.col("Frame_ID") / FRAME_RATE_HZ).alias(S.T_S),
        (pl.col("Local_X") * FT_M).alias(S.X_M),
        ((pl.col("Local_Y") - pl.col("v_Length") / 2) * FT_M).alias(S.Y_M),
        pl.lit(0.0).alias(S.VX_MPS),
        (pl.col("v_Vel") * FT_M).alias(S.VY_MPS),
        pl.lit(0.0).alias(S.AX_MPS2),
        (pl.col("v_Acc") * FT_M).alias(S.AY_MPS2),
        (pl.col("v_Length") * FT_M).alias(S.LENGTH_M),
        (pl.col("v_Width") * FT_M).alias(S.WIDTH_M),
        pl.col("v_Class")
        .replace_strict(CLASS_MAP, default="other", return_dtype=pl.String)
        .alias(S.VEHICLE_CLASS),
        pl.col("Lane_ID").alias(S.LANE_ID),
        pl.lit(math.pi / 2).alias(S.DRIVING_DIR_RAD),
    )  # in file order: the dispatcher checks the frame order, then sorts
    df = find_neighbours(
        df.with_columns(
            pl.col(S.Y_M).alias(LON_M), pl.col(S.LANE_ID).alias(LANE_RANK), pl.lit(0).alias(CARRIAGEWAY)
        )
    )
    meta = S.RecordingMeta(
        recording_id=rec_id,
        frame_rate_hz=FRAME_RATE_HZ,
        y_axis_up=True,
        source_format=FORMAT,
        lane_geometry={"polylines": []},
        source_path=str(unit),
    )
    yield S.conform(df, S.TRACKS), meta
