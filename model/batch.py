"""The typed tensor batch every model consumes (built from windows.parquet by ``pipeline.windows``).

Its tensor fields are the window contract's model inputs (``model.contract.BATCH``, in that order), each
with a leading batch axis B: name, dtype, shape, unit and meaning are stated there once (the table:
``contract.table()``, also in ``help(WindowBatch)`` and docs/CONTRACTS.md); ``validate`` checks against it.
Fields whose contract ``batch_default`` is ``zeros`` may be left out when constructing a batch by hand
(zeros / False), ``fut_mask`` may be None (every future step exists). Windows of the literature's sample set
(``balance --protocol cslstm``) keep short futures: their missing steps are zeros in fut_xy / fut_kin /
fut_state and False in fut_mask; losses and metrics reduce through ``model.masking``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from xtrack.model.constants import DT_S, GRID_CELLS
from xtrack.model.contract import BATCH, REQUIRED, ZEROS, sizes, table

TENSOR_FIELDS: tuple[str, ...] = tuple(a.field for a in BATCH)


@dataclass
class WindowBatch:
    """B windows' model inputs, one tensor per field of the window contract (table below), and ``dt_s``,
    the seconds between steps. Local frame: ``model.contract``."""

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
        like = self.hist_traj  # the left-out fields take its device, its float dtype and its B, S, T_h
        B = like.shape[0]
        dims = sizes(like.shape[2], self.fut_xy.shape[1], slots=like.shape[1])
        for a in BATCH:
            if a.batch_default == ZEROS and getattr(self, a.field) is None:
                shape = (B, *a.concrete(dims))
                setattr(self, a.field, like.new_zeros(shape, dtype=torch.bool) if a.dtype == "bool"
                        else like.new_zeros(shape))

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
        """Check shapes, dtypes (the contract's) and invariants; raise ValueError naming the first problem."""
        B, S, T_h, _ = self.hist_traj.shape
        dims = sizes(T_h, self.fut_xy.shape[1], slots=S)
        for a in BATCH:
            t = getattr(self, a.field)
            if t is None:  # fut_mask: every step exists
                continue
            shape, dtype = (B, *a.concrete(dims)), getattr(torch, a.dtype)
            if tuple(t.shape) != shape:
                raise ValueError(f"{a.field}: shape {tuple(t.shape)}, expected {shape}")
            if t.dtype != dtype:
                raise ValueError(f"{a.field}: dtype {t.dtype}, expected {dtype}")
        if B and not bool(self.slot_valid[:, 0].all()):
            raise ValueError("slot_valid: the target slot 0 must always be valid")
        for a in BATCH:
            if a.dtype.startswith("float") and not bool(torch.isfinite(getattr(self, a.field)).all()):
                raise ValueError(f"{a.field}: contains NaN or inf")
        if B and (self.grid_cell.min() < -1 or self.grid_cell.max() >= GRID_CELLS):
            raise ValueError(f"grid_cell: values outside -1..{GRID_CELLS - 1}")
        if B and self.fut_mask is not None and not bool(self.fut_mask.any(1).all()):
            raise ValueError("fut_mask: a window has no existing future step")
        return self


# The dataclass spells its fields for readers and type checkers; they must be the contract's, in its order,
# and exactly the contract's required ones without a default.
assert tuple(f.name for f in fields(WindowBatch))[:-1] == TENSOR_FIELDS, "WindowBatch != model.contract.BATCH"
assert all((f.default is not None) == (a.batch_default == REQUIRED) for f, a in zip(fields(WindowBatch), BATCH))
WindowBatch.__doc__ += "\n\n" + table(batch_only=True)
