"""CS-LSTM's social-grid rule (``model.constants``), shared by the window stage and the synthetic scenes."""

from __future__ import annotations

import numpy as np

from xtrack.model.constants import FT_M, GRID_CELL_FT, GRID_CELLS, GRID_COLS, GRID_HALF_EXTENT_FT


def grid_row(dlon_m) -> np.ndarray:
    """Row of a longitudinal offset from the target (m, + ahead): round((dlon_ft + 90) / 15), halves up,
    so row 0 is centred 90 ft behind, 6 alongside, 12 90 ft ahead; -1 where |dlon| >= 90 ft (outside)."""
    ft = np.asarray(dlon_m, dtype=np.float64) / FT_M
    row = np.floor((ft + GRID_HALF_EXTENT_FT) / GRID_CELL_FT + 0.5)
    return np.where(np.abs(ft) < GRID_HALF_EXTENT_FT, row, -1).astype(np.int64)


def cell_offset_ft(dlon_m, row) -> np.ndarray:
    """|offset from the centre of its row| in ft (which of two vehicles in one cell keeps it)."""
    return np.abs(np.asarray(dlon_m) / FT_M - (np.asarray(row) * GRID_CELL_FT - GRID_HALF_EXTENT_FT))


def assign_cells(window: np.ndarray, row: np.ndarray, col: np.ndarray, dlon_m: np.ndarray, track: np.ndarray,
                 n_windows: int) -> np.ndarray:
    """One vehicle per cell: candidates (window index, row, col (0 left, 1 own, 2 right lane), offset, track
    id), all (P,), already inside the grid -> (n_windows, 39) int64 track ids (-1 empty). Of several
    candidates for one cell the one nearest the cell's centre keeps it, ties to the smaller track id."""
    cell = row * GRID_COLS + col
    o = np.lexsort((track, cell_offset_ft(dlon_m, row), cell, window))
    first = np.ones(o.size, bool)
    first[1:] = (window[o][1:] != window[o][:-1]) | (cell[o][1:] != cell[o][:-1])
    o = o[first]
    grid = np.full((n_windows, GRID_CELLS), -1, np.int64)
    grid[window[o], cell[o]] = track[o]
    return grid
