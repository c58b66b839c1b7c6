"""CS-LSTM ``.mat`` files (``TrainSet.mat`` / ``ValSet.mat`` / ``TestSet.mat``; layout: ``pipeline.mat_layout``)
-> canonical ``schema.TRACKS`` frames: the widely shared NGSIM files, the highD files made the same way, and
``xtrack export-mat``'s own.

One recording per (file, dsId): ``recording_id`` = ``<file stem>-ds<dsId>``; its rows are the ``tracks`` cells of
that dataset (every frame of every vehicle the file holds), ``track_id`` = the vehicle id. The file's split
(``train`` / ``val`` / ``test``, from the name: TrainSet, ValSet, TestSet, or any name holding train / val /
test) is the recording's ``split_group`` and, with the dsId, ``RecordingMeta.attributes["cslstm"]``:
``balance --protocol cslstm`` keeps both, so the file's samples come back with the file's split, and the
recordings of one dsId form one dataset again (``pipeline.cslstm``).

Conversions: feet -> metres; ``frame`` as in the file, ``t_s`` = frame / rate with the rate of xtrack's
``xtrack`` variable, else 10 Hz (NGSIM); the source frame is the file's: x = X (lateral, to the right of
travel), y = Y - length / 2 (the file's Y is the front centre, NGSIM's Local_Y), y axis up, ``driving_dir_rad``
= pi / 2. Velocities and accelerations are null (derive computes them from positions). Lanes, sizes and
classes: from ``xtrack_tracks`` / ``xtrack_vehicles`` where the file has them (xtrack's own exports, which then
read back exactly); otherwise the lane of each sample row is the traj row's, the rows the traj does not list
(each track's first 3 s and last frame) take the lane whose median X (over the dataset's samples) is nearest,
vehicles are cars of ``NOMINAL_SIZE_M`` (the file has no sizes). Neighbours from
:func:`pipeline.neighbours.find_neighbours` (lon = y, lane rank = lane id, one carriageway).

Bad files (``mat_layout.read``): not a MAT-file or v7.3, no ``traj`` / ``tracks``, a ``traj`` without 47 columns,
non-finite values, ids or frames that are not whole numbers, a sample whose track lacks its frame: one line,
exit 2, nothing written. Frames going backwards or repeated within a track are refused by the dispatcher's
``validate_tracks``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.model.constants import FT_M
from xtrack.pipeline import mat_layout as L
from xtrack.pipeline import schema as S
from xtrack.pipeline.cslstm import ATTR
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io import check_file
from xtrack.pipeline.neighbours import CARRIAGEWAY, LANE_RANK, LON_M, find_neighbours
from xtrack.pipeline.schema import RecordingMeta

FORMAT = "cslstm-mat"
#: NGSIM's rate, the rate of a file without xtrack's metadata
DEFAULT_RATE_HZ = 10.0
#: length, width (m) of every vehicle of a file that has no sizes (a passenger car; NGSIM US-101's mean
#: vehicle is 4.4 m x 1.9 m)
NOMINAL_SIZE_M = (4.5, 1.8)


def discover(source: Path) -> list[Path]:
    """The file itself, or every ``*.mat`` in a directory (sorted by name)."""
    source = Path(source)
    if source.is_dir():
        units = sorted(p for p in source.iterdir() if p.suffix.lower() == ".mat" and p.is_file())
        if not units:
            raise InputError(source, "no .mat files in this directory")
        return units
    return [check_file(source)]


def split_of(path: Path, meta: dict) -> str:
    """train / val / test of a file: from its name (TrainSet, ValSet, TestSet, ...), else xtrack's metadata."""
    name = path.stem.lower()
    found = [s for s, key in (("train", "train"), ("val", "val"), ("test", "test")) if key in name]
    if len(found) == 1:
        return found[0]
    if meta.get("split") in S.SPLITS:
        return meta["split"]
    raise InputError(path, "cannot tell the split from the file name (expected TrainSet, ValSet or TestSet)")


def _lanes_from_samples(traj: np.ndarray, ds: int, veh: np.ndarray, frame: np.ndarray, x_ft: np.ndarray
                        ) -> np.ndarray:
    """The lane of every row of one dataset of a file without ``xtrack_tracks`` (module docstring)."""
    rows = traj[traj[:, L.DS] == ds]
    lane = np.zeros(veh.size, np.int64)
    if rows.shape[0] == 0:
        return lane + 1
    vmax = int(max(veh.max(), rows[:, L.VEH].max())) + 1
    fmax = int(max(frame.max(), rows[:, L.FRAME].max())) + 1
    key = veh.astype(np.int64) * fmax + frame.astype(np.int64)
    skey = rows[:, L.VEH].astype(np.int64) * fmax + rows[:, L.FRAME].astype(np.int64)
    assert vmax > 0
    o = np.argsort(skey)
    i = np.clip(np.searchsorted(skey[o], key), 0, o.size - 1)
    hit = skey[o][i] == key
    lane[hit] = rows[o[i[hit]], L.LANE].astype(np.int64)
    ids = np.unique(rows[:, L.LANE].astype(np.int64))
    centre = np.array([np.median(rows[rows[:, L.LANE] == k, L.X]) for k in ids])
    miss = ~hit
    lane[miss] = ids[np.abs(x_ft[miss, None] - centre[None, :]).argmin(1)]
    return lane


def read(unit: Path, **opts) -> Iterator[tuple[pl.DataFrame, RecordingMeta]]:
    """One (TRACKS frame, RecordingMeta) per dsId of a .mat file."""
    unit = check_file(unit)
    mf = L.read(unit)
    split = split_of(unit, mf.meta)
    rate = float(mf.meta.get("rate_hz", DEFAULT_RATE_HZ))
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(unit, f"xtrack metadata gives a frame rate of {rate}")
    datasets = {int(d["ds_id"]): d for d in mf.meta.get("datasets", [])}
    vehicles = {} if mf.vehicles is None else {(int(r[0]), int(r[1])): r for r in mf.vehicles}
    for ds in sorted({k[0] for k in mf.tracks}):
        keys = sorted(k for k in mf.tracks if k[0] == ds)
        geo = np.concatenate([mf.tracks[k] for k in keys])  # (R, 3) frame, X, Y
        veh = np.concatenate([np.full(len(mf.tracks[k]), k[1], np.int64) for k in keys])
        if mf.extra:
            extra = np.concatenate([mf.extra.get(k, np.full((len(mf.tracks[k]), 3), np.nan)) for k in keys])
        else:
            extra = np.full((geo.shape[0], 3), np.nan)
        lane = extra[:, 0].copy()
        if np.isnan(lane).any():
            lane = _lanes_from_samples(mf.traj, ds, veh, geo[:, 0], geo[:, 1]).astype(np.float64)
        length = np.where(np.isnan(extra[:, 1]), NOMINAL_SIZE_M[0], extra[:, 1])
        width = np.where(np.isnan(extra[:, 2]), NOMINAL_SIZE_M[1], extra[:, 2])
        cls = np.array([S.VEHICLE_CLASSES[int(vehicles[(ds, v)][3])] if (ds, v) in vehicles else "car"
                        for v in veh[np.r_[0, np.flatnonzero(np.diff(veh)) + 1]]], dtype=object)
        per_track = np.repeat(np.arange(len(keys)), [len(mf.tracks[k]) for k in keys])
        rec_id = f"{unit.stem}-ds{ds}"
        df = pl.DataFrame({
            S.RECORDING_ID: np.full(geo.shape[0], rec_id, dtype=object).astype(str),
            S.TRACK_ID: veh,
            S.FRAME: geo[:, 0].astype(np.int64),
            S.T_S: geo[:, 0] / rate,
            S.X_M: geo[:, 1] * FT_M,
            S.Y_M: geo[:, 2] * FT_M - 0.5 * length,
            S.LENGTH_M: length,
            S.WIDTH_M: width,
            S.VEHICLE_CLASS: cls[per_track].astype(str),
            S.LANE_ID: lane.astype(np.int32),
        }).with_columns(
            *(pl.lit(None, dtype=pl.Float64).alias(c) for c in (S.VX_MPS, S.VY_MPS, S.AX_MPS2, S.AY_MPS2)),
            pl.lit(math.pi / 2).alias(S.DRIVING_DIR_RAD),
        )  # in file order (each cell's frames as the file lists them): the dispatcher's check sees them so
        df = find_neighbours(df.with_columns(pl.col(S.Y_M).alias(LON_M), pl.col(S.LANE_ID).alias(LANE_RANK),
                                             pl.lit(0).alias(CARRIAGEWAY)))
        attrs = {"ds_id": ds, "split": split, "file": unit.name}
        if ds in datasets:
            attrs["dataset"] = datasets[ds]
        meta = RecordingMeta(recording_id=rec_id, frame_rate_hz=rate, y_axis_up=True, source_format=FORMAT,
                             lane_geometry={"polylines": []}, split_group=split, source_path=str(unit),
                             attributes={ATTR: attrs})
        yield S.conform(df, S.TRACKS), meta
