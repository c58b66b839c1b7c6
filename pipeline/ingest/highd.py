"""highD (levelXdata) adapter: ``NN_tracks.csv`` + ``NN_tracksMeta.csv`` + ``NN_recordingMeta.csv`` -> TRACKS.

Conventions (``/work/shared/docs/FORMATS.md``):

* image axes, y **down** (``RecordingMeta.y_axis_up = False``); x, y in the file are the box's upper-left
  corner, so the centre is ``(x + width/2, y + height/2)``; ``width`` is the extent along x, i.e. the
  vehicle length (``length_m = width``, ``width_m = height``);
* ``frame`` is kept as in the source (highD frames start at 1) and ``t_s = frame / frameRate``, as the
  schema defines it (so the first frame is at ``1 / frameRate`` s);
* ``driving_dir_rad = pi`` for drivingDirection 1 (upper carriageway, towards -x), ``0`` for 2;
* the eight neighbour columns are highD's own, ``0`` -> null; ``lane_id = laneId``; class Car -> car,
  Truck -> truck, anything else -> other;
* ``recording_id`` is recordingMeta's ``id`` zero-padded to two digits ("01"), or to as many as the file
  name's numeric prefix has ("001_tracks.csv" -> "001": corpora of more than 99 recordings sort by name);
* an ``NN_simulation.json`` beside the CSVs (``xtrack simulate``: the parameters of the simulated
  recording) goes into ``RecordingMeta.attributes["simulation"]`` and is hashed with the CSVs;
* ``lane_offset_m`` = centre minus the centre line of the lane it is in (between the two markings of its
  carriageway that bracket it, from recordingMeta), signed + = right of travel; null outside the markings.

The reader is one lazy ``scan_csv`` per recording with explicit dtypes and only the used columns; no
Python work per row. Rows keep the file order (highD is sorted by id, frame); a file whose ids are not
grouped is stably regrouped by id, and the dispatcher's validation rejects frames going backwards.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.validate import (
    check_columns,
    check_file,
    check_text_complete,
    check_values,
    read_header,
)

FORMAT = "highd"
TRACKS_SUFFIX = "_tracks.csv"
TRACKS_META_SUFFIX = "_tracksMeta.csv"
RECORDING_META_SUFFIX = "_recordingMeta.csv"
SIMULATION_SUFFIX = "_simulation.json"  # written by xtrack simulate (pipeline.sim.run)

#: highD neighbour column -> canonical column (same slot order as schema.NEIGHBOUR_COLUMNS)
NEIGHBOUR_SOURCE: dict[str, str] = dict(
    zip(
        (
            "precedingId",
            "followingId",
            "leftPrecedingId",
            "leftAlongsideId",
            "leftFollowingId",
            "rightPrecedingId",
            "rightAlongsideId",
            "rightFollowingId",
        ),
        S.NEIGHBOUR_COLUMNS,
    )
)
#: the tracks.csv columns the adapter reads, with their dtypes
TRACKS_DTYPES: dict[str, pl.DataType] = {
    "frame": pl.Int64,
    "id": pl.Int64,
    "x": pl.Float64,
    "y": pl.Float64,
    "width": pl.Float64,
    "height": pl.Float64,
    "xVelocity": pl.Float64,
    "yVelocity": pl.Float64,
    "xAcceleration": pl.Float64,
    "yAcceleration": pl.Float64,
    **{c: pl.Int64 for c in NEIGHBOUR_SOURCE},
    "laneId": pl.Int32,
}
TRACKS_META_DTYPES: dict[str, pl.DataType] = {
    "id": pl.Int64,
    "class": pl.String,
    "drivingDirection": pl.Int64,
}
RECORDING_META_DTYPES: dict[str, pl.DataType] = {
    "id": pl.Int64,
    "frameRate": pl.Float64,
    "upperLaneMarkings": pl.String,
    "lowerLaneMarkings": pl.String,
}
#: tracksMeta columns that, when present (they are in every highD release), must match the tracks file
TRACKS_META_FRAMES: dict[str, pl.DataType] = {"initialFrame": pl.Int64, "finalFrame": pl.Int64,
                                               "numFrames": pl.Int64}
CLASS_MAP = {"Car": "car", "Truck": "truck"}
RECORDING_META_WHAT = "highD recordingMeta file"


def discover(source: Path) -> list[Path]:
    """The ``NN_tracks.csv`` files under ``source``: one tracks file, a recording prefix ("data/01") or a
    directory of recordings (all of them, sorted by name)."""
    source = Path(source)
    if source.is_dir():
        units = sorted(source.glob(f"*{TRACKS_SUFFIX}"))
        if not units:
            raise InputError(source, f"no highD recordings (*{TRACKS_SUFFIX}) in this directory")
        return units
    if source.name.endswith(TRACKS_SUFFIX) or source.is_file():
        check_file(source)
        if not source.name.endswith(TRACKS_SUFFIX):
            raise InputError(source, f"not a highD tracks file (expected a name ending in {TRACKS_SUFFIX})")
        return [source]
    prefix = Path(str(source).rstrip("_") + TRACKS_SUFFIX)
    if prefix.is_file():
        return [prefix]
    raise InputError(source, "not found (expected a NN_tracks.csv file, a recording prefix or a directory)")


def input_files(unit: Path, **opts) -> list[Path]:
    """The three CSVs of the recording of ``unit`` and its simulation record if any (for content hashes)."""
    sim = _simulation_path(Path(unit))
    return [Path(unit), *_siblings(Path(unit)), *([sim] if sim.is_file() else [])]


def _siblings(tracks: Path) -> tuple[Path, Path]:
    stem = str(tracks)[: -len(TRACKS_SUFFIX)]
    return Path(stem + TRACKS_META_SUFFIX), Path(stem + RECORDING_META_SUFFIX)


def _simulation_path(tracks: Path) -> Path:
    return Path(str(tracks)[: -len(TRACKS_SUFFIX)] + SIMULATION_SUFFIX)


def _attributes(tracks: Path) -> dict:
    """``{"simulation": {...}}`` from the recording's ``NN_simulation.json``, ``{}`` without one."""
    path = _simulation_path(tracks)
    if not path.is_file():
        return {}
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable JSON file ({type(e).__name__})") from None
    if not isinstance(record, dict):
        raise InputError(path, "not a simulation record (expected a JSON object)")
    return {"simulation": record}


def _id_digits(tracks: Path) -> int:
    """Zero-padding of the recording id: the file name's numeric prefix length, at least highD's 2."""
    head = tracks.name[: -len(TRACKS_SUFFIX)]
    return max(2, len(head)) if head.isdigit() else 2


def _read_small_csv(path: Path, dtypes: dict[str, pl.DataType], what: str,
                    optional: dict[str, pl.DataType] | None = None) -> pl.DataFrame:
    """The ``dtypes`` columns (and those of ``optional`` the header has) of a small highD CSV; every value
    present and every float finite."""
    header = read_header(path)
    check_columns(path, header, dtypes, what=what)
    check_text_complete(path, what)
    dtypes = dtypes | {c: t for c, t in (optional or {}).items() if c in header}
    try:
        df = pl.read_csv(path, columns=list(dtypes), schema_overrides=dtypes)
    except pl.exceptions.PolarsError as e:
        raise InputError(path, f"cannot parse {what}: {_first_line(e)}") from None
    if df.height == 0:
        raise InputError(path, f"{what} has no rows")
    check_values(df, path, dtypes, [c for c, t in dtypes.items() if t == pl.Float64],
                 ident=["id"] if "id" in dtypes and what != RECORDING_META_WHAT else ())
    return df


def _first_line(e: Exception) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _markings(path: Path, value: str | None, key: str) -> list[float]:
    try:
        marks = [float(v) for v in (value or "").split(";") if v.strip()]
    except ValueError:
        raise InputError(path, f"{key} is not a ';'-separated list of numbers: {value!r}") from None
    if not all(math.isfinite(m) for m in marks):
        raise InputError(path, f"{key} holds a non-finite value: {value!r}")
    return marks


def _recording(path: Path, digits: int = 2) -> tuple[str, float, list[float], list[float]]:
    """(recording_id, frame rate Hz, upper markings m, lower markings m) from recordingMeta.csv."""
    rm = _read_small_csv(path, RECORDING_META_DTYPES, RECORDING_META_WHAT).row(0, named=True)
    rate = rm["frameRate"]
    if rate is None or not 0 < rate < math.inf:
        raise InputError(path, f"frameRate must be a positive number, got {rate}")
    upper = _markings(path, rm["upperLaneMarkings"], "upperLaneMarkings")
    lower = _markings(path, rm["lowerLaneMarkings"], "lowerLaneMarkings")
    return f"{rm['id']:0{digits}d}", float(rate), upper, lower


def lane_offsets(y_m: np.ndarray, upper_dir: np.ndarray, upper: list[float], lower: list[float]) -> np.ndarray:
    """Signed offset (N,) m of centres ``y_m`` (image axes, y down) from their lane's centre line, + = right
    of travel; NaN outside every lane. ``upper_dir`` (N,) bool: drivingDirection 1 (upper carriageway,
    travelling -x, so right of travel is image-up), else 2 (travelling +x, right of travel is image-down)."""
    out = np.full(y_m.shape, np.nan)
    for marks, sel, sign in ((upper, upper_dir, -1.0), (lower, ~upper_dir, 1.0)):
        m = np.sort(np.asarray(marks, dtype=np.float64))
        if m.size < 2 or not sel.any():
            continue
        k = np.searchsorted(m, y_m[sel], side="right") - 1  # lane k lies between markings k and k+1
        inside = (k >= 0) & (k < m.size - 1)
        kk = np.clip(k, 0, m.size - 2)
        centre = 0.5 * (m[kk] + m[kk + 1])
        out[sel] = np.where(inside, sign * (y_m[sel] - centre), np.nan)
    return out


def _meta(unit: Path, rec_id: str, rate: float, upper: list[float], lower: list[float], x0: float, x1: float):
    lines = [[[x0, y], [x1, y]] for y in (*upper, *lower)]
    geometry = {"polylines": lines, "upper_markings": upper, "lower_markings": lower}
    return S.RecordingMeta(
        recording_id=rec_id,
        frame_rate_hz=rate,
        y_axis_up=False,
        source_format=FORMAT,
        lane_geometry=geometry,
        source_path=str(unit),
        attributes=_attributes(unit),
    )


def _scan(unit: Path) -> pl.LazyFrame:
    check_columns(unit, read_header(unit), TRACKS_DTYPES, what="highD tracks file")
    check_text_complete(unit, "highD tracks file")
    return pl.scan_csv(unit, schema_overrides=TRACKS_DTYPES).select(list(TRACKS_DTYPES))


def _collect(lf: pl.LazyFrame, unit: Path) -> pl.DataFrame:
    try:
        return lf.collect()
    except pl.exceptions.PolarsError as e:
        raise InputError(unit, f"cannot parse highD tracks file: {_first_line(e)}") from None


def scan_meta(unit: Path, **opts) -> list[S.RecordingMeta]:
    """The RecordingMeta ``read`` will yield, from the meta file and a two-column pass over tracks.csv."""
    unit = Path(unit)
    rec_id, rate, upper, lower = _recording(_siblings(unit)[1], _id_digits(unit))
    ext = _collect(
        _scan(unit).select(pl.col("x").min(), (pl.col("x") + pl.col("width")).max().alias("x1")), unit
    )
    return [_meta(unit, rec_id, rate, upper, lower, *_x_range(ext, unit))]


def _x_range(ext: pl.DataFrame, unit: Path) -> tuple[float, float]:
    x0, x1 = ext.row(0)
    if x0 is None:
        raise InputError(unit, "highD tracks file has no rows")
    return float(x0), float(x1)


def _check_frame_counts(raw: pl.DataFrame, tm: pl.DataFrame, unit: Path, tm_path: Path) -> None:
    """Each track needs at least tracksMeta's numFrames rows in tracks.csv (when tracksMeta has the
    column, as every highD release does): a tracks file cut at a line boundary ends its last track early
    and drops the tracks after it."""
    if not set(TRACKS_META_FRAMES) <= set(tm.columns):
        return
    got = raw.group_by("id").agg(pl.col("frame").min().alias("first"), pl.col("frame").max().alias("last"),
                                 pl.len().alias("n"))
    cmp = tm.select("id", *TRACKS_META_FRAMES).join(got, on="id", how="left").sort("id")
    # fewer rows than listed: what a cut leaves (extra rows are duplicates, reported by validate_tracks)
    bad = cmp.filter(pl.col("n").is_null() | (pl.col("n") < pl.col("numFrames")))
    if bad.height:
        r = bad.row(0, named=True)
        have = "no rows" if r["n"] is None else f"{r['n']} rows, frames {r['first']}..{r['last']}"
        raise InputError(unit, f"track {r['id']} has {have}; {tm_path.name} says {r['numFrames']} frames "
                               f"{r['initialFrame']}..{r['finalFrame']}: the tracks file is cut short or does "
                               "not belong to this tracksMeta")


def read(unit: Path, **opts) -> Iterator[tuple[pl.DataFrame, S.RecordingMeta]]:
    """One (TRACKS frame, RecordingMeta) for the recording of ``unit`` (an ``NN_tracks.csv``)."""
    unit = Path(unit)
    tm_path, rm_path = _siblings(unit)
    rec_id, rate, upper, lower = _recording(rm_path, _id_digits(unit))
    tm = _read_small_csv(tm_path, TRACKS_META_DTYPES, "highD tracksMeta file", optional=TRACKS_META_FRAMES)
    bad_dir = tm.filter(~pl.col("drivingDirection").is_in([1, 2]))
    if bad_dir.height:
        raise InputError(
            tm_path,
            f"drivingDirection must be 1 or 2, track {bad_dir['id'][0]} has {bad_dir['drivingDirection'][0]}",
        )
    if tm["id"].is_duplicated().any():
        raise InputError(tm_path, f"track id {tm.filter(pl.col('id').is_duplicated())['id'][0]} listed twice")
    per_track = tm.select(
        pl.col("id"),
        pl.col("class").replace_strict(CLASS_MAP, default="other").alias(S.VEHICLE_CLASS),
        pl.when(pl.col("drivingDirection") == 1).then(math.pi).otherwise(0.0).alias(S.DRIVING_DIR_RAD),
    )

    raw = _collect(_scan(unit), unit)
    if raw.height == 0:
        raise InputError(unit, "highD tracks file has no rows")
    check_values(raw, unit, TRACKS_DTYPES, [c for c, t in TRACKS_DTYPES.items() if t == pl.Float64],
                 ident=("id", "frame"))
    if not raw["id"].is_sorted():
        # keep each track's file order (stable) so backwards frames are still caught by validation
        raw = raw.sort("id", maintain_order=True)
    _check_frame_counts(raw, tm, unit, tm_path)
    df = raw.join(per_track, on="id", how="left", maintain_order="left")
    if df[S.VEHICLE_CLASS].null_count():  # (a null count is free; the filter only runs on bad input)
        unknown = df.filter(pl.col(S.VEHICLE_CLASS).is_null())
        raise InputError(tm_path, f"track {unknown['id'][0]} of {unit.name} is missing from tracksMeta")

    df = df.select(
        pl.lit(rec_id).alias(S.RECORDING_ID),
        pl.col("id").alias(S.TRACK_ID),
        pl.col("frame").alias(S.FRAME),
        (pl.col("frame") / rate).alias(S.T_S),
        (pl.col("x") + pl.col("width") / 2).alias(S.X_M),
        (pl.col("y") + pl.col("height") / 2).alias(S.Y_M),
        pl.col("xVelocity").alias(S.VX_MPS),
        pl.col("yVelocity").alias(S.VY_MPS),
        pl.col("xAcceleration").alias(S.AX_MPS2),
        pl.col("yAcceleration").alias(S.AY_MPS2),
        pl.col("width").alias(S.LENGTH_M),
        pl.col("height").alias(S.WIDTH_M),
        pl.col(S.VEHICLE_CLASS),
        pl.col("laneId").alias(S.LANE_ID),
        pl.col(S.DRIVING_DIR_RAD),
        *[pl.when(pl.col(src) != 0).then(pl.col(src)).alias(dst) for src, dst in NEIGHBOUR_SOURCE.items()],
    )
    upper_dir = (df[S.DRIVING_DIR_RAD].to_numpy() != 0.0)  # drivingDirection 1 <-> pi (set above)
    off = lane_offsets(df[S.Y_M].to_numpy(), upper_dir, upper, lower)
    df = df.with_columns(pl.Series(S.LANE_OFFSET_M, off).fill_nan(None))
    x0 = float(raw["x"].min())
    x1 = float((raw["x"] + raw["width"]).max())
    yield S.conform(df, S.TRACKS), _meta(unit, rec_id, rate, upper, lower, x0, x1)
