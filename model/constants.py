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

#: The paper's window geometry, the stages' defaults: the model samples at ``RATE_HZ`` (``DT_S`` s a step),
#: sees ``HISTORY_S`` s of history (``T_HIST`` samples, t0 included) and predicts ``FUTURE_S`` s ahead
#: (``T_FUT`` samples). Stated here once: ``WindowConfig.rate_hz``, ``BalanceConfig.history_s`` /
#: ``future_s``, ``WindowBatch.dt_s`` and the synthetic batches default to them.
RATE_HZ: float = 5.0
HISTORY_S: float = 3.0
FUTURE_S: float = 5.0
DT_S: float = 1.0 / RATE_HZ  # 0.2 s (1 / 5 rounds to the same double as the literal 0.2)
T_HIST: int = round(HISTORY_S * RATE_HZ) + 1  # 16
T_FUT: int = round(FUTURE_S * RATE_HZ)  # 25

#: CS-LSTM's longitudinal "braking" label (Deo & Trivedi 2018, ``preprocess_data.m``): the target brakes when its
#: future speed is below this share of its past / current speed (``pipeline.cslstm``'s windows' label and the
#: models' ``ManeuverConfig.brake_ratio`` default).
BRAKE_RATIO: float = 0.8

#: Lateral maneuver classes, in the index order of ``WindowBatch.maneuver``.
MANEUVERS: tuple[str, ...] = ("keep_lane", "lane_change_left", "lane_change_right")

#: The physics baselines (``model.physics``): constant velocity, constant acceleration, constant turn
#: rate and acceleration.
PHYSICS_BASELINES: tuple[str, ...] = ("cv", "ca", "ctra")

#: The catalogue name of the model shipped inside the package (``model.registry``: x-track-ctx trained on 5 h
#: of simulated highway; it predicts without training).
PRETRAINED: str = "pretrained"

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

#: windows per forward pass at inference (``model.training.predict_batched``, ``PredictConfig.batch_size``):
#: bounds memory, not results
INFERENCE_BATCH: int = 1024

#: the kinds of modes of a multi-modal head (``model.modes``): "free" (learned, winner-takes-all) or
#: "maneuver" (one per lateral maneuver x hold / brake); here, not in ``model.modes``, so that the command
#: line lists them without importing torch; the first is the default (``ModeConfig.mode_kind``)
MODE_KINDS: tuple[str, ...] = ("free", "maneuver")
