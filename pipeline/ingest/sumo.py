"""SUMO FCD adapter (``sumo --fcd-output out.xml`` or ``out.parquet``) -> TRACKS.

Inputs:

* FCD XML: ``<fcd-export><timestep time=".."><vehicle id x y angle type speed pos lane slope
  [acceleration] .../></timestep>...``, parsed as XML by a streaming expat parser (any line layout;
  comments ignored; entity declarations refused; a cut file is not well-formed and is refused).
* FCD Parquet as sumo 1.28 writes it (``timestep_time, vehicle_id, vehicle_x, vehicle_y, vehicle_angle,
  vehicle_type, vehicle_speed, vehicle_pos, vehicle_lane, vehicle_edge, vehicle_slope,
  vehicle_acceleration``), or the same with plain names (``time, id, x, y, angle, type, speed, lane, ...``).
* ``vtypes=``: vehicle sizes per vType id, either JSON ``{type: {"length": m, "width": m, "class": c}}``
  (what ``xtrack simulate --format sumo`` writes) or a SUMO XML (``.rou.xml`` / additional file) with
  ``<vType id length width vClass>``. Types not listed fall back to a class and size by id prefix
  (``sumo_aux.PREFIX_DEFAULTS``: trucks, buses, motorcycles, anything else a car of SUMO's passenger size).
* ``net=``: a ``.net.xml``; its lane shapes become ``lane_geometry.polylines`` and give each lane's
  direction of travel.

Conversions:

* x, y in FCD are the **front bumper** centre; ``angle`` is a compass angle (0 = north, 90 = east,
  clockwise). Centre = front - length/2 * (sin a, cos a); heading = pi/2 - a (source frame, y up);
  ``vx, vy`` = speed along the heading; ``ax, ay`` = acceleration along the heading (null without
  ``--fcd-output.acceleration``).
* ``frame = round(time / dt)`` with dt the smallest step between timesteps (1 s if there is only one),
  ``frame_rate_hz = 1 / dt``, so ``t_s = frame / frame_rate_hz`` is the SUMO time.
* ``lane_id`` = the lane index (suffix ``_N`` of the lane id; 0 = rightmost lane of travel).
* ``driving_dir_rad``: the direction of the vehicle's lane (first to last shape point) when ``net`` is
  given and lists the lane, else the median direction of all headings on that edge
  (``atan2(median sin, median cos)``).
* ``track_id``: SUMO ids are strings. If every id ends in a number (``veh12``, ``12``) and those numbers
  are unique, the number is the track id; otherwise ids are numbered 0..N-1 in sorted order. The map
  ``{sumo id: track id}`` is kept in ``RecordingMeta.lane_geometry["sumo_vehicle_ids"]``.
* neighbours from :func:`pipeline.neighbours.find_neighbours` with carriageway = edge id,
  ``lane_rank = -lane index`` (a smaller index is further right) and ``lon_m`` = centre projected on
  ``driving_dir_rad``.
* recording_id = the file stem; ``y_axis_up = True``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.sumo_aux import load_net, load_vtypes, type_defaults
from xtrack.pipeline.ingest.validate import (
    check_columns,
    check_file,
    check_values,
    first_duplicate,
    parse_xml_stream,
    xml_parser,
)
from xtrack.pipeline.neighbours import CARRIAGEWAY, LANE_RANK, LON_M, find_neighbours

FORMAT = "sumo"

#: columns of the raw FCD table :func:`read_fcd` returns (SUMO's attribute names; ``time`` of the timestep).
#: ``xtrack simulate`` converts the same table to highD, so both read SUMO output through this module.
FCD_T, FCD_ID, FCD_X, FCD_Y, FCD_ANGLE, FCD_TYPE, FCD_SPEED, FCD_LANE, FCD_EDGE, FCD_ACC = (
    "time", "id", "x", "y", "angle", "type", "speed", "lane", "edge", "acceleration",
)  # fmt: skip
REQUIRED = (FCD_T, FCD_ID, FCD_X, FCD_Y, FCD_ANGLE, FCD_TYPE, FCD_SPEED, FCD_LANE)
RAW_DTYPES: dict[str, pl.DataType] = {
    FCD_T: pl.Float64,
    FCD_ID: pl.String,
    FCD_X: pl.Float64,
    FCD_Y: pl.Float64,
    FCD_ANGLE: pl.Float64,
    FCD_TYPE: pl.String,
    FCD_SPEED: pl.Float64,
    FCD_LANE: pl.String,
    FCD_EDGE: pl.String,
    FCD_ACC: pl.Float64,
}
#: sumo 1.28 Parquet names (``<element>_<attribute>``) -> internal names
PARQUET_NAMES: dict[str, str] = {
    "timestep_time": FCD_T,
    **{f"vehicle_{c}": c for c in RAW_DTYPES if c != FCD_T},
}


def discover(source: Path) -> list[Path]:
    """The file itself, or every ``*.xml`` FCD / ``*.parquet`` in a directory (sorted; net, route and
    additional files are skipped)."""
    source = Path(source)
    if source.is_dir():
        skip = (".net.xml", ".rou.xml", ".add.xml", ".sumocfg")
        units = sorted(
            p
            for p in source.iterdir()
            if p.is_file() and p.suffix.lower() in (".xml", ".parquet") and not p.name.lower().endswith(skip)
        )
        if not units:
            raise InputError(source, "no SUMO FCD files (*.xml, *.parquet) in this directory")
        return units
    return [check_file(source)]


def input_files(unit: Path, vtypes: Path | None = None, net: Path | None = None, **opts) -> list[Path]:
    return [Path(p) for p in (unit, vtypes, net) if p is not None]


# ----------------------------------------------------------------------------------------------------
# raw FCD
def read_fcd(path: Path) -> pl.DataFrame:
    """SUMO FCD (``.parquet`` by suffix, else XML) -> one row per (timestep, vehicle) in file order, with the
    columns of ``RAW_DTYPES`` (absent attributes are null columns): SUMO axes, front bumper, compass angle
    in degrees, speed m/s, acceleration m/s^2."""
    path = Path(path)
    return _read_parquet(path) if path.suffix.lower() == ".parquet" else _read_xml(path)


#: vehicle rows collected before they become a column chunk (bounds the Python objects held at a time)
_XML_ROWS = 200_000


def _read_xml(path: Path) -> pl.DataFrame:
    """A streaming parse (expat, entity declarations refused): the layout of the lines does not matter (one
    line, several elements per line), comments are no data, and a cut file is not well-formed XML."""
    names = [c for c in RAW_DTYPES if c != FCD_T]
    state: dict = {"root": None, "time": None}
    rows: list[tuple] = []
    chunks: list[pl.DataFrame] = []

    def flush() -> None:
        if rows:
            cols = {FCD_T: [r[0] for r in rows], **{c: [r[1].get(c) for r in rows] for c in names}}
            chunks.append(pl.DataFrame(cols, schema={c: pl.String for c in RAW_DTYPES}))
            rows.clear()

    def start(name: str, attrs: dict) -> None:
        if state["root"] is None:
            state["root"] = name
            if name != "fcd-export":
                raise InputError(path, f"not a SUMO FCD file (root element <{name}>, expected <fcd-export>)")
        elif name == "timestep":
            state["time"] = attrs.get(FCD_T)
        elif name == "vehicle":
            rows.append((state["time"], attrs))
            if len(rows) >= _XML_ROWS:
                flush()

    def end(name: str) -> None:
        if name == "timestep":
            state["time"] = None

    p = xml_parser(path)
    p.StartElementHandler, p.EndElementHandler = start, end
    parse_xml_stream(p, path, "SUMO FCD file")
    flush()
    df = pl.concat(chunks) if chunks else pl.DataFrame(schema={c: pl.String for c in RAW_DTYPES})
    return _cast(df, path)


def _read_parquet(path: Path) -> pl.DataFrame:
    try:
        names = pq.read_schema(path).names
    except Exception as e:  # pyarrow raises several types for non-Parquet input
        raise InputError(path, f"not a readable Parquet file ({type(e).__name__})") from None
    rename = {n: PARQUET_NAMES[n] for n in names if n in PARQUET_NAMES}
    if not rename:  # plain attribute names; "timestep" accepted for the time too
        rename = {n: n for n in names if n in RAW_DTYPES} | (
            {"timestep": FCD_T} if "timestep" in names else {}
        )
    found = [rename.get(n, n) for n in names]
    check_columns(path, found if rename else names, REQUIRED, what="SUMO FCD Parquet")
    df = pl.read_parquet(path, columns=list(rename)).rename(rename)
    return _cast(df, path)


def _cast(df: pl.DataFrame, path: Path) -> pl.DataFrame:
    for c in RAW_DTYPES:
        if c not in df.columns:
            df = df.with_columns(pl.lit(None, dtype=RAW_DTYPES[c]).alias(c))
    missing = [c for c in REQUIRED if df[c].null_count() == df.height and df.height]
    if missing:
        raise InputError(path, f"not a valid SUMO FCD file: vehicles have no '{missing[0]}' attribute")
    try:
        return df.select(pl.col(c).cast(t) for c, t in RAW_DTYPES.items())
    except pl.exceptions.PolarsError as e:
        raise InputError(path, f"cannot parse SUMO FCD values: {str(e).splitlines()[0]}") from None


def _track_ids(ids: pl.Series) -> dict[str, int]:
    """SUMO id -> int64 track id (numeric suffix when unique, else sorted-order index)."""
    uniq = ids.unique().sort()
    num = uniq.str.extract(r"(\d+)$", 1).cast(pl.Int64, strict=False)
    if num.null_count() == 0 and num.n_unique() == len(uniq):
        return dict(zip(uniq.to_list(), num.to_list()))
    return {s: i for i, s in enumerate(uniq.to_list())}


# ----------------------------------------------------------------------------------------------------
def read(
    unit: Path, vtypes: Path | None = None, net: Path | None = None, **opts
) -> Iterator[tuple[pl.DataFrame, S.RecordingMeta]]:
    """One (TRACKS frame, RecordingMeta) for a SUMO FCD file."""
    unit = check_file(unit)
    raw = read_fcd(unit)
    if raw.height == 0:
        raise InputError(unit, "no vehicles in the FCD output")
    bad = raw.filter(
        pl.any_horizontal(
            pl.col(FCD_X, FCD_Y, FCD_ANGLE, FCD_T).is_null() | pl.col(FCD_X, FCD_Y, FCD_ANGLE, FCD_T).is_nan()
        )
    )
    if bad.height:
        r = bad.row(0, named=True)
        raise InputError(
            unit, f"NaN/missing position, angle or time: vehicle '{r[FCD_ID]}' at time {r[FCD_T]}"
        )
    check_values(raw, unit, REQUIRED, [c for c, t in RAW_DTYPES.items() if t == pl.Float64],
                 ident=(FCD_ID, FCD_T))
    if (r := first_duplicate(raw, (FCD_ID, FCD_T))) is not None:
        raise InputError(
            unit, f"duplicate (vehicle, time) rows: vehicle '{r[FCD_ID]}' at time {r[FCD_T]} appears twice"
        )

    types = load_vtypes(vtypes)
    lane_dirs, polylines = load_net(net)

    times = raw[FCD_T].unique().sort()
    steps = times.diff().drop_nulls()
    dt = float(steps.filter(steps > 1e-9).min()) if steps.len() else 1.0
    rate = 1.0 / dt
    id_map = _track_ids(raw[FCD_ID])
    type_ids = raw[FCD_TYPE].fill_null("").unique().sort().to_list()
    vt = pl.DataFrame(
        [(t, *(types.get(t) or type_defaults(t))) for t in type_ids],
        schema={FCD_TYPE: pl.String, S.VEHICLE_CLASS: pl.String, S.LENGTH_M: pl.Float64,
                S.WIDTH_M: pl.Float64},
        orient="row",
    )

    a = pl.col(FCD_ANGLE).radians()
    heading = math.pi / 2 - a
    df = (
        raw.with_columns(pl.col(FCD_TYPE).fill_null(""))
        .join(vt, on=FCD_TYPE, how="left", maintain_order="left")
        .with_columns(
            # lane ids are "<edge>_<index>"; internal junction lanes (":J0_0_0") follow the same rule
            pl.col(FCD_LANE).str.extract(r"_(\d+)$", 1).cast(pl.Int32).alias(S.LANE_ID),
            pl.coalesce(pl.col(FCD_EDGE), pl.col(FCD_LANE).str.replace(r"_\d+$", "")).alias(CARRIAGEWAY),
            (pl.col(FCD_T) / dt).round().cast(pl.Int64).alias(S.FRAME),
            heading.alias("_heading"),
        )
    )
    if df[S.LANE_ID].null_count():
        r = df.filter(pl.col(S.LANE_ID).is_null()).row(0, named=True)
        raise InputError(unit, f"lane id '{r[FCD_LANE]}' of vehicle '{r[FCD_ID]}' has no '_<index>' suffix")
    edge_dir = df.group_by(CARRIAGEWAY).agg(
        pl.arctan2(pl.col("_heading").sin().median(), pl.col("_heading").cos().median()).alias("_edge_dir")
    )
    lane_dir = pl.DataFrame(
        {FCD_LANE: list(lane_dirs), "_lane_dir": list(lane_dirs.values())},
        schema={FCD_LANE: pl.String, "_lane_dir": pl.Float64},
    )
    df = (
        df.join(edge_dir, on=CARRIAGEWAY, how="left", maintain_order="left")
        .join(lane_dir, on=FCD_LANE, how="left", maintain_order="left")
        .with_columns(pl.coalesce("_lane_dir", "_edge_dir").alias(S.DRIVING_DIR_RAD))
    )
    half = pl.col(S.LENGTH_M) / 2
    df = df.select(
        pl.lit(unit.stem).alias(S.RECORDING_ID),
        pl.col(FCD_ID).replace_strict(id_map, return_dtype=pl.Int64).alias(S.TRACK_ID),
        pl.col(S.FRAME),
        (pl.col(S.FRAME) / rate).alias(S.T_S),
        (pl.col(FCD_X) - half * a.sin()).alias(S.X_M),
        (pl.col(FCD_Y) - half * a.cos()).alias(S.Y_M),
        (pl.col(FCD_SPEED) * pl.col("_heading").cos()).alias(S.VX_MPS),
        (pl.col(FCD_SPEED) * pl.col("_heading").sin()).alias(S.VY_MPS),
        (pl.col(FCD_ACC) * pl.col("_heading").cos()).alias(S.AX_MPS2),
        (pl.col(FCD_ACC) * pl.col("_heading").sin()).alias(S.AY_MPS2),
        pl.col(S.LENGTH_M),
        pl.col(S.WIDTH_M),
        pl.col(S.VEHICLE_CLASS),
        pl.col(S.LANE_ID),
        pl.col(S.DRIVING_DIR_RAD),
        pl.col(CARRIAGEWAY),
    )  # in file order (time-major): the dispatcher checks the frame order, then sorts
    if (r := first_duplicate(df, (S.TRACK_ID, S.FRAME))) is not None:
        raise InputError(
            unit, f"two timesteps of track {r[S.TRACK_ID]} fall on frame {r[S.FRAME]} (uneven time steps?)"
        )
    df = find_neighbours(
        df.with_columns(
            (pl.col(S.X_M) * pl.col(S.DRIVING_DIR_RAD).cos()
             + pl.col(S.Y_M) * pl.col(S.DRIVING_DIR_RAD).sin()).alias(LON_M),
            (-pl.col(S.LANE_ID).cast(pl.Int64)).alias(LANE_RANK),
        )
    )
    meta = S.RecordingMeta(
        recording_id=unit.stem,
        frame_rate_hz=rate,
        y_axis_up=True,
        source_format=FORMAT,
        lane_geometry={"polylines": polylines, "sumo_vehicle_ids": dict(sorted(id_map.items()))},
        source_path=str(unit),
    )
    yield S.conform(df, S.TRACKS), meta
