"""Synthetic highway windows with lane changes (for tests and benchmarks; no files involved).

``model.xnet.synthetic_batch`` gives constant-acceleration / constant-turn windows; this adds what a
highway scene has beyond that: targets that keep their lane or are part-way through a lane change at t0,
neighbours in the eight slots, further vehicles that are in the social grid but in no slot, and every
``WindowBatch`` field the models read (headings, sizes, the 13 x 3 social grid).
"""

from __future__ import annotations

import numpy as np
import torch

from xtrack.model.batch import WindowBatch
from xtrack.model.constants import DT_S, GRID_CELLS, N_SLOTS, T_FUT, T_HIST
from xtrack.model.grid import assign_cells, grid_row

LANE_W_M = 3.7
#: slot 1..8 -> (lane: -1 left, 0 own, +1 right; side: +1 ahead, 0 alongside, -1 behind)
SLOT_LAYOUT = ((0, 1), (0, -1), (-1, 1), (-1, 0), (-1, -1), (1, 1), (1, 0), (1, -1))
#: vehicles beyond the slots (in no slot): the second vehicle ahead / behind in each of the three lanes
EXTRA_LAYOUT = ((0, 1), (0, -1), (-1, 1), (-1, -1), (1, 1), (1, -1))


def _motion(t: np.ndarray, x0, v0, a, y0, y_shift, tc, dur: float = 4.0):
    """Constant acceleration along x, a smooth (smoothstep) lane change of ``y_shift`` m centred at ``tc`` s
    taking ``dur`` s along y. t (T,) s; the others (N,) -> x, y, speed, a_lon, heading, yaw rate, each (N, T)."""
    t = t[None, :]
    x = x0[:, None] + v0[:, None] * t + 0.5 * a[:, None] * t**2
    vx = v0[:, None] + a[:, None] * t
    u = np.clip((t - tc[:, None]) / dur + 0.5, 0.0, 1.0)
    s = u * u * (3.0 - 2.0 * u)
    vy = y_shift[:, None] * 6.0 * u * (1.0 - u) / dur
    y = y0[:, None] + y_shift[:, None] * s
    heading = np.arctan2(vy, vx)
    yaw = np.gradient(heading, t[0], axis=1)
    return x, y, np.hypot(vx, vy), np.broadcast_to(a[:, None], x.shape), heading, yaw


def highway_batch(n: int = 64, seed: int = 0, t_hist: int = T_HIST, t_fut: int = T_FUT, dt: float = DT_S,
                  p_valid: float = 0.75, p_extra: float = 0.5) -> WindowBatch:
    """``n`` deterministic windows: targets at 20..32 m/s with a constant acceleration (U(-1.5, 1) m/s^2, an
    eighth braking at -4 m/s^2) that keep their lane or change it (a third each way), the change centred
    in -1..+0.5 s around t0 so it is under way in the history. Neighbours (each slot present with
    probability ``p_valid``, half of them appearing part-way through the history) drive at their own
    constant speed and acceleration in their lane; ``p_extra`` of the further vehicles (``EXTRA_LAYOUT``)
    exist. Local frame: origin at the target's first history sample, x along the road, y to the right.
    ``maneuver`` is the target's lane change; ghost slots: none.
    """
    rng = np.random.default_rng(seed)
    t_h = dt * np.arange(-(t_hist - 1), 1)
    t_all = np.concatenate([t_h, dt * np.arange(1, t_fut + 1)])
    man = rng.integers(0, 3, n)  # keep / left / right (model.constants.MANEUVERS)
    shift = np.where(man == 1, -LANE_W_M, np.where(man == 2, LANE_W_M, 0.0))
    v0 = rng.uniform(20.0, 32.0, n)
    acc = rng.uniform(-1.5, 1.0, n)
    acc[: n // 8] = -4.0
    zeros = np.zeros(n)
    tx, ty, tv, ta, th, tw = _motion(t_all, zeros, v0, acc, zeros, shift, rng.uniform(-1.0, 0.5, n))
    ox, oy = tx[:, :1].copy(), ty[:, :1].copy()  # the local origin: the target at the first history step
    tx, ty = tx - ox, ty - oy

    hist = np.zeros((n, N_SLOTS, t_hist, 6))  # x, y, speed, a_lon, heading, yaw rate
    mask = np.zeros((n, N_SLOTS, t_hist), bool)
    valid = np.zeros((n, N_SLOTS), bool)
    hist[:, 0] = np.stack([tx, ty, tv, ta, th, tw], -1)[:, :t_hist]
    mask[:, 0] = valid[:, 0] = True
    cand = []  # (window, lane, dlon at t0, history (n, T_h, 6), mask, track id, slot or -1)
    layout = [(lane, side, s) for s, (lane, side) in enumerate(SLOT_LAYOUT, 1)]
    layout += [(lane, side, -1) for lane, side in EXTRA_LAYOUT]
    for lane, side, slot in layout:
        near = rng.uniform(10.0, 28.0, n) if side else rng.uniform(-2.0, 2.0, n)
        gap = side * (near + (rng.uniform(8.0, 12.0, n) if slot < 0 else 0.0)) if side else near
        x, y, sp, a, hd, yw = _motion(t_h, gap, v0 + rng.uniform(-3.0, 3.0, n), rng.uniform(-0.5, 0.5, n),
                                      lane * LANE_W_M + rng.uniform(-0.3, 0.3, n), zeros, np.full(n, 99.0))
        present = rng.random(n) < (p_valid if slot > 0 else p_extra)
        start = np.where(rng.random(n) < 0.5, rng.integers(0, t_hist - 2, n), 0)
        m = present[:, None] & (np.arange(t_hist)[None, :] >= start[:, None])
        h = np.stack([x - ox, y - oy, sp, a, hd, yw], -1)
        if slot > 0:
            hist[:, slot] = np.where(m[..., None], h, 0.0)
            mask[:, slot] = m
            valid[:, slot] = present
        dlon = x[:, -1] - ox[:, 0] - tx[:, t_hist - 1]  # offset from the target at t0
        cand.append((lane, dlon, np.where(m[..., None], h, 0.0), m, present, slot))

    # social grid: every present vehicle within 90 ft in the target's lane at t0 or next to it
    y0 = ty[:, t_hist - 1] + oy[:, 0]  # the target's lateral position at t0 (lane 0 is centred on 0)
    target_lane = np.round(y0 / LANE_W_M).astype(np.int64)
    found = []  # per candidate: (window, row, col, dlon, candidate id) of those inside the grid
    for k, (lane, dlon, _, _, present, _) in enumerate(cand):
        rel = lane - target_lane
        row = grid_row(dlon)
        w = np.flatnonzero(present & (row >= 0) & (np.abs(rel) <= 1))
        found.append((w, row[w], rel[w] + 1, dlon[w], np.full(w.size, k)))
    grid_tid = assign_cells(*(np.concatenate(a) for a in zip(*found)), n)
    grid_hist = np.zeros((n, GRID_CELLS, t_hist, 4))
    grid_mask = np.zeros((n, GRID_CELLS, t_hist), bool)
    grid_cell = np.full((n, N_SLOTS), -1, np.int64)
    for k, (_, _, h, m, _, slot) in enumerate(cand):
        b, c = np.nonzero(grid_tid == k)
        grid_hist[b, c] = h[b, :, :4]
        grid_mask[b, c] = m[b]
        if slot > 0:
            grid_cell[b, slot] = c

    def f32(a):
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    fut = slice(t_hist, None)
    last = t_hist - 1
    return WindowBatch(
        hist_traj=f32(hist[..., :4]),
        hist_kin=f32(hist[..., [3, 5]]),
        hist_mask=torch.from_numpy(mask),
        slot_valid=torch.from_numpy(valid),
        slot_ghost=torch.zeros(n, N_SLOTS, dtype=torch.bool),
        grid_cell=torch.from_numpy(grid_cell),
        fut_xy=f32(np.stack([tx, ty], -1)[:, fut]),
        fut_kin=f32(np.stack([ta, tw], -1)[:, fut]),
        fut_state=f32(np.stack([tv, th], -1)[:, fut]),
        init_state=f32(np.stack([tx[:, last], ty[:, last], tv[:, last], th[:, last]], -1)),
        maneuver=torch.from_numpy(man.astype(np.int64)),
        hist_heading=f32(hist[..., 4]),
        slot_size=f32(np.where(valid[..., None], [4.5, 1.8], 0.0)),
        grid_hist=f32(grid_hist),
        grid_mask=torch.from_numpy(grid_mask),
        dt_s=dt,
    ).validate()
