"""Physical constants and fixed dimensions the models need (no polars, no files).

``xtrack.pipeline.schema`` re-exports these: the data artifacts and the models share one definition.
"""

from __future__ import annotations

import math

#: The paper's feasibility limits: |longitudinal acceleration| and |yaw rate| of a real vehicle.
A_LON_MAX_MPS2: float = 9.0
YAW_RATE_MAX_RPS: float = math.radians(71.26)

#: Slots per scenario: 0 = target, then preceding, following, left preceding / alongside / following,
#: right preceding / alongside / following (``schema.NEIGHBOUR_COLUMNS`` order).
N_SLOTS: int = 9

#: Lateral maneuver classes, in the index order of ``WindowBatch.maneuver``.
MANEUVERS: tuple[str, ...] = ("keep_lane", "lane_change_left", "lane_change_right")

#: The physics baselines (``model.physics``): constant velocity, constant acceleration, constant turn
#: rate and acceleration.
PHYSICS_BASELINES: tuple[str, ...] = ("cv", "ca", "ctra")

#: CS-LSTM's social grid (Deo & Trivedi 2018), as in its public code: 13 rows of 15 ft along the road
#: (centred on -90, -75, ..., +90 ft of longitudinal offset from the target, row 0 furthest behind) x 3
#: columns (left lane, own lane, right lane); a vehicle is in the grid when |offset| < 90 ft.
#: Cell index = row * GRID_COLS + col.
FT_M: float = 0.3048
GRID_ROWS: int = 13
GRID_COLS: int = 3
GRID_CELLS: int = GRID_ROWS * GRID_COLS
GRID_CELL_FT: float = 15.0
GRID_HALF_EXTENT_FT: float = 90.0
