"""derive stage: tracks.parquet -> derived.parquet (adds ``schema.DERIVED_EXTRA``).

Per recording, per track and per **contiguous run of frames** (a segment: a gap in ``frame`` starts a new
one, so nothing is ever smoothed across a track boundary or a gap), the raw centre positions ``x_m, y_m``
are fitted with a Savitzky-Golay filter and differentiated analytically:

* window, chosen per recording rate (:func:`window_for`): by default (``window_s`` None) the shortest odd
  window whose second derivative amplifies white position noise of ``noise_ref_m`` (5 cm) to at most
  ``max_accel_noise_mps2`` (0.3 m/s^2) of acceleration noise: 13 samples (1.3 s) at 10 Hz, 25 samples
  (1.0 s) at 25 Hz. A fixed 0.5 s window (5 samples at 10 Hz) would amplify the same 5 cm to 2.7 m/s^2:
  a longer window in samples is needed at a lower rate. An explicit ``window_s`` is converted per rate to
  ``w = 2*floor(window_s*rate/2) + 1``; either way at least ``polyorder + 2`` (rounded up to odd). The
  window used is printed per rate and returned per recording;
* edges: the first/last ``w//2`` samples of a segment use the polynomial fitted to the first/last full
  window evaluated at their positions (scipy's ``mode="interp"``), so no padding is invented;
* short segments (``n < w``): the window is lowered to the largest odd length ``<= n``; when even that is
  below the minimum, every derived value of those rows is **null** (the row count always equals the input;
  ``exceeds_bounds`` is False there). balance never anchors on such rows (they cannot hold a full window).

From the smoothed derivatives (source frame, m/s, m/s^2) the stage writes
``vx, vy, ax, ay`` (replacing the source columns, which are nullable and noisy on NGSIM),
``speed = hypot(vx, vy)``, ``heading = atan2(vy, vx)`` wrapped to (-pi, pi],
``a_lon = (vx*ax + vy*ay)/speed`` and ``yaw_rate = (vx*ay - vy*ax)/speed^2``. ``x_m, y_m`` stay the raw
positions (they are the ground truth the models are scored on).

Standstill (``speed < standstill_mps``, default 0.5 m/s): the heading of a stopped vehicle is undefined and
``atan2`` of near-zero smoothed velocities is noise (US-101 is congested, with long stop-and-go phases), so
the heading is held from the last moving sample of the segment (else the next one, else the road's
``driving_dir_rad``), ``yaw_rate`` is 0, and ``a_lon`` is the acceleration projected on that held heading.

Samples with ``|a_lon| > A_LON_MAX_MPS2`` or ``|yaw_rate| > YAW_RATE_MAX_RPS`` are counted (printed and
returned by :func:`derive`) and flagged in ``exceeds_bounds``; they are not altered.

"""

from __future__ import annotations

import functools
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from xtrack.model.config_fields import setting
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError, check_at_most
from xtrack.pipeline.frames import wrap_angle
from xtrack.pipeline.io import check_columns, num_rows, read_recording, recording_ids, sort_tracks
from xtrack.pipeline.runner import map_ordered
from xtrack.pipeline.schema import RecordingMeta

#: the Savitzky-Golay polynomial orders derive takes
POLYORDERS = (2, 3)
#: the largest --standstill-mps (far above any standstill; keeps the option's values finite and sane)
MAX_STANDSTILL_MPS = 100.0
# the noise bound the automatic window is chosen from (the help's "default" says it)
_NOISE_REF_M = 0.05
_MAX_ACCEL_NOISE_MPS2 = 0.3


@dataclass(frozen=True)
class DeriveConfig:
    """window_s: SG window (s), or None to choose it per rate from the noise bound below; polyorder: SG
    polynomial order (2 or 3); standstill_mps: speed below which the heading is held and the yaw rate is 0;
    noise_ref_m / max_accel_noise_mps2: with ``window_s`` None, the window is the shortest whose
    acceleration noise for white position noise of ``noise_ref_m`` stays <= ``max_accel_noise_mps2``."""

    # help, choices and bounds are the command line's too (``cli.options``); validate checks them
    window_s: float | None = setting(
        None, "Savitzky-Golay window, seconds", lo=0.0, lo_open=True, hi=math.inf, hi_open=True,
        unset=f"chosen per source rate so that {_NOISE_REF_M * 100:g} cm of position noise gives at most "
        f"{_MAX_ACCEL_NOISE_MPS2:g} m/s^2 of acceleration noise")
    polyorder: int = setting(2, "Savitzky-Golay polynomial order", choices=POLYORDERS)
    standstill_mps: float = setting(0.5, "below this speed the heading is held and yaw rate is 0, m/s",
                                    lo=0.0, hi=MAX_STANDSTILL_MPS)
    noise_ref_m: float = _NOISE_REF_M
    max_accel_noise_mps2: float = _MAX_ACCEL_NOISE_MPS2

    def validate(self) -> DeriveConfig:
        if self.polyorder not in POLYORDERS:
            raise InputError(None, f"--polyorder must be {' or '.join(map(str, POLYORDERS))}, got {self.polyorder}")
        if self.window_s is not None and not 0 < self.window_s < math.inf:
            raise InputError(None, f"--window-s must be a finite number > 0, got {self.window_s}")
        if not (self.noise_ref_m > 0 and self.max_accel_noise_mps2 > 0):
            raise InputError(None, "the derive noise bound needs positive noise_ref_m and max_accel_noise_mps2")
        if not 0 <= self.standstill_mps < math.inf:
            raise InputError(None, f"--standstill-mps must be a finite number >= 0, got {self.standstill_mps}")
        if self.window_s is not None:
            check_at_most(self.window_s, "--window-s", MAX_AUTO_WINDOW_S * 15, " s")
        check_at_most(self.standstill_mps, "--standstill-mps", MAX_STANDSTILL_MPS, " m/s")
        check_at_most(self.noise_ref_m, "noise_ref_m", 10.0, " m")
        return self


def window_samples(window_s: float, rate_hz: float, polyorder: int) -> int:
    """Odd SG window length in samples for ``window_s`` at ``rate_hz`` (>= the minimum for ``polyorder``)."""
    w = 2 * int(np.floor(window_s * rate_hz / 2.0 + 1e-9)) + 1
    return max(w, min_window(polyorder))


#: longest window the automatic choice may take, s (a bound for pathological settings; at 5 cm / 0.3 m/s^2
#: the choice is 1.3 s at 10 Hz and 1.0 s at 25 Hz)
MAX_AUTO_WINDOW_S = 4.0


def accel_noise_gain(w: int, polyorder: int, dt: float) -> float:
    """Std of the centred SG second derivative (m/s^2) per metre of white position noise."""
    return float(np.sqrt((sg_coeffs(w, polyorder, 2, dt, w // 2) ** 2).sum()))


def window_for(rate_hz: float, cfg: DeriveConfig) -> int:
    """The odd SG window (samples) derive uses at ``rate_hz`` (see the module docstring)."""
    if cfg.window_s is not None:
        return window_samples(cfg.window_s, rate_hz, cfg.polyorder)
    dt = 1.0 / rate_hz
    w = min_window(cfg.polyorder)
    w_max = max(w, window_samples(MAX_AUTO_WINDOW_S, rate_hz, cfg.polyorder))
    while w < w_max and cfg.noise_ref_m * accel_noise_gain(w, cfg.polyorder, dt) > cfg.max_accel_noise_mps2:
        w += 2
    return w


def min_window(polyorder: int) -> int:
    """Smallest odd window that still smooths: >= polyorder + 2."""
    m = polyorder + 2
    return m if m % 2 else m + 1


def sg_coeffs(w: int, polyorder: int, deriv: int, dt: float, pos: int) -> np.ndarray:
    """(w,) coefficients of the ``deriv``-th derivative at window position ``pos``: the computation of
    ``scipy.signal.savgol_coeffs(w, polyorder, deriv, dt, pos, use="dot")`` (scipy 1.17) step by step, so
    the same bits (tests/test_derive.py checks it), without importing ``scipy.signal`` (about 1.4 CPU s per
    process, every pool worker: it pulls in ``scipy.stats``)."""
    from scipy.linalg import lstsq

    x = np.arange(-pos, w - pos, dtype=np.float64)
    A = x ** np.arange(polyorder + 1, dtype=np.float64).reshape(-1, 1)  # (p+1, w) Vandermonde, transposed
    y = np.zeros(polyorder + 1)
    y[deriv] = float(math.factorial(deriv)) / (dt**deriv)
    return lstsq(A, y, cond=np.finfo(np.float64).eps * max(A.shape))[0]


@functools.lru_cache(maxsize=64)  # a handful of (w, polyorder, dt) per run; read-only results
def sg_matrices(w: int, polyorder: int, dt: float) -> np.ndarray:
    """(3, w, w) coefficients: ``C[d, k, j]`` maps the window samples j=0..w-1 to the d-th derivative
    (units per s^d) of the least-squares polynomial evaluated at window position k (k = w//2 is the
    centred filter; other k are the asymmetric edge fits). :func:`sg_coeffs`, i.e. ``scipy.signal.savgol_coeffs``
    (``pos`` = k, ``use="dot"``: correlation order)."""
    C = np.stack([np.stack([sg_coeffs(w, polyorder, d, dt, k) for k in range(w)]) for d in range(3)])
    C.flags.writeable = False  # shared by the cache
    return C


def segments(track: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous runs in rows sorted by (track, frame).

    Returns per row: ``seg_start`` (row index of its segment's first row), ``seg_len`` and ``pos``
    (index within the segment). A new segment starts at a new track or wherever ``frame`` jumps by != 1.
    """
    n = track.shape[0]
    new = np.ones(n, dtype=bool)
    if n > 1:
        new[1:] = (track[1:] != track[:-1]) | (np.diff(frame) != 1)
    starts = np.flatnonzero(new)
    lens = np.diff(np.append(starts, n))
    seg_of_row = np.cumsum(new) - 1
    seg_start = starts[seg_of_row]
    return seg_start, lens[seg_of_row], np.arange(n) - seg_start


_SG_BLOCK = 8192  # rows per cache block of the interior SG correlation (x 2 coordinates x 8 B = 128 KiB)


def savgol_segments(
    values: np.ndarray, seg_start: np.ndarray, seg_len: np.ndarray, pos: np.ndarray, w_max: int,
    polyorder: int, dt: float, derivs: tuple[int, ...] = (0, 1, 2),
) -> tuple[np.ndarray, np.ndarray]:
    """SG smoothing and / or first / second derivative of ``values`` (n, c) within segments.

    Returns ``out`` (len(derivs), n, c) (the derivative orders ``derivs``, each of 0, 1, 2, in that order;
    NaN where the segment is too short; an order not asked for is not computed) and the
    per-row effective window length (0 where too short). Vectorised, two paths with the same arithmetic
    (each output is ``sum_j C[d, k, j] * v[base + j]`` accumulated tap by tap from 0, j = 0..w-1, so both
    give bit-identical values):

    * interior rows (full window ``w_max`` centred on the row, k = w//2; all but ``w_max - 1`` rows of
      each long segment): a correlation over the whole array, one shifted slice per tap;
    * edge rows and rows of short segments: grouped by their effective window length (a handful of
      values), each group gathers its w samples (``values[base + j]``) and asymmetric coefficients.
    """
    n, c = values.shape
    orders = list(derivs)
    out = np.empty((len(orders), n, c))
    wmin = min_window(polyorder)
    w_row = np.minimum(w_max, seg_len - (1 - seg_len % 2))  # largest odd <= seg_len, capped
    w_row = np.where(w_row >= wmin, w_row, 0)
    h_max = w_max // 2
    interior = (w_row == w_max) & (pos >= h_max) & (pos < seg_len - h_max)
    if n >= w_max:
        # every row h..n-h-1 gets the centred filter (rows that are not interior are overwritten below)
        C = sg_matrices(w_max, polyorder, dt)[orders, h_max, :]  # (len(derivs), w): the centred filter
        m = n - 2 * h_max
        tmp = np.empty((_SG_BLOCK, c))
        # blocks of rows that stay in cache while the (<= ~13) taps are accumulated into them
        for b0 in range(0, m, _SG_BLOCK):
            b1 = min(m, b0 + _SG_BLOCK)
            blk, t = out[:, h_max + b0 : h_max + b1], tmp[: b1 - b0]
            blk.fill(0.0)
            for j in range(w_max):  # loop over window taps, not rows
                v = values[b0 + j : b1 + j]
                for d in range(len(orders)):
                    np.multiply(C[d, j], v, out=t)
                    blk[d] += t
    rest = (w_row > 0) & ~interior
    for w in np.unique(w_row[rest]):
        rows = np.flatnonzero(rest & (w_row == w))
        C = sg_matrices(int(w), polyorder, dt)[orders]  # (len(derivs), w, w)
        h = w // 2
        s = np.clip(pos[rows] - h, 0, seg_len[rows] - w)  # window start within the segment
        k = pos[rows] - s  # evaluation position inside that window
        base = seg_start[rows] + s
        acc = np.zeros((len(orders), rows.size, c))
        for j in range(w):
            acc += C[:, k, j][:, :, None] * values[base + j][None, :, :]
        out[:, rows, :] = acc
    out[:, w_row == 0, :] = np.nan  # segments too short (the array ends were never written either)
    return out, w_row


def derive_frame(df: pl.DataFrame, rec: RecordingMeta, cfg: DeriveConfig) -> tuple[pl.DataFrame, dict]:
    """Derived columns for one recording's rows (any order; output sorted by track, frame).

    Returns the ``schema.DERIVED`` frame and counts {rows, segments, null_rows, exceed_a_lon, exceed_yaw}.
    """
    df = sort_tracks(df)
    track = df[schema.TRACK_ID].to_numpy()
    frame = df[schema.FRAME].to_numpy()
    if df.height > 1 and np.any((track[1:] == track[:-1]) & (frame[1:] == frame[:-1])):
        raise InputError(rec.source_path or None,
                         f"recording {rec.recording_id}: duplicate (track_id, frame) rows")
    seg_start, seg_len, pos = segments(track, frame)
    dt = 1.0 / rec.frame_rate_hz
    w = window_for(rec.frame_rate_hz, cfg)
    xy = np.stack([df[schema.X_M].to_numpy(), df[schema.Y_M].to_numpy()], axis=1).astype(np.float64, copy=False)
    # the smoothed positions (order 0) are not stored (x_m, y_m stay raw): only the derivatives are computed
    sg, w_row = savgol_segments(xy, seg_start, seg_len, pos, w, cfg.polyorder, dt, derivs=(1, 2))
    vx, vy = sg[0, :, 0], sg[0, :, 1]
    ax, ay = sg[1, :, 0], sg[1, :, 1]
    ok = w_row > 0
    speed = np.hypot(vx, vy)

    # Heading: hold the last moving sample's heading through stops (see module docstring).
    n = df.height
    idx = np.arange(n)
    moving = ok & (speed >= cfg.standstill_mps)
    raw_heading = np.arctan2(vy, vx)
    last = np.maximum.accumulate(np.where(moving, idx, -1)) if n else idx
    nxt = np.minimum.accumulate(np.where(moving, idx, n)[::-1])[::-1] if n else idx
    seg_end = seg_start + seg_len - 1
    src = np.where(last >= seg_start, last, np.where(nxt <= seg_end, nxt, -1))
    road = df[schema.DRIVING_DIR_RAD].to_numpy().astype(np.float64)
    heading = np.where(moving, raw_heading, np.where(src >= 0, raw_heading[np.maximum(src, 0)], road))
    heading = wrap_angle(heading)

    with np.errstate(invalid="ignore", divide="ignore"):
        a_lon = np.where(moving, (vx * ax + vy * ay) / speed, ax * np.cos(heading) + ay * np.sin(heading))
        yaw = np.where(moving, (vx * ay - vy * ax) / speed**2, 0.0)
    exceeds_a = ok & (np.abs(a_lon) > schema.A_LON_MAX_MPS2)
    exceeds_y = ok & (np.abs(yaw) > schema.YAW_RATE_MAX_RPS)

    def col(a: np.ndarray) -> pl.Series:
        return pl.Series(np.where(ok, a, np.nan)).fill_nan(None)

    out = df.with_columns(
        col(vx).alias(schema.VX_MPS), col(vy).alias(schema.VY_MPS),
        col(ax).alias(schema.AX_MPS2), col(ay).alias(schema.AY_MPS2),
        col(speed).alias(schema.SPEED_MPS), col(heading).alias(schema.HEADING_RAD),
        col(a_lon).alias(schema.A_LON_MPS2), col(yaw).alias(schema.YAW_RATE_RPS),
        pl.Series(exceeds_a | exceeds_y).alias(schema.EXCEEDS_BOUNDS),
    )
    counts = {
        "rows": n,
        "segments": int(np.count_nonzero(pos == 0)),
        "null_rows": int(np.count_nonzero(~ok)),
        "exceed_a_lon": int(exceeds_a.sum()),
        "exceed_yaw": int(exceeds_y.sum()),
        "window_samples": w,
    }
    return schema.conform(out, schema.DERIVED), counts


#: peak memory of deriving one recording, bytes per row (the rows read, the smoothing's arrays, the output
#: table): 507 measured on a 1 M-row recording (ru_maxrss over a fresh process's baseline), with a margin
DERIVE_BYTES_PER_ROW = 600


def _derive_job(path: str, rec_json: dict, cfg: DeriveConfig) -> tuple[pa.Table, dict]:
    """One recording: its derived rows as an Arrow table (what the writer takes; a pool worker's table
    travels through a spool file) and its counts."""
    rec = RecordingMeta.from_json(rec_json)
    # one chunk per column (a recording spans two row groups): the numpy views below are then zero-copy
    # and the table reaches the writer without another copy
    df = read_recording(path, rec.recording_id, bytes_per_row=DERIVE_BYTES_PER_ROW).rechunk()
    bad = df.filter(~(pl.col(schema.X_M).is_finite() & pl.col(schema.Y_M).is_finite()).fill_null(True))
    if bad.height:  # ingest refuses these; a tracks table made elsewhere may hold them
        r = bad.row(0, named=True)
        raise InputError(path, f"recording {rec.recording_id}: {bad.height} row(s) with a non-finite or missing "
                               f"position, first: track {r[schema.TRACK_ID]} frame {r[schema.FRAME]}")
    df, counts = derive_frame(df, rec, cfg)
    return df.rechunk().to_arrow(), counts


def derive(tracks: str | Path, out: str | Path, cfg: DeriveConfig = DeriveConfig(), workers: int = 1) -> dict:
    """Run the derive stage; write ``out`` atomically; return the report {recording_id: counts, 'total': ...}.

    Metadata: {"stage": "derive", "config": asdict(cfg), "recordings": carried from the input,
    "inputs": {"tracks": hash}}. Counts are printed on stderr and returned. Output rows are ordered by recording id, track, frame.
    """
    cfg.validate()
    tracks, out = Path(tracks), Path(out)
    io.check_output(out, "derive", "derived table", inputs=[tracks])
    meta = io.read_meta(tracks)
    check_columns(tracks, schema.required_names(schema.TRACKS), "tracks table")
    rec_ids = recording_ids(tracks, meta, "tracks table")
    recs = meta["recordings"]
    report: dict = {}
    total = {"rows": 0, "segments": 0, "null_rows": 0, "exceed_a_lon": 0, "exceed_yaw": 0}
    out_meta = {"stage": "derive", "config": asdict(cfg), "recordings": recs, "inputs": {}}
    jobs = [(str(tracks), recs[r], cfg) for r in rec_ids]
    # Stream: one recording in memory at a time (the counts cannot go into the metadata, which must be
    # final before the first write; they are printed and returned instead). The input hash (a few hundred
    # MB at dataset scale) is computed in a thread while the first recordings are derived.
    with ThreadPoolExecutor(1) as hasher, io.ParquetStreamWriter(out, out_meta) as w:
        tracks_hash = hasher.submit(io.hash_file, tracks)
        for r, (df, c) in zip(rec_ids, map_ordered(_derive_job, jobs, workers, "derive", owner=out)):
            report[r] = c
            for k in total:
                total[k] += c[k]
            if df.num_rows:
                if w.rows == 0:
                    w.set_meta({**out_meta, "inputs": {"tracks": tracks_hash.result()}})
                w.write(df)
        if total["rows"] != num_rows(tracks):
            raise InputError(tracks, f"{num_rows(tracks) - total['rows']} row(s) belong to recordings "
                                     "missing from the 'recordings' metadata")
    report["total"] = total
    _print_windows(report, recs, cfg)
    print(
        f"derive: {total['rows']} rows, {total['segments']} segments, {total['null_rows']} null "
        f"(segment too short), |a_lon|>{schema.A_LON_MAX_MPS2:g}: {total['exceed_a_lon']}, "
        f"|yaw rate|>{schema.YAW_RATE_MAX_RPS:.3f}: {total['exceed_yaw']}",
        file=sys.stderr,
    )
    return report


def _print_windows(report: dict, recs: dict, cfg: DeriveConfig) -> None:
    """One line per source rate: the Savitzky-Golay window used and the recordings it was used for."""
    by_rate: dict[float, list[str]] = {}
    for r in report:
        if r != "total":
            by_rate.setdefault(float(recs[r]["frame_rate_hz"]), []).append(r)
    for rate, ids in sorted(by_rate.items()):
        w = report[ids[0]]["window_samples"]
        noise = cfg.noise_ref_m * accel_noise_gain(w, cfg.polyorder, 1.0 / rate)
        names = ", ".join(ids[:4]) + (f", ... ({len(ids)} recordings)" if len(ids) > 4 else "")
        print(f"derive: {rate:g} Hz ({names}): Savitzky-Golay window {w} samples = {w / rate:g} s, order "
              f"{cfg.polyorder}; {cfg.noise_ref_m * 100:g} cm of position noise -> {noise:.2f} m/s^2 "
              "acceleration noise", file=sys.stderr)

