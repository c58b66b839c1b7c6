"""SUMO FCD -> the three highD tables (highD layout of FORMATS.md), and the highD CSV writer.

The FCD rows come from :func:`xtrack.pipeline.ingest.sumo.read_fcd` (the one reader of SUMO FCD files).
The observed section is ``[observed_start_m, observed_start_m + observed_length_m]`` of the road (a
vehicle's row is kept while its centre is inside), frames count from 1 at the end of warm-up.

Coordinate change SUMO -> highD image axes (x right, y **down**)::

    centre_sumo = front_bumper - length/2 * (sin a, cos a)      # a = SUMO compass angle (0 north, 90 east)
    x_img = centre_x - observed_start_m ;  y_img = -centre_y + y_offset_m
    highD x, y = upper-left corner = (x_img - length/2, y_img - width/2); highD width = length, height = width

``y_offset_m`` puts the outermost upper marking at ``top_margin_m``, so the upper carriageway
(drivingDirection 1, moving -x) is at the top of the image as in highD. ``laneId`` is 1 + the number of
markings above the centre, so a vehicle on a ramp or the auxiliary lane has that lane band's own id and
joining the main road is a lane change.

Contiguity: a highD track has contiguous frames. A SUMO vehicle that leaves the observed section and
comes back, or is teleported (a frame gap or a jump of more than ``max_jump_m`` between frames), is split
into separate highD tracks, each with its own id. Ids 1..N are given in order of (initialFrame, SUMO id).

Undefined values follow highD: neighbour ids 0 = none; dhw/thw/ttc/precedingXVelocity 0 without a
preceding vehicle (ttc also 0 when not closing in); tracksMeta minDHW/minTHW/minTTC -1 when never defined.
``dhw`` here is the bumper-to-bumper gap (ego front to the preceding vehicle's rear), m; ``thw`` = dhw /
|xVelocity| (s); ``ttc`` = dhw / closing speed (s).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import neighbours as nb
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.highd import NEIGHBOUR_SOURCE
from xtrack.pipeline.ingest.sumo import FCD_ACC, FCD_ANGLE, FCD_ID, FCD_SPEED, FCD_T, FCD_TYPE, FCD_X, FCD_Y
from xtrack.pipeline.io import atomic_path
from xtrack.pipeline.schema import FRAME, LENGTH_M, NEIGHBOUR_COLUMNS, RECORDING_ID, TRACK_ID
from xtrack.pipeline.sim.config import VTYPES, SimConfig
from xtrack.pipeline.sim.network import LOWER_DIR, UPPER_DIR, UPPER_EDGE, Geometry, geometry

# ----------------------------------------------------------------------------------------------------
# highD CSV column names (the source format of FORMATS.md, not xtrack artifact columns).
H_FRAME, H_ID, H_X, H_Y, H_WIDTH, H_HEIGHT = "frame", "id", "x", "y", "width", "height"
H_XV, H_YV, H_XA, H_YA = "xVelocity", "yVelocity", "xAcceleration", "yAcceleration"
H_FSD, H_BSD, H_DHW, H_THW, H_TTC, H_PXV = (
    "frontSightDistance",
    "backSightDistance",
    "dhw",
    "thw",
    "ttc",
    "precedingXVelocity",
)
H_NEIGHBOURS: tuple[str, ...] = tuple(NEIGHBOUR_SOURCE)  # highD neighbour columns, canonical slot order
H_LANE = "laneId"
HIGHD_TRACKS: tuple[str, ...] = (
    H_FRAME, H_ID, H_X, H_Y, H_WIDTH, H_HEIGHT, H_XV, H_YV, H_XA, H_YA,
    H_FSD, H_BSD, H_DHW, H_THW, H_TTC, H_PXV, *H_NEIGHBOURS, H_LANE,
)  # fmt: skip
H_INITIAL, H_FINAL, H_NUMFRAMES, H_CLASS, H_DIR = (
    "initialFrame",
    "finalFrame",
    "numFrames",
    "class",
    "drivingDirection",
)
HIGHD_TRACKS_META: tuple[str, ...] = (
    H_ID, H_WIDTH, H_HEIGHT, H_INITIAL, H_FINAL, H_NUMFRAMES, H_CLASS, H_DIR, "traveledDistance",
    "minXVelocity", "maxXVelocity", "meanXVelocity", "minDHW", "minTHW", "minTTC", "numLaneChanges",
)  # fmt: skip
HIGHD_RECORDING_META: tuple[str, ...] = (
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime", "duration",
    "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars", "numTrucks",
    "upperLaneMarkings", "lowerLaneMarkings",
)  # fmt: skip

# the FCD columns the conversion uses, renamed so they cannot clash with highD names ("id", "x", "y")
_T, _VID, _FX, _FY, _ANGLE, _TYPE, _SPEED, _ACC = (
    "_t",
    "_vid",
    "_fx",
    "_fy",
    "_angle",
    "_type",
    "_speed",
    "_acc",
)
_FCD_IN = {FCD_T: _T, FCD_ID: _VID, FCD_X: _FX, FCD_Y: _FY, FCD_ANGLE: _ANGLE, FCD_TYPE: _TYPE,
           FCD_SPEED: _SPEED, FCD_ACC: _ACC}  # fmt: skip


def lane_ids(y_img: np.ndarray, geom: Geometry) -> np.ndarray:
    """highD laneId (n,) int: 1 + number of markings above the centre ``y_img`` (n,), m, image axes.

    For 2x3 lanes: 2, 3, 4 upper carriageway, 5 median, 6, 7, 8 lower (FORMATS.md).
    """
    marks = np.asarray(geom.upper_markings + geom.lower_markings)
    return (np.searchsorted(marks, y_img, side="right") + 1).astype(np.int32)


#: samples of noise drawn and dropped before each vehicle's first one (the filter's start-up transient)
NOISE_BURN_IN = 64
#: speed (m/s) from which the measurement noise has its full size; below it the noise shrinks linearly to
#: 0 at a standstill (US-101's stopped vehicles are still: |a_lon| p90 0.23 m/s^2 below 0.5 m/s, against
#: +-1.6 m/s^2 already at 0.5-2 m/s)
NOISE_FULL_SPEED_MPS = 1.5


def observation_noise(vehicle: np.ndarray, speed: np.ndarray, cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """Position noise (m) of rows sorted by (vehicle, frame): ``(along x (n,), along y (n,))``, image axes;
    ``speed`` (n,) m/s of each row.

    Real trajectories are measured, not known: the US-101 scenes' positions wander around the smooth path
    by centimetres at ~1 Hz (their derived a_lon swings by +-1-2 m/s^2 within a second, with an
    autocorrelation of 0.3 at 0.5 s and -0.16 at 1 s; a SUMO vehicle's is smooth), while stopped vehicles
    stay put. Each vehicle's noise is white Gaussian noise through a 2nd-order Butterworth low-pass at
    ``cfg.obs_noise_hz``, scaled to standard deviation ``cfg.obs_noise_lon_m`` along the road (image x) and
    ``cfg.obs_noise_lat_m`` across it (image y), times ``min(1, speed / NOISE_FULL_SPEED_MPS)``; drawn from
    a generator seeded with ``cfg.seed`` in vehicle order (deterministic)."""
    from scipy.signal import butter, sosfilt

    sos = butter(2, cfg.obs_noise_hz, fs=cfg.frame_rate_hz, output="sos")
    impulse = sosfilt(sos, np.r_[1.0, np.zeros(4 * NOISE_BURN_IN * cfg.frame_rate_hz)])
    gain = float(np.sqrt((impulse**2).sum()))  # std of the filtered unit white noise
    rng = np.random.Generator(np.random.PCG64([cfg.seed, 28]))
    n = vehicle.shape[0]
    starts = np.flatnonzero(np.r_[True, vehicle[1:] != vehicle[:-1]]) if n else np.zeros(0, dtype=np.int64)
    ends = np.r_[starts[1:], n]
    out = np.empty((2, n))
    for a, b in zip(starts, ends):
        w = rng.standard_normal((2, b - a + NOISE_BURN_IN))
        out[:, a:b] = sosfilt(sos, w, axis=1)[:, NOISE_BURN_IN:] / gain
    moving = np.clip(np.asarray(speed, dtype=float) / NOISE_FULL_SPEED_MPS, 0.0, 1.0)
    return out[0] * cfg.obs_noise_lon_m * moving, out[1] * cfg.obs_noise_lat_m * moving


def fcd_to_highd(fcd: pl.DataFrame, cfg: SimConfig) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    """Convert SUMO FCD rows to highD ``(tracks, tracksMeta, recordingMeta)`` frames (columns HIGHD_*).

    fcd: one row per (time, vehicle) as ``ingest.sumo.read_fcd`` returns it (SUMO axes, front bumper,
    compass angle in degrees, speed m/s, longitudinal acceleration m/s^2); vehicle ids start with the
    carriageway (``upper``/``lower``), types are ``VTYPES`` ids.
    """
    geom = geometry(cfg)
    vt = pl.DataFrame(
        {
            _TYPE: [t.id for t in VTYPES],
            "L": [t.length_m for t in VTYPES],
            "W": [t.width_m for t in VTYPES],
            H_CLASS: [t.highd_class for t in VTYPES],
        }
    )
    x0, lx = cfg.observed_start_m, cfg.observed_length_m
    d = (
        fcd.select(pl.col(src).alias(dst) for src, dst in _FCD_IN.items())
        .with_columns(
            ((pl.col(_T) - cfg.warmup_s) / cfg.step_s).round().cast(pl.Int64).add(1).alias(H_FRAME),
            pl.when(pl.col(_VID).str.starts_with(UPPER_EDGE))
            .then(pl.lit(UPPER_DIR))
            .otherwise(pl.lit(LOWER_DIR))
            .cast(pl.Int64)
            .alias(H_DIR),
        )
        .filter(pl.col(H_FRAME).is_between(1, cfg.num_frames))
        .join(vt, on=_TYPE, how="left")
    )
    if d.get_column("L").null_count():
        bad = d.filter(pl.col("L").is_null()).get_column(_TYPE)[0]
        raise InputError(None, f"FCD has an unknown vehicle type {bad!r}")
    a = pl.col(_ANGLE).radians()
    hx, hy = a.sin(), a.cos()  # SUMO heading unit vector (x east, y north)
    d = (
        d.with_columns(
            cx=pl.col(_FX) - pl.col("L") / 2 * hx - x0,
            cy=-(pl.col(_FY) - pl.col("L") / 2 * hy) + geom.y_offset_m,
            **{
                H_XV: pl.col(_SPEED) * hx,
                H_YV: -pl.col(_SPEED) * hy,
                H_XA: pl.col(_ACC) * hx,
                H_YA: -pl.col(_ACC) * hy,
            },
        )
        .sort(_VID, H_FRAME)
    )
    if cfg.obs_noise_lon_m > 0 or cfg.obs_noise_lat_m > 0:
        nx, ny = observation_noise(d.get_column(_VID).to_numpy(), d.get_column(_SPEED).to_numpy(), cfg)
        d = d.with_columns(pl.col("cx") + nx, pl.col("cy") + ny)
    d = d.filter(pl.col("cx").is_between(0.0, lx))
    d = d.with_columns(pl.Series(H_LANE, lane_ids(d.get_column("cy").to_numpy(), geom)))

    # Split SUMO vehicles into contiguous pieces (left and re-entered, teleported): frame gap or jump.
    jump = (
        (pl.col("cx").diff().abs() > cfg.max_jump_m) | (pl.col("cy").diff().abs() > cfg.max_jump_m)
    ).fill_null(False)
    gap = (pl.col(H_FRAME).diff() != 1).fill_null(False)
    d = d.with_columns(seg=(gap | jump).cast(pl.Int64).cum_sum().over(_VID))
    pieces = (
        d.group_by(_VID, "seg")
        .agg(pl.col(H_FRAME).min().alias(H_INITIAL))
        .sort(H_INITIAL, _VID, "seg")
        .with_columns(pl.int_range(1, pl.len() + 1, dtype=pl.Int64).alias(H_ID))
    )
    d = d.join(pieces.select(_VID, "seg", H_ID), on=[_VID, "seg"], how="left").sort(H_ID, H_FRAME)

    # Neighbours from the shared finder, relative to each carriageway's direction of travel.
    upper = pl.col(H_DIR) == UPPER_DIR
    d = nb.find_neighbours(
        d.with_columns(
            pl.lit(str(cfg.recording_id)).alias(RECORDING_ID),
            pl.col(H_FRAME).alias(FRAME),
            pl.col(H_ID).alias(TRACK_ID),
            pl.col("L").alias(LENGTH_M),
            pl.when(upper).then(-pl.col("cx")).otherwise(pl.col("cx")).alias(nb.LON_M),
            # +1 = further right of travel: image-down on the lower carriageway, image-up on the upper
            pl.when(upper).then(-pl.col(H_LANE)).otherwise(pl.col(H_LANE)).cast(pl.Int64).alias(nb.LANE_RANK),
            pl.col(H_DIR).alias(nb.CARRIAGEWAY),
        )
    ).rename(dict(zip(NEIGHBOUR_COLUMNS, H_NEIGHBOURS)))

    # Headway quantities from the preceding vehicle at the same frame.
    pre = d.select(
        pl.col(H_ID).alias(H_NEIGHBOURS[0]),
        H_FRAME,
        pl.col(nb.LON_M).alias("p_lon"),
        pl.col("L").alias("p_L"),
        pl.col(H_XV).alias("p_xv"),
    )
    d = d.join(pre, on=[H_NEIGHBOURS[0], H_FRAME], how="left")
    speed = pl.col(H_XV).abs()
    closing = speed - pl.col("p_xv").abs()
    dhw = (pl.col("p_lon") - pl.col("p_L") / 2) - (pl.col(nb.LON_M) + pl.col("L") / 2)
    front = pl.col(nb.LON_M) + pl.col("L") / 2
    rear = pl.col(nb.LON_M) - pl.col("L") / 2
    lon_end = pl.when(upper).then(pl.lit(0.0)).otherwise(pl.lit(lx))  # lon of the section's far end
    d = d.with_columns(
        dhw.fill_null(0.0).alias(H_DHW),
        pl.when(speed > 0).then(dhw / speed).otherwise(0.0).fill_null(0.0).alias(H_THW),
        pl.when(closing > 0).then(dhw / closing).otherwise(0.0).fill_null(0.0).alias(H_TTC),
        pl.col("p_xv").fill_null(0.0).alias(H_PXV),
        (lon_end - front).clip(lower_bound=0.0).alias(H_FSD),
        (rear - (lon_end - lx)).clip(lower_bound=0.0).alias(H_BSD),
        (pl.col("cx") - pl.col("L") / 2).alias(H_X),
        (pl.col("cy") - pl.col("W") / 2).alias(H_Y),
        pl.col("L").alias(H_WIDTH),
        pl.col("W").alias(H_HEIGHT),
        *[pl.col(c).fill_null(0) for c in H_NEIGHBOURS],
    )
    tracks = d.select(HIGHD_TRACKS).sort(H_ID, H_FRAME)  # highD order: by id, then frame

    def pos_min(c: str) -> pl.Expr:
        return pl.col(c).filter(pl.col(c) > 0).min().fill_null(-1.0)

    meta = (
        d.group_by(H_ID)
        .agg(
            pl.col(H_WIDTH).first(),
            pl.col(H_HEIGHT).first(),
            pl.col(H_FRAME).min().alias(H_INITIAL),
            pl.col(H_FRAME).max().alias(H_FINAL),
            pl.len().cast(pl.Int64).alias(H_NUMFRAMES),
            pl.col(H_CLASS).first(),
            pl.col(H_DIR).first(),
            (pl.col("cx").last() - pl.col("cx").first()).abs().alias("traveledDistance"),
            speed.min().alias("minXVelocity"),
            speed.max().alias("maxXVelocity"),
            speed.mean().alias("meanXVelocity"),
            pos_min(H_DHW).alias("minDHW"),
            pos_min(H_THW).alias("minTHW"),
            pos_min(H_TTC).alias("minTTC"),
            (pl.col(H_LANE).diff() != 0).sum().cast(pl.Int64).alias("numLaneChanges"),
        )
        .sort(H_ID)
        .select(HIGHD_TRACKS_META)
    )
    n_cars = int((meta.get_column(H_CLASS) == "Car").sum())
    rate = cfg.frame_rate_hz
    rec = pl.DataFrame(
        {
            "id": [cfg.recording_id],
            "frameRate": [rate],
            "locationId": [cfg.location_id],
            "speedLimit": [round(cfg.speed_limit_mps, 2)],
            "month": ["01"],
            "weekDay": ["Tue"],
            "startTime": ["08:00"],
            "duration": [cfg.num_frames / rate],
            "totalDrivenDistance": [float(meta.get_column("traveledDistance").sum())],
            "totalDrivenTime": [float(meta.get_column(H_NUMFRAMES).sum()) / rate],
            "numVehicles": [meta.height],
            "numCars": [n_cars],
            "numTrucks": [meta.height - n_cars],
            "upperLaneMarkings": [";".join(f"{v:.2f}" for v in geom.upper_markings)],
            "lowerLaneMarkings": [";".join(f"{v:.2f}" for v in geom.lower_markings)],
        }
    ).select(HIGHD_RECORDING_META)
    return tracks, meta, rec


# ----------------------------------------------------------------------------------------------------
# Writing


def readable(path: Path) -> None:
    """Give a temp file the usual umask permissions (mkstemp creates it 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def prefix(recording_id: int, digits: int = 2) -> str:
    """File-name prefix of a recording: highD's two digits ("01_"), more for corpora of > 99 recordings."""
    return f"{recording_id:0{digits}d}_"


def highd_paths(out_dir: Path, recording_id: int = 1, digits: int = 2) -> tuple[Path, Path, Path]:
    """``DIR/NN_tracks.csv``, ``DIR/NN_tracksMeta.csv``, ``DIR/NN_recordingMeta.csv``."""
    p = prefix(recording_id, digits)
    return out_dir / f"{p}tracks.csv", out_dir / f"{p}tracksMeta.csv", out_dir / f"{p}recordingMeta.csv"


def write_highd(
    out_dir: Path,
    tables: tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame],
    recording_id: int = 1,
    digits: int = 2,
) -> list[Path]:
    """Write the three CSVs atomically (each appears only complete); floats with 3 decimals (mm, mm/s)."""
    paths = highd_paths(out_dir, recording_id, digits)
    for df, path in zip(tables, paths):
        with atomic_path(path) as tmp:
            df.write_csv(tmp, float_precision=3)
            readable(tmp)
    return list(paths)
