"""The window contract: every array and per-window number of a window, declared once.

A window is one target vehicle at one anchor t0 (its last observed step). ``pipeline.window`` writes one row
of windows.parquet per window, each entry of :data:`WINDOW` a column (arrays stored flat as
``pl.Array(dtype, prod(shape))``, numbers as plain columns; ``pipeline.schema`` derives ``WINDOW_ARRAYS`` and
the column-name constants from here). ``pipeline.windows`` reads them into a ``model.batch.WindowBatch``,
whose tensor fields are the model inputs (:data:`BATCH`) with a leading batch axis B; the other entries are
index only: they identify the window or carry it back to source coordinates, and no model sees them.

Dims (symbolic in ``shape``):

* ``S`` = ``N_SLOTS`` = 9 slots: 0 = the target, then preceding, following, left preceding / alongside /
  following, right preceding / alongside / following (``schema.NEIGHBOUR_COLUMNS`` order);
* ``T_h`` history steps ending at t0 (inclusive), ``T_f`` future steps after t0, spaced ``dt_s``; each
  windows file's metadata holds its own (``T_HIST`` = 16, ``T_FUT`` = 25, ``DT_S`` = 0.2 s by default);
* ``G`` = ``GRID_CELLS`` = 39 cells of CS-LSTM's social grid (13 rows x 3 lanes, cell = row * 3 + col,
  ``model.constants``), filled from every vehicle in its extent at t0, not only the slots' neighbours.

Local frame (the paper's): origin at the target's centre at the first history step, x along the road's
direction of travel, y perpendicular to the right of travel; headings are measured from x towards y, so a
positive yaw rate turns right. ``lateral`` entries are those whose sign flips in the left / right mirror
image of a window (``model.augment``); the mirror also swaps left and right slots and grid columns, and the
values of ``grid_cell`` and ``maneuver_idx``, which no sign flip describes.
"""

from __future__ import annotations

from dataclasses import dataclass

from xtrack.model.constants import GRID_CELLS, N_SLOTS

#: the batch defaults of :class:`WindowArray` (what a batch built by hand without the field holds)
REQUIRED, ZEROS, NONE = "required", "zeros", "none"


@dataclass(frozen=True)
class WindowArray:
    """One entry of a window.

    name: its windows.parquet column (and WindowBatch field unless ``batch_name`` says otherwise).
    dtype: numpy dtype name (``float32``, ``float64``, ``int64``, ``bool``); the tensor's is ``torch.<dtype>``.
    shape: per window, of dims ``S``, ``T_h``, ``T_f``, ``G`` and ints; ``()`` for one number per window.
    unit: of the values ('' none); a tuple gives one per entry of ``components``.
    doc: what the values are.
    components: names of the entries of the last axis, when that axis lists different quantities.
    lateral: True when every value changes sign in the mirror image; a tuple names the components that do.
    model_input: a WindowBatch field; False: index only.
    batch_name: the WindowBatch field's name where it is not ``name``.
    batch_default: what a batch built by hand without the field holds: ``REQUIRED`` (none: it must be
        given), ``ZEROS`` (zeros / False of its shape) or ``NONE`` (None, see the entry's doc).
    optional: a windows file may lack it (written before it existed).
    """

    name: str
    dtype: str
    shape: tuple[str | int, ...]
    unit: str | tuple[str, ...]
    doc: str
    components: tuple[str, ...] = ()
    lateral: bool | tuple[str, ...] = False
    model_input: bool = True
    batch_name: str | None = None
    batch_default: str = REQUIRED
    optional: bool = False

    def __post_init__(self) -> None:
        n = len(self.components)
        if n and self.shape[-1] != n:
            raise ValueError(f"{self.name}: {n} components but a last axis of {self.shape[-1]}")
        if isinstance(self.unit, tuple) and len(self.unit) != n:
            raise ValueError(f"{self.name}: {len(self.unit)} units for {n} components")
        if isinstance(self.lateral, tuple) and not set(self.lateral) <= set(self.components):
            raise ValueError(f"{self.name}: lateral {self.lateral} names no component of {self.components}")

    @property
    def field(self) -> str:
        """The WindowBatch field it feeds (``model_input`` entries)."""
        return self.batch_name or self.name

    @property
    def per_slot(self) -> bool:
        """One value (or array) per slot: the mirror permutes its first axis with the slots."""
        return self.shape[:1] == ("S",)

    @property
    def per_cell(self) -> bool:
        """One value (or array) per social-grid cell: the mirror permutes its first axis with the cells."""
        return self.shape[:1] == ("G",)

    @property
    def lateral_index(self) -> tuple[int, ...] | None:
        """Indices along the last axis of the components that flip sign; None: the whole array does."""
        if self.lateral is True:
            return None
        return tuple(self.components.index(c) for c in self.lateral or ())

    def concrete(self, sizes: dict[str, int]) -> tuple[int, ...]:
        """The shape with each dim replaced by ``sizes[dim]`` (``S``, ``T_h``, ``T_f``, ``G``: :func:`sizes`)."""
        return tuple(sizes[d] if isinstance(d, str) else d for d in self.shape)


def sizes(t_hist: int, t_fut: int, slots: int = N_SLOTS) -> dict[str, int]:
    """Every dim's size: ``slots`` slots, ``t_hist`` / ``t_fut`` steps, the grid's ``GRID_CELLS`` cells."""
    return {"S": slots, "T_h": t_hist, "T_f": t_fut, "G": GRID_CELLS}


# The column names, for the modules that read or write them (``pipeline.schema`` re-exports them).
HIST_TRAJ = "hist_traj"
HIST_KIN = "hist_kin"
HIST_MASK = "hist_mask"
SLOT_VALID = "slot_valid"
SLOT_GHOST = "slot_ghost"
SLOT_TRACK_ID = "slot_track_id"
GRID_CELL = "grid_cell"
FUT_XY = "fut_xy"
FUT_KIN = "fut_kin"
FUT_STATE = "fut_state"
INIT_STATE = "init_state"
MANEUVER_IDX = "maneuver_idx"
ORIGIN_XY = "origin_xy"
ROT_RAD = "rot_rad"
Y_SIGN = "y_sign"
HIST_FRAMES = "hist_frames"
FUT_FRAMES = "fut_frames"
HIST_HEADING = "hist_heading"
HIST_LANE_OFFSET = "hist_lane_offset"
HIST_LANE_KNOWN = "hist_lane_known"
SLOT_SIZE = "slot_size"
GRID_TRACK_ID = "grid_track_id"
GRID_HIST = "grid_hist"
GRID_MASK = "grid_mask"
FUT_MASK = "fut_mask"

_MOTION = ("x", "y", "speed", "a_lon")
_MOTION_UNITS = ("m", "m", "m/s", "m/s^2")
_KIN = ("a_lon", "yaw_rate")
_KIN_UNITS = ("m/s^2", "rad/s")

#: The window, in windows.parquet's column order (the arrays; the numbers sit among the scenario columns,
#: ``schema.WINDOW_SCALARS``). Its model inputs, in this order, are WindowBatch's fields.
WINDOW: tuple[WindowArray, ...] = (
    WindowArray(HIST_TRAJ, "float32", ("S", "T_h", 4), _MOTION_UNITS,
                "history of each slot's vehicle, local frame (X-TRAJ's input; 0 where hist_mask is False)",
                _MOTION, ("y",)),
    WindowArray(HIST_KIN, "float32", ("S", "T_h", 2), _KIN_UNITS,
                "history of each slot's controls, yaw rate in the local frame's sign (X-TRACK's input)", _KIN,
                ("yaw_rate",)),
    WindowArray(HIST_MASK, "bool", ("S", "T_h"), "", "the sample holds data (real, or a ghost's copy)"),
    WindowArray(SLOT_VALID, "bool", ("S",), "",
                "the slot takes part in interaction (a real neighbour or a ghost; slot 0 always)"),
    WindowArray(SLOT_GHOST, "bool", ("S",), "", "the slot is a ghost, filled with the target's motion features"),
    WindowArray(SLOT_TRACK_ID, "int64", ("S",), "", "track id in the slot, -1 = none or ghost", model_input=False),
    WindowArray(GRID_CELL, "int64", ("S",), "", "social-grid cell (row * 3 + col) holding the slot's vehicle, "
                "-1 = none (slot 0, ghosts, absent slots, vehicles outside the grid)"),
    WindowArray(FUT_XY, "float32", ("T_f", 2), ("m", "m"), "ground-truth future centre, local frame", ("x", "y"),
                ("y",)),
    WindowArray(FUT_KIN, "float32", ("T_f", 2), _KIN_UNITS, "ground-truth future controls, local sign", _KIN,
                ("yaw_rate",)),
    WindowArray(FUT_STATE, "float32", ("T_f", 2), ("m/s", "rad"), "ground-truth future speed and heading (local)",
                ("speed", "heading"), ("heading",)),
    WindowArray(INIT_STATE, "float32", (4,), ("m", "m", "m/s", "rad"), "the target's state at t0, local frame",
                ("x", "y", "speed", "heading"), ("y", "heading")),
    WindowArray(MANEUVER_IDX, "int64", (), "", "the target's lateral maneuver over the future, index into "
                "MANEUVERS", batch_name="maneuver"),
    WindowArray(ORIGIN_XY, "float64", (2,), ("m", "m"), "the local origin in source coordinates", ("x", "y"),
                model_input=False),
    WindowArray(ROT_RAD, "float64", (), "rad", "driving_dir_rad at the origin: local x's direction in the source "
                "frame", model_input=False),
    WindowArray(Y_SIGN, "float64", (), "", "+1 where the source frame's y axis points down (highD), -1 up",
                model_input=False),
    WindowArray(HIST_FRAMES, "int64", ("T_h",), "", "source frames of the history steps", model_input=False),
    WindowArray(FUT_FRAMES, "int64", ("T_f",), "", "source frames of the future steps", model_input=False),
    WindowArray(HIST_HEADING, "float32", ("S", "T_h"), "rad", "heading, local frame (0 where hist_mask is False)",
                lateral=True, batch_default=ZEROS),
    WindowArray(HIST_LANE_OFFSET, "float32", ("S", "T_h"), "m",
                "offset from the lane's centre line, + right of travel (0 where unknown)", lateral=True,
                batch_default=ZEROS),
    WindowArray(HIST_LANE_KNOWN, "bool", ("S", "T_h"), "", "hist_lane_offset is known (the source has lanes)",
                batch_default=ZEROS),
    WindowArray(SLOT_SIZE, "float32", ("S", 2), ("m", "m"), "the slot's vehicle's size (0 for absent slots)",
                ("length", "width"), batch_default=ZEROS),
    WindowArray(GRID_TRACK_ID, "int64", ("G",), "", "track id of the vehicle in each cell at t0, -1 = empty",
                model_input=False),
    WindowArray(GRID_HIST, "float32", ("G", "T_h", 4), _MOTION_UNITS,
                "history of each cell's vehicle, as hist_traj (0 where grid_mask is False)", _MOTION, ("y",),
                batch_default=ZEROS),
    WindowArray(GRID_MASK, "bool", ("G", "T_h"), "",
                "the grid_hist sample holds data; a cell is occupied iff its last step does", batch_default=ZEROS),
    WindowArray(FUT_MASK, "bool", ("T_f",), "",
                "the future step exists (False: the track ended; fut_* are 0 there). Only windows of "
                "`balance --protocol cslstm` have False; the batch holds None when every step exists",
                batch_default=NONE, optional=True),
)
#: the model inputs, in WindowBatch's field order
BATCH: tuple[WindowArray, ...] = tuple(a for a in WINDOW if a.model_input)
BY_NAME: dict[str, WindowArray] = {a.name: a for a in WINDOW}


def _cell(v) -> str:
    return ", ".join(v) if isinstance(v, tuple) else str(v)


def table(batch_only: bool = False) -> str:
    """The contract as a Markdown table (docs/CONTRACTS.md holds it; ``tests/test_contract.py`` compares);
    ``batch_only``: WindowBatch's fields, with their batch axis B."""
    rows = ["| name | dtype | shape | unit | lateral | batch | meaning |", "|---|---|---|---|---|---|---|"]
    for a in BATCH if batch_only else WINDOW:
        dims = ("B", *a.shape) if batch_only else a.shape
        shape = f"({', '.join(map(str, dims))}{',' if len(dims) == 1 else ''})"
        what = f"{_cell(a.components)}: {a.doc}" if a.components else a.doc
        lateral = "all" if a.lateral is True else _cell(a.lateral) if a.lateral else ""
        batch = f"`{a.field}`" if a.model_input else "index"
        if a.batch_default != REQUIRED:
            batch += f" ({a.batch_default})"
        rows.append(f"| `{a.name}` | {a.dtype} | {shape} | {_cell(a.unit)} | {lateral} | {batch} | {what} |")
    return "\n".join(rows)
