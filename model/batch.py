"""The typed tensor batch every model consumes (built from windows.parquet by ``pipeline.windows``).

Shapes (B scenarios, S = 9 slots: 0 = target, 1..8 = preceding, following, left preceding, left alongside,
left following, right preceding, right alongside, right following; T_h history steps ending at t0
inclusive; T_f future steps after t0, spaced ``dt_s``):

    hist_traj   (B, S, T_h, 4) float32  local x_m, y_m, speed_mps, a_lon_mps2        (X-TRAJ features)
    hist_kin    (B, S, T_h, 2) float32  a_lon_mps2, yaw_rate_rps (local sign)         (X-TRACK features)
    hist_mask   (B, S, T_h)    bool     sample holds data (real, or ghost copy)
    slot_valid  (B, S)         bool     slot takes part in interaction (slot 0 always True)
    slot_ghost  (B, S)         bool     slot is a ghost (filled with the target's motion features)
    grid_cell   (B, S)         int64    CS-LSTM social grid cell row*3+col in 0..38, -1 outside / none
    fut_xy      (B, T_f, 2)    float32  ground-truth future centre, local frame, m
    fut_kin     (B, T_f, 2)    float32  ground-truth a_lon_mps2, yaw_rate_rps
    fut_state   (B, T_f, 2)    float32  ground-truth speed_mps, heading_rad (local)
    init_state  (B, 4)         float32  x_m, y_m, speed_mps, heading_rad (local) at t0
    maneuver    (B,)           int64    index into model.constants.MANEUVERS
    hist_heading     (B, S, T_h) float32  heading_rad (local; 0 where hist_mask is False)
    hist_lane_offset (B, S, T_h) float32  offset from the lane centre line, m, + right of travel (0: unknown)
    hist_lane_known  (B, S, T_h) bool     hist_lane_offset is known (the source has lane geometry)
    slot_size        (B, S, 2)   float32  length_m, width_m of the slot's vehicle (0 for absent slots)
    grid_hist   (B, G, T_h, 4) float32  CS-LSTM social grid (G = 39 = 13 rows x 3 lanes, cell row*3+col, see
                                        ``model.constants``): history of the vehicle in each cell at t0, the
                                        hist_traj features; filled from every vehicle in the grid's extent
    grid_mask   (B, G, T_h)    bool     grid_hist sample holds data; a cell is occupied iff grid_mask[..., -1]
    fut_mask    (B, T_f)       bool     the future step exists (None: every step does). Windows of the
                                        literature's sample set (``balance --protocol cslstm``) keep short
                                        futures: their missing steps are zeros in fut_xy / fut_kin / fut_state
                                        and False here; losses and metrics reduce through ``model.masking``

The last seven are optional when constructing a batch by hand (zeros / False; fut_mask None).

Local frame: x along the road's direction of travel, y to the right of travel; heading measured from x
towards y, so a positive yaw rate turns right.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from xtrack.model.constants import DT_S, GRID_CELLS

TENSOR_FIELDS = (
    "hist_traj",
    "hist_kin",
    "hist_mask",
    "slot_valid",
    "slot_ghost",
    "grid_cell",
    "fut_xy",
    "fut_kin",
    "fut_state",
    "init_state",
    "maneuver",
    "hist_heading",
    "hist_lane_offset",
    "hist_lane_known",
    "slot_size",
    "grid_hist",
    "grid_mask",
    "fut_mask",
)


@dataclass
class WindowBatch:
    hist_traj: torch.Tensor
    hist_kin: torch.Tensor
    hist_mask: torch.Tensor
    slot_valid: torch.Tensor
    slot_ghost: torch.Tensor
    grid_cell: torch.Tensor
    fut_xy: torch.Tensor
    fut_kin: torch.Tensor
    fut_state: torch.Tensor
    init_state: torch.Tensor
    maneuver: torch.Tensor
    hist_heading: torch.Tensor | None = None
    hist_lane_offset: torch.Tensor | None = None
    hist_lane_known: torch.Tensor | None = None
    slot_size: torch.Tensor | None = None
    grid_hist: torch.Tensor | None = None
    grid_mask: torch.Tensor | None = None
    fut_mask: torch.Tensor | None = None
    dt_s: float = DT_S

    def __post_init__(self) -> None:
        like = self.hist_traj
        if self.hist_heading is None:
            self.hist_heading = like.new_zeros(like.shape[:3])
        if self.hist_lane_offset is None:
            self.hist_lane_offset = like.new_zeros(like.shape[:3])
        if self.hist_lane_known is None:
            self.hist_lane_known = torch.zeros(like.shape[:3], dtype=torch.bool, device=like.device)
        if self.slot_size is None:
            self.slot_size = like.new_zeros((*like.shape[:2], 2))
        B, T_h = like.shape[0], like.shape[2]
        if self.grid_hist is None:
            self.grid_hist = like.new_zeros((B, GRID_CELLS, T_h, 4))
        if self.grid_mask is None:
            self.grid_mask = torch.zeros((B, GRID_CELLS, T_h), dtype=torch.bool, device=like.device)

    @property
    def grid_occupied(self) -> torch.Tensor:
        """(B, G) bool: the cell holds a vehicle at t0."""
        return self.grid_mask[:, :, -1]

    @property
    def batch_size(self) -> int:
        return self.hist_traj.shape[0]

    @property
    def t_hist(self) -> int:
        return self.hist_traj.shape[2]

    @property
    def t_fut(self) -> int:
        return self.fut_xy.shape[1]

    def _map(self, fn) -> WindowBatch:
        """A batch of ``fn(tensor)`` for every tensor field (an absent fut_mask stays None)."""
        return WindowBatch(**{f: None if getattr(self, f) is None else fn(getattr(self, f)) for f in TENSOR_FIELDS},
                           dt_s=self.dt_s)

    def to(self, device, non_blocking: bool = False) -> WindowBatch:
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> WindowBatch:
        """A copy in page-locked host memory (for asynchronous host -> GPU copies: ``to(dev, non_blocking=True)``)."""
        return self._map(lambda t: t.pin_memory())

    def index(self, idx) -> WindowBatch:
        """Rows ``idx`` (a slice, index tensor or boolean mask) of every tensor."""
        return self._map(lambda t: t[idx])

    def validate(self) -> WindowBatch:
        """Check shapes, dtypes and invariants; raise ValueError naming the first problem."""
        B, S, T_h, _ = self.hist_traj.shape
        T_f = self.fut_xy.shape[1]
        expect = {
            "hist_traj": ((B, S, T_h, 4), torch.float32),
            "hist_kin": ((B, S, T_h, 2), torch.float32),
            "hist_mask": ((B, S, T_h), torch.bool),
            "slot_valid": ((B, S), torch.bool),
            "slot_ghost": ((B, S), torch.bool),
            "grid_cell": ((B, S), torch.int64),
            "fut_xy": ((B, T_f, 2), torch.float32),
            "fut_kin": ((B, T_f, 2), torch.float32),
            "fut_state": ((B, T_f, 2), torch.float32),
            "init_state": ((B, 4), torch.float32),
            "maneuver": ((B,), torch.int64),
            "hist_heading": ((B, S, T_h), torch.float32),
            "hist_lane_offset": ((B, S, T_h), torch.float32),
            "hist_lane_known": ((B, S, T_h), torch.bool),
            "slot_size": ((B, S, 2), torch.float32),
            "grid_hist": ((B, GRID_CELLS, T_h, 4), torch.float32),
            "grid_mask": ((B, GRID_CELLS, T_h), torch.bool),
            "fut_mask": ((B, T_f), torch.bool),
        }
        for name, (shape, dtype) in expect.items():
            t = getattr(self, name)
            if t is None:  # fut_mask: every step exists
                continue
            if tuple(t.shape) != shape:
                raise ValueError(f"{name}: shape {tuple(t.shape)}, expected {shape}")
            if t.dtype != dtype:
                raise ValueError(f"{name}: dtype {t.dtype}, expected {dtype}")
        if B and not bool(self.slot_valid[:, 0].all()):
            raise ValueError("slot_valid: the target slot 0 must always be valid")
        for name in ("hist_traj", "hist_kin", "fut_xy", "fut_kin", "fut_state", "init_state", "hist_heading",
                     "hist_lane_offset", "slot_size", "grid_hist"):
            if not bool(torch.isfinite(getattr(self, name)).all()):
                raise ValueError(f"{name}: contains NaN or inf")
        if B and (self.grid_cell.min() < -1 or self.grid_cell.max() >= GRID_CELLS):
            raise ValueError(f"grid_cell: values outside -1..{GRID_CELLS - 1}")
        if B and self.fut_mask is not None and not bool(self.fut_mask.any(1).all()):
            raise ValueError("fut_mask: a window has no existing future step")
        return self
