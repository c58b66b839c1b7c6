"""Gathering one recording's derived rows at the frames of its windows (``pipeline.window``): row lookup
by (track, frame), a slot's history in the window's local frame, and the CS-LSTM social grid at t0 with the
histories of the vehicles in it. Arrays only; the window stage owns the files."""

from __future__ import annotations

import numpy as np

from xtrack.model.grid import assign_cells, grid_row
from xtrack.pipeline import schema
from xtrack.pipeline.frames import source_to_local


def lookup(track: np.ndarray, frame: np.ndarray, q_track: np.ndarray, q_frame: np.ndarray) -> np.ndarray:
    """Row index of (q_track, q_frame) in rows sorted by (track, frame), -1 where absent. Any shapes."""
    fmin, fmax = int(frame.min()), int(frame.max())
    span = fmax - fmin + 1
    keys = track * span + (frame - fmin)  # monotonic because rows are sorted by (track, frame)
    inside = (q_frame >= fmin) & (q_frame <= fmax) & (q_track >= 0)  # guards against key aliasing
    q = q_track * span + (np.clip(q_frame, fmin, fmax) - fmin)
    i = np.clip(np.searchsorted(keys, q), 0, keys.size - 1)
    return np.where(inside & (keys[i] == q), i, -1)


class Rows:
    """One recording's derived rows (sorted by track, frame) as numpy arrays, plus a by-frame order."""

    def __init__(self, track, frame, feats, lane, by_frame, frame_sorted):
        self.track, self.frame, self.feats, self.lane = track, frame, feats, lane
        self.by_frame, self.frame_sorted = by_frame, frame_sorted


def hist_traj(feats, ih, origin, rot, ys):
    """History features of rows ``ih`` (B, K, T_h) (-1 = absent) in each window's local frame.

    Returns (traj (B, K, T_h, 4) local x, y (m), speed (m/s), a_lon (m/s^2), zero where masked; mask
    (B, K, T_h) bool: the row exists and its kinematics are not null; local xy of the last step of slot 0
    (B, 2), unmasked). The arithmetic is ``frames.source_to_local``'s, term by term (the same bits), written
    into one preallocated array instead of stacked copies.
    """
    g = np.maximum(ih, 0)
    speed = feats[schema.SPEED_MPS][g]
    mask = (ih >= 0) & ~np.isnan(speed)
    c, s = np.cos(rot)[:, None, None], np.sin(rot)[:, None, None]
    dx = feats[schema.X_M][g] - origin[:, None, None, 0]
    dy = feats[schema.Y_M][g] - origin[:, None, None, 1]
    traj = np.empty(ih.shape + (4,))
    np.add(c * dx, s * dy, out=traj[..., 0])
    lx0 = traj[:, 0, -1, 0].copy()
    np.multiply(ys, -s * dx + c * dy, out=traj[..., 1])
    ly0 = traj[:, 0, -1, 1].copy()
    traj[..., 2] = speed
    traj[..., 3] = feats[schema.A_LON_MPS2][g]
    traj[~mask] = 0.0
    return traj, mask, np.stack([lx0, ly0], axis=1)


def grid_hist(rows: Rows, grid_tid, hist_frames, origin, rot, ys):
    """grid_hist (B, G, T_h, 4) / grid_mask (B, G, T_h) of the grid's vehicles, computed for the occupied
    cells only (most of the 39 are empty: zeros and False, as an absent row gives). grid_hist is float32,
    the stored dtype (the assignment rounds as ``astype`` does)."""
    B, G = grid_tid.shape
    t_hist = hist_frames.shape[1]
    hist = np.zeros((B, G, t_hist, 4), np.float32)
    mask = np.zeros((B, G, t_hist), bool)
    bi, gi = np.nonzero(grid_tid >= 0)
    if bi.size:
        ig = lookup(rows.track, rows.frame, grid_tid[bi, gi][:, None, None], hist_frames[bi][:, None, :])
        h, m, _ = hist_traj(rows.feats, ig, origin[bi], rot[bi], ys)
        hist[bi, gi], mask[bi, gi] = h[:, 0], m[:, 0]
    return hist, mask


def social_grid(rows: Rows, tgt, t0, ht, origin, rot, ys, tgt_xy) -> np.ndarray:
    """(B, G) int64 track id of the vehicle in each social-grid cell at t0 (-1 empty); see ``pipeline.window``'s
    docstring for the rule. ``ht``: target row at t0; ``tgt_xy`` (B, 2): its local position there."""
    B = tgt.shape[0]
    lo = np.searchsorted(rows.frame_sorted, t0, "left")
    cnt = np.searchsorted(rows.frame_sorted, t0, "right") - lo
    pb = np.repeat(np.arange(B), cnt)  # (P,) window of every (window, vehicle at its t0) pair
    r = rows.by_frame[np.arange(pb.size) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)]
    f = rows.feats
    xy = np.stack([f[schema.X_M][r], f[schema.Y_M][r]], axis=-1)
    lxy = source_to_local(xy, origin[pb], rot[pb], ys)
    dlon, dlat = lxy[:, 0] - tgt_xy[pb, 0], lxy[:, 1] - tgt_xy[pb, 1]
    row = grid_row(dlon)
    dl = rows.lane[r] - rows.lane[ht[pb]]
    col = np.where(dl == 0, 1, np.where(np.abs(dl) == 1, np.where(dlat < 0, 0, 2), -1))
    same_dir = np.cos(f[schema.DRIVING_DIR_RAD][r] - f[schema.DRIVING_DIR_RAD][ht[pb]]) > 0
    ok = ((rows.track[r] != tgt[pb]) & same_dir & (row >= 0) & (col >= 0)
          & ~np.isnan(f[schema.SPEED_MPS][r]))
    sel = np.flatnonzero(ok)
    return assign_cells(pb[sel], row[sel], col[sel], dlon[sel], rows.track[r[sel]], B)
