"""Pure numpy helpers of the recording: vehicle outlines, colours, overlay schedules."""

from __future__ import annotations

import numpy as np

from xtrack.pipeline.palette import ATTENTION, GROUND_TRUTH, REFERENCES

#: vehicles (and their trails) in greys, lighter for the smaller classes: every hue belongs to a model
#: (``pipeline.palette``), so a trail is never taken for a prediction or an attention line
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "car": REFERENCES["vehicles"],
    "truck": (135, 135, 135),
    "motorcycle": (200, 200, 200),
    "other": (155, 155, 155),
}
GT_COLOR = GROUND_TRUTH
ROAD_COLOR = REFERENCES["road"]


def box_outlines(xy: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray) -> np.ndarray:
    """Closed rectangle outlines (N, 5, 2) from centres (N, 2) m, headings (N,) rad, lengths/widths (N,) m.

    Corner order: front-left, front-right, rear-right, rear-left, front-left again (in the heading's frame,
    "left" = +90 degrees from the heading in the source axes).
    """
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    fwd = np.stack([c, s], -1) * (np.asarray(length_m) / 2)[:, None]  # (N, 2)
    side = np.stack([-s, c], -1) * (np.asarray(width_m) / 2)[:, None]  # (N, 2)
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]], dtype=np.float64)  # (5, 2): (fwd, side)
    return xy[:, None, :] + signs[None, :, 0:1] * fwd[:, None, :] + signs[None, :, 1:2] * side[:, None, :]


def attention_colors(w: np.ndarray) -> np.ndarray:
    """RGBA uint8 (N, 4) for weights in [0, 1]: the attention magenta (a hue no model has), opacity
    0.25 + 0.6 w, so a strong link stands out and a weak one stays visible without hiding the predictions."""
    w = np.clip(np.nan_to_num(np.asarray(w, dtype=np.float64)), 0.0, 1.0)
    rgb = np.broadcast_to(np.asarray(ATTENTION, np.uint8), (len(w), 3))
    return np.concatenate([rgb, np.round(255 * (0.25 + 0.6 * w)).astype(np.uint8)[:, None]], 1)


def show_schedule(track_ids: np.ndarray, t0: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Frame at which window i's overlay must be cleared, or -1 when the same track's next window (which
    replaces it) starts before its horizon ends."""
    order = np.lexsort((t0, track_ids))
    nxt_t0 = np.full(len(t0), np.iinfo(np.int64).max)
    same = track_ids[order][1:] == track_ids[order][:-1]
    nxt = np.where(same, t0[order][1:], np.iinfo(np.int64).max)
    nxt_t0[order[:-1]] = nxt
    return np.where(nxt_t0 > end, end, -1)


def runs(track: np.ndarray, frame: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """For samples sorted by (track, frame): (ends a run, clear frame) — a run ends where the next sample of the
    same vehicle is not ``stride`` frames later; the vehicle must vanish one step after it."""
    nxt_same = np.r_[track[1:] == track[:-1], False]
    nxt_frame = np.r_[frame[1:], 0]
    ends = ~(nxt_same & (nxt_frame - frame <= stride))
    return ends, frame + stride


def fit_box(core: np.ndarray, extra: np.ndarray | None = None, margin_m: float = 8.0, min_half_m: float = 9.0,
            extra_frac: float = 0.25) -> tuple[tuple[float, float], tuple[float, float]]:
    """((x0, x1), (y0, y1)) framing the points ``core`` (N, 2) (e.g. a target's history and true future,
    relative to its position at t0, in displayed axes) with ``margin_m`` around them and at least
    ``min_half_m`` to either side of the centre line (so the neighbouring lanes show); ``extra`` (M, 2)
    points (predictions; NaN ignored) widen the box by at most ``extra_frac`` of its size per side, so one
    model running away cannot zoom the view out to nothing."""
    core = np.asarray(core, np.float64).reshape(-1, 2)
    core = core[np.isfinite(core).all(1)]
    lo, hi = core.min(0) - margin_m, core.max(0) + margin_m
    if extra is not None:
        e = np.asarray(extra, np.float64).reshape(-1, 2)
        e = e[np.isfinite(e).all(1)]
        if len(e):
            size = hi - lo
            lo = np.minimum(lo, np.maximum(e.min(0) - margin_m, lo - extra_frac * size))
            hi = np.maximum(hi, np.minimum(e.max(0) + margin_m, hi + extra_frac * size))
    mid = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2, min_half_m)
    return (float(mid[0] - half[0]), float(mid[0] + half[0])), (float(mid[1] - half[1]), float(mid[1] + half[1]))
