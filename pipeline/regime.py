"""Traffic-regime statistics of a derived track set, and the distance between two sets.

A model trained on one data set and used on another sees a different traffic regime; these are the
distributions that decide what it has to predict (issue 28: is the simulated corpus like real traffic?).
Each is a weighted sample (values, weights) over a whole derived table (``xtrack derive`` output):

==================  ======  ==========================================================================
``speed_mps``       m/s     speed of every frame, weighted by its duration (1 / frame rate)
``a_lon_mps2``      m/s^2   longitudinal acceleration of every frame, weighted by duration
``thw_s``           s       time headway of every frame with a preceding vehicle: bumper-to-bumper gap
                            along the road / own speed, at speeds >= ``thw_min_speed_mps``, up to
                            ``thw_max_s``; weighted by duration
``lc_rate_per_km``  1/km    lane changes per vehicle-km of each stretch of traffic: a recording cut in
                            time order into pieces of ``lc_rate_km`` vehicle-km (US-101's scenes hold
                            about that much each), pieces weighted by their vehicle-km (so the weighted mean
                            is the set's own rate and the spread is that of equal exposures)
``lc_lat_speed_mps`` m/s    peak lateral speed in each lane change's core (:func:`lane_change_episodes`)
``lc_duration_s``   s       duration of each lane change's core: the time it takes to move from
                            ``lc_band_m`` one side of where it crosses the marking to ``lc_band_m`` the other
``lane_width_m``    m       width of the lane each frame is on (from the recording's lane geometry),
                            weighted by duration
``cv_fde_m``        m       constant velocity's error at ``future_s`` per candidate window (balance's
                            anchors every ``cv_stride_s``), the three maneuver classes weighted equally
                            (what a class-balanced training or test set holds): the difficulty
==================  ======  ==========================================================================

Lane changes are changes of ``lane_id`` between consecutive frames of a track (as ``balance`` labels
them) that move the vehicle across the marking (a lane id that flickers while a vehicle rides the marking
is none); the lateral speed is ``speed * sin(heading - driving_dir)`` of the derived (smoothed) state, so
it is what a model's history shows. Lane changes cut by a track's start or end are left out of the
duration and peak statistics (their length is unknown), but counted in the rate.

Scenes that repeat the same traffic (CommonRoad cuts overlapping scenes of one map: rows of the same
``split_group`` with the same track id, frame and position, see ``balance.drop_duplicate_scenes``) are
counted once: the first recording in sorted order keeps them.

Two sets are compared per statistic by :mod:`pipeline.regime_compare` (distances, the markdown table).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.balance import BalanceConfig, candidates_frame
from xtrack.pipeline.derive import segments
from xtrack.pipeline.runner import map_ordered


@dataclass(frozen=True)
class Statistic:
    name: str
    unit: str
    doc: str


#: the statistics :func:`regime_stats` computes, in table order (module docstring)
STATISTICS: tuple[Statistic, ...] = (
    Statistic("speed_mps", "m/s", "speed per frame"),
    Statistic("a_lon_mps2", "m/s^2", "longitudinal acceleration per frame"),
    Statistic("thw_s", "s", "time headway to the preceding vehicle per frame"),
    Statistic("lc_rate_per_km", "1/km", "lane changes per vehicle-km per stretch of traffic"),
    Statistic("lc_lat_speed_mps", "m/s", "peak lateral speed per lane change"),
    Statistic("lc_duration_s", "s", "duration per lane change"),
    Statistic("lane_width_m", "m", "width of the occupied lane per frame"),
    Statistic("cv_fde_m", "m", "constant velocity's error at 5 s per window, classes weighted equally"),
)
STAT_NAMES: tuple[str, ...] = tuple(s.name for s in STATISTICS)

NEEDED = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME, schema.T_S, schema.X_M, schema.Y_M,
          schema.LENGTH_M, schema.LANE_ID, schema.DRIVING_DIR_RAD, schema.PRECEDING_ID, schema.SPEED_MPS,
          schema.HEADING_RAD, schema.A_LON_MPS2]


@dataclass(frozen=True)
class RegimeConfig:
    """thw_min_speed_mps / thw_max_s: the frames a time headway is defined for (a stopped vehicle's headway
    is infinite; beyond ``thw_max_s`` the leader no longer constrains the follower). lc_band_m: half the
    lateral extent of a lane change's core (:func:`lane_change_episodes`: a band, not a lateral-speed
    threshold, because NGSIM's lateral speeds are noisy: US-101's median |lateral speed| is 0.13 m/s and
    its 95th percentile 0.58 m/s over all frames). max_episode_s: how far from the crossing a lane change is
    followed. cv_stride_s / history_s / future_s: the candidate windows of ``cv_fde_m`` (balance's).
    lc_rate_km: the vehicle-km of one stretch of ``lc_rate_per_km`` (US-101's 34 distinct scenes hold 1.6
    km each on average: a per-recording rate of a long simulated recording would have a far narrower
    spread for the same rate)."""

    thw_min_speed_mps: float = 2.0
    thw_max_s: float = 10.0
    lc_band_m: float = 1.0
    max_episode_s: float = 10.0
    cv_stride_s: float = 1.0
    history_s: float = 3.0
    future_s: float = 5.0
    lc_rate_km: float = 1.5


@dataclass
class RegimeSample:
    """The weighted samples of every statistic (name -> (values (n,), weights (n,))) and the set's totals
    (``frames``, ``hours`` of vehicle time, ``vehicle_km``, ``lane_changes``, ``recordings``)."""

    values: dict[str, tuple[np.ndarray, np.ndarray]]
    totals: dict[str, float] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------
# one recording


def lateral_speed(df: pl.DataFrame) -> np.ndarray:
    """(n,) m/s lateral speed ``speed * sin(heading - driving_dir)`` (sign: the source frame's turning
    sense; only its sign changes and magnitude are used). 0 where the derived speed is null."""
    v = df[schema.SPEED_MPS].fill_null(0.0).to_numpy()
    h = df[schema.HEADING_RAD].fill_null(0.0).to_numpy()
    d = df[schema.DRIVING_DIR_RAD].to_numpy()
    return v * np.sin(h - d)


def lateral_offsets(x: np.ndarray, y: np.ndarray, ref_xy: tuple[float, float], dir_rad: float) -> np.ndarray:
    """(n,) m lateral position of the points ``x, y`` (n,) relative to ``ref_xy``, across the road's
    direction of travel ``dir_rad`` there (the sign is the source frame's; straight roads: the US-101
    maps, the simulator's)."""
    return -(x - ref_xy[0]) * math.sin(dir_rad) + (y - ref_xy[1]) * math.cos(dir_rad)


def lane_change_episodes(df: pl.DataFrame, rate_hz: float, cfg: RegimeConfig,
                         seg: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lane changes of one recording's rows (sorted by track and frame): ``(crossing row (m,), duration
    s (m,), peak |lateral speed| m/s (m,))``.

    A crossing is a row whose ``lane_id`` differs from the previous row of the same contiguous segment
    (``seg``: :func:`derive.segments`' ``seg_start, seg_len``). Around it, the lane change's *core* is the
    stretch in which the vehicle is within ``cfg.lc_band_m`` laterally of its position at the crossing: it
    starts at the last row before the crossing that is at least that far to one side and ends at the first
    row after it that is at least that far to the other side (so the core is the middle 2 x ``lc_band_m``
    of the lateral move across the marking; with lanes ~3.5 m wide the vehicle is then between the two
    lane centres). Duration = the core's time, peak = the largest |lateral speed| of the derived state in it.
    A crossing whose vehicle comes back to the same side (a vehicle riding the marking: the lane id
    flickers), or one that stays within the band for ``max_episode_s`` on a side, is no lane change;
    further crossings inside a lane change's core are the same lane change. A lane change whose core is
    cut by the segment's start or end counts (rate) but has NaN duration and peak.
    """
    track, frame = df[schema.TRACK_ID].to_numpy(), df[schema.FRAME].to_numpy()
    seg_start, seg_len = seg if seg is not None else segments(track, frame)[:2]
    lane = df[schema.LANE_ID].to_numpy()
    n = lane.shape[0]
    pos = np.arange(n) - seg_start
    cross = np.flatnonzero((pos > 0) & np.r_[False, lane[1:] != lane[:-1]])
    v_lat = np.abs(lateral_speed(df))
    x, y = df[schema.X_M].to_numpy(), df[schema.Y_M].to_numpy()
    d = df[schema.DRIVING_DIR_RAD].to_numpy()
    reach = int(round(cfg.max_episode_s * rate_hz))
    rows, durs, peaks = [], [], []
    core_end = -1  # last row of the previous lane change's core in this segment (n: runs to the end)
    for c in cross:
        s0, s1 = int(seg_start[c]), int(seg_start[c] + seg_len[c] - 1)  # the segment's first and last row
        if c <= core_end and core_end >= s0:
            continue  # inside the previous lane change's core
        lo, hi = max(s0, c - reach), min(s1, c + reach)
        lat = lateral_offsets(x[lo : hi + 1], y[lo : hi + 1], (x[c], y[c]), float(d[c]))
        out = np.abs(lat) >= cfg.lc_band_m
        before = np.flatnonzero(out[: c - lo])  # rows lo .. c-1
        after = np.flatnonzero(out[c - lo :])  # rows c .. hi
        ib = lo + int(before[-1]) if before.size else None
        ia = c + int(after[0]) if after.size else None
        if (ib is None and lo > s0) or (ia is None and hi < s1):
            continue  # within the band for max_episode_s: riding the marking, no lane change
        if ib is not None and ia is not None and np.sign(lat[ib - lo]) == np.sign(lat[ia - lo]):
            continue  # back to the side it came from: the lane id flickered, no lane change
        rows.append(c)
        core_end = ia if ia is not None else s1
        if ib is None or ia is None:
            durs.append(math.nan)
            peaks.append(math.nan)
        else:
            durs.append((ia - ib) / rate_hz)
            peaks.append(float(v_lat[ib : ia + 1].max()))
    return np.asarray(rows, dtype=np.int64), np.asarray(durs, dtype=float), np.asarray(peaks, dtype=float)


def lane_widths(df: pl.DataFrame, rec: dict) -> np.ndarray:
    """(n,) m width of the lane each row is on, from the recording's lane geometry; NaN where unknown.

    highD (and ``xtrack simulate``): the two markings of the row's carriageway that bracket its centre.
    CommonRoad: the mean width of the lanelets of the row's lane index (each: the mean distance of its left
    bound's points from its right bound)."""
    geo = rec.get("lane_geometry") or {}
    n = df.height
    out = np.full(n, np.nan)
    if "upper_markings" in geo:
        y = df[schema.Y_M].to_numpy()
        for marks in (geo.get("upper_markings") or [], geo.get("lower_markings") or []):
            m = np.sort(np.asarray(marks, dtype=float))
            if m.size < 2:
                continue
            k = np.searchsorted(m, y, side="right") - 1
            inside = (k >= 0) & (k < m.size - 1)
            kk = np.clip(k, 0, m.size - 2)
            out = np.where(inside, m[kk + 1] - m[kk], out)
    elif "lanelets" in geo:
        from xtrack.pipeline.ingest.lanelets import nearest_on_polyline

        per_lane: dict[int, list[float]] = {}
        for ll in geo["lanelets"]:
            left, right = np.asarray(ll["left"], float), np.asarray(ll["right"], float)
            w = float(nearest_on_polyline(left, right)[0].mean())
            per_lane.setdefault(int(ll["lane_index"]), []).append(w)
        lane = df[schema.LANE_ID].to_numpy()
        for idx, ws in per_lane.items():
            out[lane == idx] = float(np.mean(ws))
    return out


def time_headways(df: pl.DataFrame) -> np.ndarray:
    """(n,) s bumper-to-bumper gap to the preceding vehicle along the road / own speed; NaN without a
    preceding vehicle in the same frame or at zero speed."""
    pre = df.select(
        pl.col(schema.TRACK_ID).alias(schema.PRECEDING_ID), schema.FRAME,
        pl.col(schema.X_M).alias("_px"), pl.col(schema.Y_M).alias("_py"), pl.col(schema.LENGTH_M).alias("_pl"),
    )
    j = df.select(schema.PRECEDING_ID, schema.FRAME, schema.X_M, schema.Y_M, schema.LENGTH_M,
                  schema.DRIVING_DIR_RAD, schema.SPEED_MPS).join(
        pre, on=[schema.PRECEDING_ID, schema.FRAME], how="left", maintain_order="left")
    d = j[schema.DRIVING_DIR_RAD].to_numpy()
    dx = j["_px"].to_numpy(allow_copy=True) - j[schema.X_M].to_numpy()
    dy = j["_py"].to_numpy(allow_copy=True) - j[schema.Y_M].to_numpy()
    gap = dx * np.cos(d) + dy * np.sin(d) - 0.5 * (j["_pl"].to_numpy(allow_copy=True) + j[schema.LENGTH_M].to_numpy())
    v = j[schema.SPEED_MPS].fill_null(0.0).to_numpy()
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(v > 0, gap / v, np.nan)


def stretch_rates(frame: np.ndarray, step_km: np.ndarray, cross_frame: np.ndarray,
                  stretch_km: float) -> tuple[np.ndarray, np.ndarray]:
    """Lane changes per vehicle-km of consecutive stretches of a recording: ``(rate 1/km (m,), km (m,))``.

    frame (n,): each row's frame; step_km (n,): the vehicle-km each row covers; cross_frame (c,): the frame
    of each lane change. Frames are taken in time order and cut whenever ``stretch_km`` vehicle-km have
    accumulated since the last cut (a frame is never split); the last stretch keeps what is left. Stretches
    without travel are dropped."""
    frames, inv = np.unique(frame, return_inverse=True)
    km = np.bincount(inv, weights=step_km, minlength=frames.size)  # per frame, time order
    cum = np.cumsum(km)
    piece = np.floor(cum / stretch_km - 1e-12).astype(np.int64)  # the stretch each frame belongs to
    piece = np.minimum(piece, piece.max() if piece.size else 0)
    n = int(piece.max()) + 1 if piece.size else 0
    km_piece = np.bincount(piece, weights=km, minlength=n)
    lc = np.bincount(piece[np.searchsorted(frames, cross_frame)], minlength=n) if cross_frame.size else np.zeros(n)
    keep = km_piece > 0
    return lc[keep] / km_piece[keep], km_piece[keep]


def cv_errors(df: pl.DataFrame, rec: dict, cfg: RegimeConfig) -> tuple[np.ndarray, np.ndarray]:
    """CV's displacement error (m) at ``future_s`` of every balance candidate (anchors every ``cv_stride_s``
    with a full history and future) and the candidates' maneuver labels: ``(fde (m,), maneuver (m,) str)``.
    CV rolls out the derived speed and heading at t0, as the ``cv`` baseline does from a window."""
    bcfg = BalanceConfig(stride_s=cfg.cv_stride_s, history_s=cfg.history_s, future_s=cfg.future_s)
    cand = candidates_frame(df, rec, bcfg)
    if cand.height == 0:
        return np.zeros(0), np.zeros(0, dtype=str)
    rate = float(rec["frame_rate_hz"])
    ff = int(round(cfg.future_s * rate))
    key = df.select(schema.TRACK_ID, schema.FRAME).with_row_index("_row")
    rows = cand.select(schema.TRACK_ID, pl.col(schema.T0_FRAME).alias(schema.FRAME)).join(
        key, on=[schema.TRACK_ID, schema.FRAME], how="left", maintain_order="left")["_row"].to_numpy()
    x, y = df[schema.X_M].to_numpy(), df[schema.Y_M].to_numpy()
    v = df[schema.SPEED_MPS].fill_null(0.0).to_numpy()[rows]
    h = df[schema.HEADING_RAD].fill_null(0.0).to_numpy()[rows]
    t = cfg.future_s
    ex = x[rows] + v * np.cos(h) * t - x[rows + ff]
    ey = y[rows] + v * np.sin(h) * t - y[rows + ff]
    return np.hypot(ex, ey), cand[schema.MANEUVER].to_numpy()


def recording_stats(df: pl.DataFrame, rec: dict, cfg: RegimeConfig = RegimeConfig()) -> dict:
    """The raw per-recording material of every statistic: ``df`` = one recording's derived rows (``NEEDED``
    columns, sorted by track and frame), ``rec`` its ``RecordingMeta`` JSON. Returns a dict of arrays and
    totals that :func:`combine` turns into a :class:`RegimeSample`."""
    rate = float(rec["frame_rate_hz"])
    dt = 1.0 / rate
    has_speed = df[schema.SPEED_MPS].is_not_null().to_numpy()
    speed = df[schema.SPEED_MPS].to_numpy(allow_copy=True)
    a_lon = df[schema.A_LON_MPS2].to_numpy(allow_copy=True)
    thw = time_headways(df)
    thw_ok = has_speed & (np.nan_to_num(speed) >= cfg.thw_min_speed_mps) & (thw >= 0) & (thw <= cfg.thw_max_s)
    track, frame = df[schema.TRACK_ID].to_numpy(), df[schema.FRAME].to_numpy()
    seg_start, seg_len, _ = segments(track, frame)
    cross, dur, peak = lane_change_episodes(df, rate, cfg, (seg_start, seg_len))
    width = lane_widths(df, rec)
    fde, man = cv_errors(df, rec, cfg)
    step_km = np.where(has_speed, np.nan_to_num(speed), 0.0) * dt / 1000.0
    km = float(step_km.sum())
    rate, rate_km = stretch_rates(frame, step_km, frame[cross], cfg.lc_rate_km)
    done = ~np.isnan(dur)
    return {
        "speed_mps": speed[has_speed],
        "a_lon_mps2": a_lon[has_speed],
        "thw_s": thw[thw_ok],
        "lc_lat_speed_mps": peak[done],
        "lc_duration_s": dur[done],
        "lane_width_m": width[~np.isnan(width)],
        "cv_fde_m": fde,
        "cv_maneuver": man,
        "dt": dt,
        "vehicle_km": km,
        "lane_changes": int(cross.size),
        "lc_rate_per_km": rate,
        "lc_rate_km": rate_km,
        "frames": int(df.height),
    }


def combine(parts: list[dict]) -> RegimeSample:
    """One :class:`RegimeSample` from :func:`recording_stats` results (weights module docstring)."""
    vals: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def cat(key: str, weight, weight_key: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        v = [p[key] for p in parts]
        w = [p[weight_key] if weight_key else np.full(p[key].size, weight(p)) for p in parts]
        return (np.concatenate(v) if v else np.zeros(0)), (np.concatenate(w) if w else np.zeros(0))

    for k in ("speed_mps", "a_lon_mps2", "thw_s", "lane_width_m"):
        vals[k] = cat(k, lambda p: p["dt"])
    for k in ("lc_lat_speed_mps", "lc_duration_s"):
        vals[k] = cat(k, lambda p: 1.0)
    vals["lc_rate_per_km"] = cat("lc_rate_per_km", None, "lc_rate_km")
    fde = np.concatenate([p["cv_fde_m"] for p in parts]) if parts else np.zeros(0)
    man = np.concatenate([p["cv_maneuver"] for p in parts]) if parts else np.zeros(0, dtype=str)
    w = np.zeros(fde.size)
    for m in schema.MANEUVERS:  # each present class gets the same total weight
        sel = man == m
        if sel.any():
            w[sel] = 1.0 / sel.sum()
    vals["cv_fde_m"] = (fde, w)
    km = sum(p["vehicle_km"] for p in parts)
    totals = {
        "recordings": len(parts),
        "frames": sum(p["frames"] for p in parts),
        "hours": sum(p["speed_mps"].size * p["dt"] for p in parts) / 3600.0,
        "vehicle_km": km,
        "lane_changes": sum(p["lane_changes"] for p in parts),
        "lane_changes_per_km": sum(p["lane_changes"] for p in parts) / km if km > 0 else math.nan,
        "cv_windows": int(fde.size),
        **{f"cv_windows_{m}": int((man == m).sum()) for m in schema.MANEUVERS},
    }
    return RegimeSample(vals, totals)


_KEY = [schema.TRACK_ID, schema.FRAME, schema.X_M, schema.Y_M]


def drop_repeated_rows(df: pl.DataFrame, earlier: list[pl.DataFrame]) -> pl.DataFrame:
    """``df`` without the rows that an ``earlier`` recording of its split group holds too (same track id,
    frame and position to 1 cm: the same traffic cut into two scenes)."""
    if not earlier:
        return df
    seen = pl.concat([e.select(_KEY) for e in earlier]).with_columns(pl.col(schema.X_M, schema.Y_M).round(2)).unique()
    keyed = df.with_columns(pl.col(schema.X_M).round(2).alias("_xr"), pl.col(schema.Y_M).round(2).alias("_yr"))
    return keyed.join(seen, left_on=[schema.TRACK_ID, schema.FRAME, "_xr", "_yr"], right_on=_KEY,
                      how="anti", maintain_order="left").drop("_xr", "_yr")


def _job(path: str, rec: dict, cfg: RegimeConfig, earlier: list[str]) -> dict:
    df = io.read_recording(path, rec["recording_id"], NEEDED)
    df = drop_repeated_rows(df, [io.read_recording(path, r, _KEY) for r in earlier])
    return recording_stats(df, rec, cfg)


def regime_stats(derived: str | Path, cfg: RegimeConfig = RegimeConfig(), workers: int = 1,
                 recordings: list[str] | None = None) -> RegimeSample:
    """Every statistic of a derived table (``xtrack derive`` output), recording by recording
    (``recordings``: only those ids)."""
    derived = Path(derived)
    meta = io.read_meta(derived)
    io.check_columns(derived, NEEDED, "derived table")
    ids = io.recording_ids(derived, meta, "derived table")
    if recordings is not None:
        ids = [r for r in ids if r in set(recordings)]
    recs = meta["recordings"]
    group = {r: recs[r].get("split_group") for r in ids}
    jobs = [(str(derived), recs[r], cfg, [e for e in ids[:i] if group[r] and group[e] == group[r]])
            for i, r in enumerate(ids)]
    return combine(list(map_ordered(_job, jobs, workers, "regime")))
