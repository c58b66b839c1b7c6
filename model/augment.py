"""Lateral-mirror augmentation: a window seen in a mirror (left <-> right), with everything that has a side.

Mirroring about the local x axis (the road's direction of travel) negates every lateral quantity and swaps
what is left for what is right:

* local y of positions, headings, yaw rates, lane offsets: sign flipped (the window contract's
  ``lateral`` entries and components: hist, future, initial state, grid);
* neighbour slots: left preceding / alongside / following (3, 4, 5) <-> right ones (6, 7, 8), in every
  per-slot field;
* CS-LSTM social-grid cells: column 0 (left lane) <-> column 2 (right lane), rows kept (``grid_cell`` values
  and the cell axis of ``grid_hist`` / ``grid_mask``);
* maneuver labels: lane_change_left <-> lane_change_right.

Traffic with a keep-right rule is not left-right symmetric, so the mirrored windows are a different
distribution; the recipe's ``mirror_p`` makes this an option to measure, not a default.
"""

from __future__ import annotations

import dataclasses

import torch

from xtrack.model.batch import WindowBatch
from xtrack.model.constants import GRID_CELLS, GRID_COLS, MANEUVERS
from xtrack.model.contract import BATCH

#: slot permutation of the mirror image: slot s of the mirrored window is slot MIRROR_SLOTS[s] of the window
MIRROR_SLOTS = (0, 1, 2, 6, 7, 8, 3, 4, 5)
#: maneuver index permutation (keep, left, right) -> (keep, right, left)
MIRROR_MANEUVERS = (0, 2, 1)
#: social-grid cell permutation: cell c of the mirrored window is cell MIRROR_CELLS[c] of the window
MIRROR_CELLS = tuple(c - c % GRID_COLS + (GRID_COLS - 1 - c % GRID_COLS) for c in range(GRID_CELLS))
assert MANEUVERS[1].endswith("left") and MANEUVERS[2].endswith("right")

# from the window contract: (field, indices along the last axis of its lateral components, None = all of it)
_LATERAL = tuple((a.field, a.lateral_index) for a in BATCH if a.lateral)
_SLOT_FIELDS = tuple(a.field for a in BATCH if a.per_slot)
_CELL_FIELDS = tuple(a.field for a in BATCH if a.per_cell)


def mirror(batch: WindowBatch, rows: torch.Tensor | None = None) -> WindowBatch:
    """The batch with ``rows`` (a (B,) bool mask; None = all) mirrored left <-> right. A new batch; the
    input is not modified. Mirroring twice gives the original back exactly."""
    B = batch.batch_size
    sel = torch.ones(B, dtype=torch.bool, device=batch.fut_xy.device) if rows is None else rows
    perm = torch.tensor(MIRROR_SLOTS, device=sel.device)
    cells = torch.tensor(MIRROR_CELLS, device=sel.device)
    new = {}
    for f in dataclasses.fields(batch):
        v = getattr(batch, f.name)
        if not isinstance(v, torch.Tensor):
            continue
        m = v.clone()
        if f.name in _SLOT_FIELDS:
            m[sel] = m[sel][:, perm]
        elif f.name in _CELL_FIELDS:
            m[sel] = m[sel][:, cells]
        new[f.name] = m
    for name, chs in _LATERAL:
        t = new[name]
        if chs is None:
            t[sel] = -t[sel]
        for ch in chs or ():
            t[sel, ..., ch] = -t[sel, ..., ch]
    g = new["grid_cell"]
    gs = g[sel]
    new["grid_cell"][sel] = torch.where(gs >= 0, cells[gs.clamp_min(0)], gs)
    man = new["maneuver"]
    man[sel] = torch.tensor(MIRROR_MANEUVERS, device=man.device)[man[sel]]
    return dataclasses.replace(batch, **new)
