"""The literature's sample set: the protocol of CS-LSTM's ``preprocess_data.m`` (Deo & Trivedi 2018), which
the NGSIM / highD tables of CS-LSTM, STDAN, WSiP, BAT, HLTP and PiP are computed on.

``xtrack balance --protocol cslstm`` writes it as scenarios (one per sample; ``pipeline.cslstm_balance``);
``xtrack export-mat`` writes it as the ``.mat`` files those codebases read (``pipeline.mat_layout``);
``xtrack evaluate --protocol cslstm`` scores it the way their evaluation does. Written from the public code's
behaviour, rule by rule:

Datasets (the ``.mat``'s ``dsId``). One per recording and carriageway, numbered 1.. in the order of
(recording id, carriageway). A recording's carriageways are told apart by the direction of travel: the
road axis is the doubled-angle mean of every row's ``driving_dir_rad``; a track whose mean direction is
more than 90 deg from it belongs to carriageway 1 (highD's upper roadway, SUMO's opposite direction).
NGSIM and CommonRoad US-101 have one carriageway.

Frame of each dataset (the layout's "local X lateral, local Y longitudinal, feet"): straight axes, Y along the
dataset's mean direction of travel (the circular mean of its rows' ``driving_dir_rad``) and X to the right of
travel, origin at the source frame's origin, every coordinate divided by 0.3048. A direction within 1e-9 rad of
a multiple of 90 deg is taken exactly (NGSIM, highD, SUMO, and files read back by ``ingest --format
cslstm-mat``), so those coordinates are the source's own, unrotated. The point is the vehicle's **front
centre** (centre + length / 2 along Y), NGSIM's ``Local_Y`` convention; for an NGSIM source this gives back
its Local_X / Local_Y. Straight axes keep every distance exact (the loaders only take differences); on a
curved road (the CommonRoad US-101 maps turn by up to 7 deg within a scene) "lateral" is lateral to the
dataset's mean direction, not to the lane at each point. Coordinates are rounded to float32 once (the
MATLAB code works in single precision) and every rule below reads those float32 values, so a file read
back and written again gives the same rows.

Lanes. The file's lane id counts from the left of travel (NGSIM's numbering): the source ``lane_id`` kept
when it grows to the right (its covariance with X over the dataset's rows is >= 0), else mirrored
(``min + max - lane_id``: highD's upper roadway). ``max_lane`` > 0 counts every lane beyond it as that lane
(``preprocess_data.m`` merges US-101's lanes >= 6, the auxiliary lane and the ramps, into 6).

Per row, on the row index within the track (the tracks are contiguous; where a source has a gap, within
the contiguous run, see ``derive.segments``), with R the source rate in Hz:

* sample (the edge filter): at least ``history_s`` x R rows before it (the track starts >= 3 s before t0)
  and the first 5 Hz future step (R / 5 rows after it) exists: "ends more than one frame after it" at
  10 Hz. Short futures are kept; the loaders mask the missing steps (``fut_mask``).
* lateral maneuver, from the lane ``LAT_WINDOW_S`` x R rows before (lb) and after (ub), both clipped to the
  track: 3 (right) if lane(ub) > lane(t0) or lane(t0) > lane(lb), else 2 (left) if lane(ub) < lane(t0) or
  lane(t0) < lane(lb), else 1 (keep). A move right in the next or the last 4 s wins over a move left.
* longitudinal maneuver, from Y ``LON_FUTURE_S`` x R rows after (ub) and ``LON_PAST_S`` x R rows before
  (lb), clipped: 2 (braking) when (Y(ub) - Y(t0)) / (ub - t0) < ``BRAKE_RATIO`` x (Y(t0) - Y(lb)) / (t0 - lb)
  (IEEE division: a vehicle at a standstill in the past 3 s gives inf or NaN, which is "normal"), else 1;
  1 where ub or lb is t0 itself.
* social grid (``grid_cells``): the vehicles of the same dataset at the same frame in the lanes left, own and
  right (lane - 1, lane, lane + 1) with dY = Y(other) - Y(t0) in (-90, 90) ft (own lane: dY != 0, which also
  leaves out the target); cell = 13 x column (0 left, 1 own, 2 right) + round((dY + 90) / 15), halves up, so
  cell 13c is 90 ft behind and 13c + 12 90 ft ahead, the loader's order. Of several vehicles in one cell the
  one with the largest vehicle id is kept (the reference keeps the last it meets; its files list vehicles by
  id).

Split (``cslstm_split.split_ids``): 70 / 10 / 20 by vehicle id. ``preprocess_data.m`` puts ids <= round(0.7 x
max id) of a recording into train, <= round(0.8 x max id) into val and the rest into test; here the thresholds
are taken over the id range of the split group, lo - 1 + round(share x (max - lo + 1)), which is that rule
whenever the ids start at 1 (NGSIM, highD) and still splits CommonRoad scenes, whose ids start anywhere. The
group is the recording, or its ``split_group`` where the source gives one: the CommonRoad scenes of one map
segment overlap in time and share vehicles (same ids), so the split is decided per (map segment, vehicle id)
and a vehicle that appears in several scenes is in one split in all of them. A sample that repeats one of an
earlier scene of the same group (same vehicle, frame and position) is dropped
(``duplicates.drop_duplicate_scenes``).

Vehicle ids: the track ids where every id of the recording lies in 1..``VEH_ID_MAX`` (the ``tracks`` cell
array is max id wide), else 1.. in the order of (first frame, track id).

Recordings read from a ``.mat`` (``ingest --format cslstm-mat``, ``RecordingMeta.attributes["cslstm"]``)
keep the file's dataset id, lanes and split: the recordings of one dsId (one per file) form one dataset again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.model.constants import BRAKE_RATIO, FT_M, GRID_CELL_FT, GRID_HALF_EXTENT_FT, GRID_ROWS
from xtrack.pipeline import io, schema
from xtrack.pipeline.derive import segments
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.frames import y_sign_for
from xtrack.pipeline.io import read_recording

#: the source columns the protocol reads
NEEDED = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME, schema.T_S, schema.X_M, schema.Y_M,
          schema.LENGTH_M, schema.LANE_ID, schema.DRIVING_DIR_RAD]
#: the loaders' model rate: 3 s of history and 5 s of future down-sampled to 5 Hz (16 + 25 steps)
MODEL_RATE_HZ = 5.0
#: preprocess_data.m's label windows (40, 50 and 30 frames at 10 Hz; its braking ratio: constants.BRAKE_RATIO)
LAT_WINDOW_S = 4.0
LON_FUTURE_S = 5.0
LON_PAST_S = 3.0
#: the largest track id kept as the file's vehicle id (larger ids, or ids < 1, are renumbered)
VEH_ID_MAX = 100_000
#: a dataset direction this close to a multiple of 90 deg (rad) is taken exactly
SNAP_RAD = 1e-9
#: the grid's columns: lane offset -1 (left), 0 (own), +1 (right)
GRID_LANES = 3
N_GRID = GRID_ROWS * GRID_LANES

#: RecordingMeta.attributes key of a recording read from a .mat (``ingest --format cslstm-mat``)
ATTR = "cslstm"

# per-row columns of a dataset's table (internal to the protocol and the .mat export)
CARRIAGEWAY = "_carriageway"
X_FT = "_x_ft"  # float32 lateral, to the right of travel
Y_FT = "_y_ft"  # float32 longitudinal, front centre
LANE = "_lane"  # the file's lane id
SAMPLE = "_sample"  # passes the edge filter


@dataclass(frozen=True)
class Steps:
    """Row counts of the protocol's windows at one source rate."""

    rate_hz: float
    history: int  # rows of history (30 at 10 Hz)
    future: int  # rows of future (50 at 10 Hz)
    step: int  # rows per 5 Hz step (2 at 10 Hz)
    lat: int  # rows before / after for the lateral label (40 at 10 Hz)
    lon_future: int
    lon_past: int

    @classmethod
    def at(cls, rate_hz: float, history_s: float, future_s: float, path=None) -> Steps:
        def rows(seconds: float, what: str) -> int:
            n = seconds * rate_hz
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise InputError(path, f"the cslstm protocol's {what} ({seconds:g} s) is not a whole number of "
                                       f"frames at {rate_hz:g} Hz")
            return int(round(n))

        step = rows(1.0 / MODEL_RATE_HZ, f"{MODEL_RATE_HZ:g} Hz step")
        return cls(rate_hz, rows(history_s, "history"), rows(future_s, "future"), step,
                   rows(LAT_WINDOW_S, "lateral window"), rows(LON_FUTURE_S, "braking window"),
                   rows(LON_PAST_S, "braking reference window"))

    def loader_args(self) -> dict[str, int]:
        """The ``ngsimDataset(path, t_h, t_f, d_s)`` arguments that read this rate's files (30, 50, 2 at 10 Hz)."""
        return {"t_h": self.history, "t_f": self.future, "d_s": self.step}


def round_half_up(v: np.ndarray) -> np.ndarray:
    """MATLAB's round for v >= 0 (halves away from zero), exactly: floor(v + 0.5) can round up v = 0.49999997
    in float32."""
    f = np.floor(v)
    return np.where(v - f >= 0.5, f + 1, f)


# ----------------------------------------------------------------------------------------------------
# datasets: carriageways and their frames
def _snap(angle: float) -> tuple[float, float]:
    """(cos, sin) of ``angle``, exact where it is a multiple of 90 deg (within SNAP_RAD)."""
    k = round(angle / (math.pi / 2))
    if abs(angle - k * math.pi / 2) < SNAP_RAD:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[k % 4]
    return math.cos(angle), math.sin(angle)


def carriageways(track_code: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """Per row its carriageway (0 / 1, by its track's mean direction against the road axis) and per carriageway
    (cos, sin) of its mean direction of travel. track_code (N,) dense 0.. per track; direction (N,) rad."""
    c, s = np.cos(direction), np.sin(direction)
    axis = 0.5 * math.atan2(float((2 * s * c).sum()), float((c * c - s * s).sum()))  # the doubled-angle mean
    n_tracks = int(track_code.max()) + 1 if track_code.size else 0
    tc = np.bincount(track_code, weights=c, minlength=n_tracks)
    ts = np.bincount(track_code, weights=s, minlength=n_tracks)
    back = (tc * math.cos(axis) + ts * math.sin(axis)) < 0  # per track: against the axis
    cw = back[track_code].astype(np.int64)
    dirs = []
    for k in range(2 if back.any() else 1):
        sel = back == bool(k)
        dirs.append(_snap(math.atan2(float(ts[sel].sum()), float(tc[sel].sum()))) if sel.any() else (1.0, 0.0))
    return cw, dirs


def export_xy(x: np.ndarray, y: np.ndarray, length: np.ndarray, cos: float, sin: float, y_sign: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Source centre (m) -> the dataset frame's (X lateral right of travel, Y front centre along travel), ft,
    float32 (``pipeline.frames``' local axes without the origin shift)."""
    lat = y_sign * (-sin * x + cos * y)
    lon = cos * x + sin * y + 0.5 * length
    return (lat / FT_M).astype(np.float32), (lon / FT_M).astype(np.float32)


def file_lanes(lane: np.ndarray, x_ft: np.ndarray, max_lane: int, keep: bool) -> np.ndarray:
    """The file's lane ids (growing to the right of travel) from one dataset's source lane ids (module
    docstring); ``keep``: the lanes are the file's already (read from a .mat)."""
    lane = lane.astype(np.int64)
    if not keep and lane.size > 1 and np.cov(lane.astype(np.float64), x_ft.astype(np.float64))[0, 1] < 0:
        lane = lane.min() + lane.max() - lane
    return np.minimum(lane, max_lane) if max_lane > 0 else lane


def veh_ids(track: np.ndarray, first_frame: np.ndarray) -> np.ndarray:
    """The file's vehicle id of each of one recording's tracks (unique track ids, their first frames)."""
    if track.size == 0 or (track.min() >= 1 and track.max() <= VEH_ID_MAX):
        return track.astype(np.int64)
    order = np.lexsort((track, first_frame))
    out = np.empty(track.size, np.int64)
    out[order] = np.arange(1, track.size + 1)
    return out


# ----------------------------------------------------------------------------------------------------
# labels and the edge filter, per row
def row_labels(seg_start: np.ndarray, seg_len: np.ndarray, lane: np.ndarray, y_ft: np.ndarray, st: Steps
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample (N,) bool, lateral (N,) int64 1..3, longitudinal (N,) int64 1..2) of rows sorted by (track,
    frame), from the segment of every row (``derive.segments``), the file's lanes and Y (float32 ft)."""
    n = lane.shape[0]
    i = np.arange(n)
    first, last = seg_start, seg_start + seg_len - 1
    pos = i - seg_start
    sample = (pos >= st.history) & (pos + st.step <= seg_len - 1)
    ub, lb = np.minimum(last, i + st.lat), np.maximum(first, i - st.lat)
    right = (lane[ub] > lane) | (lane > lane[lb])
    left = (lane[ub] < lane) | (lane < lane[lb])
    lat = np.where(right, 3, np.where(left, 2, 1)).astype(np.int64)
    ub, lb = np.minimum(last, i + st.lon_future), np.maximum(first, i - st.lon_past)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_hist = (y_ft - y_ft[lb]) / (i - lb).astype(np.float32)
        v_fut = (y_ft[ub] - y_ft) / (ub - i).astype(np.float32)
        brake = (v_fut / v_hist) < np.float32(BRAKE_RATIO)
    lon = np.where((ub == i) | (lb == i) | ~brake, 1, 2).astype(np.int64)
    return sample, lat, lon


def grid_cells(frame: np.ndarray, lane: np.ndarray, y_ft: np.ndarray, veh: np.ndarray, rows: np.ndarray,
               chunk: int = 500_000) -> np.ndarray:
    """(len(rows), 39) int64 vehicle ids of the social grid (module docstring; 0 = empty) of the samples
    ``rows`` among one dataset's rows (frame, file lane, Y float32 ft, vehicle id; any order)."""
    out = np.zeros((rows.size, N_GRID), np.int64)
    if rows.size == 0:
        return out
    lmin, lmax = int(lane.min()), int(lane.max())
    n_lanes = lmax - lmin + 3  # room for lane - 1 and lane + 1 without reaching another frame's keys
    block = (frame - int(frame.min())) * n_lanes + (lane - lmin + 1)
    y0 = float(y_ft.min())
    span = float(y_ft.max()) - y0 + 4 * GRID_HALF_EXTENT_FT
    # one sortable number per row: (frame, lane) block, then Y; a block's keys lie within span of its start, so
    # a lookup of Y +- (90 + 1) ft stays inside the block, and the exact test is on the float32 dY
    key = block * span + (y_ft.astype(np.float64) - y0)
    order = np.argsort(key, kind="stable")
    skey, ys, vs = key[order], y_ft[order], veh[order]
    margin = GRID_HALF_EXTENT_FT + 1.0
    half, cell_ft = np.float32(GRID_HALF_EXTENT_FT), np.float32(GRID_CELL_FT)
    flat = out.reshape(-1)
    for c0 in range(0, rows.size, chunk):
        r = rows[c0:c0 + chunk]
        yr = y_ft[r]
        base = block[r] * span + (yr.astype(np.float64) - y0)
        for off in (-1, 0, 1):  # the lane to the left, the own lane, the lane to the right
            kb = base + off * span
            lo = np.searchsorted(skey, kb - margin, "left")
            cnt = np.searchsorted(skey, kb + margin, "right") - lo
            pi = np.repeat(np.arange(r.size), cnt)  # candidate pairs: sample (in the chunk), sorted row
            pos = np.arange(pi.size) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
            dy = ys[pos] - yr[pi]  # float32, as the reference
            ok = np.abs(dy) < half
            if off == 0:
                ok &= dy != 0
            pi, pos, dy = pi[ok], pos[ok], dy[ok]
            cell = (off + 1) * GRID_ROWS + round_half_up((dy + half) / cell_ft).astype(np.int64)
            np.maximum.at(flat, (c0 + pi) * N_GRID + cell, vs[pos])  # of several in one cell the largest id
    return out


# ----------------------------------------------------------------------------------------------------
# one job: the recordings of one dataset group (one recording, or the files' parts of one .mat dsId)
def track_codes(rec: np.ndarray | None, track: np.ndarray) -> np.ndarray:
    """Dense 0.. code of each (recording, track) of rows sorted by them (rec None: one recording)."""
    new = np.ones(track.size, bool)
    if track.size > 1:
        new[1:] = track[1:] != track[:-1]
        if rec is not None:
            new[1:] |= rec[1:] != rec[:-1]
    return np.cumsum(new) - 1


def dataset_table(df: pl.DataFrame, recs: dict[str, dict], st: Steps, max_lane: int, path=None
                  ) -> tuple[pl.DataFrame, list[tuple[float, float]]]:
    """Every row of one job's recordings (sorted by recording, track, frame) with its carriageway, X / Y
    (float32 ft), file lane, edge filter and labels: columns ``NEEDED`` + CARRIAGEWAY, X_FT, Y_FT, LANE,
    SAMPLE, LAT_MANEUVER, LON_MANEUVER, VEH_ID; and (cos, sin) of each carriageway's direction."""
    multi = df[schema.RECORDING_ID].n_unique() > 1
    if multi:  # one recording comes sorted by (track, frame) from read_recording
        df = df.sort(schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME)
    track = df[schema.TRACK_ID].to_numpy()
    rec_codes = df[schema.RECORDING_ID].rank("dense").to_numpy().astype(np.int64) if multi else None
    code = track_codes(rec_codes, track)
    rec0 = recs[df[schema.RECORDING_ID][0]]
    from_mat = ATTR in (rec0.get("attributes") or {})
    cw, dirs = carriageways(code, df[schema.DRIVING_DIR_RAD].to_numpy())
    ys = y_sign_for(bool(rec0["y_axis_up"]))
    x, y, length = (df[c].to_numpy() for c in (schema.X_M, schema.Y_M, schema.LENGTH_M))
    x_ft = np.empty(df.height, np.float32)
    y_ft = np.empty(df.height, np.float32)
    lane = np.empty(df.height, np.int64)
    src_lane = df[schema.LANE_ID].to_numpy()
    for k, (c, s) in enumerate(dirs):
        sel = cw == k
        x_ft[sel], y_ft[sel] = export_xy(x[sel], y[sel], length[sel], c, s, ys)
        lane[sel] = file_lanes(src_lane[sel], x_ft[sel], max_lane, from_mat)
    frame = df[schema.FRAME].to_numpy()
    seg_start, seg_len, _ = segments(code, frame)
    sample, lat, lon = row_labels(seg_start, seg_len, lane, y_ft, st)
    first = np.flatnonzero(np.r_[True, code[1:] != code[:-1]])  # each track's first row
    t_rec = rec_codes[first] if multi else np.zeros(first.size, np.int64)
    t_veh = np.empty(first.size, np.int64)
    for rc in np.unique(t_rec):
        sel = t_rec == rc
        t_veh[sel] = veh_ids(track[first][sel], frame[first][sel])
    veh = t_veh[code]
    return df.with_columns(
        pl.Series(CARRIAGEWAY, cw), pl.Series(X_FT, x_ft), pl.Series(Y_FT, y_ft), pl.Series(LANE, lane),
        pl.Series(SAMPLE, sample), pl.Series(schema.LAT_MANEUVER, lat), pl.Series(schema.LON_MANEUVER, lon),
        pl.Series(schema.VEH_ID, veh)), dirs


@dataclass(frozen=True)
class Job:
    """One dataset group: ``recordings`` read together (one recording, or the parts of one .mat dsId, one per
    file); ``mat_ds_id``: that dsId (None: datasets are numbered in job order)."""

    key: str
    recordings: tuple[str, ...]
    mat_ds_id: int | None = None


def jobs_of(recs: dict[str, dict], path=None) -> list[Job]:
    """The dataset groups of an artifact's recordings, in dataset order; InputError when recordings read from
    a .mat are mixed with others, or their rates differ."""
    from_mat = {r: (m.get("attributes") or {}).get(ATTR) for r, m in recs.items()}
    if any(from_mat.values()) and not all(from_mat.values()):
        raise InputError(path, "recordings read from a .mat (ingest --format cslstm-mat) cannot be mixed with "
                               "others in one cslstm sample set")
    rates = {float(m["frame_rate_hz"]) for m in recs.values()}
    if len(rates) > 1:
        raise InputError(path, f"the cslstm protocol needs one frame rate for every recording, found "
                               f"{', '.join(f'{r:g}' for r in sorted(rates))} Hz")
    if not any(from_mat.values()):
        return [Job(r, (r,)) for r in sorted(recs)]
    by_ds: dict[int, list[str]] = {}
    for r, a in from_mat.items():
        by_ds.setdefault(int(a["ds_id"]), []).append(r)
    return [Job(f"ds{d}", tuple(sorted(rs)), d) for d, rs in sorted(by_ds.items())]


def read_job(path: str | Path, job: Job, columns: list[str]) -> pl.DataFrame:
    """The rows of a job's recordings (``columns``); a NaN / inf (a table edited after xtrack wrote it) is
    refused naming the file, the column and the row, for balance and export-mat alike."""
    parts = [read_recording(path, r, columns) for r in job.recordings]
    df = pl.concat(parts) if len(parts) > 1 else parts[0]
    io.refuse_non_finite(df, path, ident=(schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME))
    return df
