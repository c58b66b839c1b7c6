"""The one place that names every column, dtype and unit of every xtrack artifact.

Every other module imports names from here; nothing else spells a column name as a literal.

Artifact chain (each a Parquet file, key-value metadata under the key ``xtrack``, see ``pipeline.io``):

    tracks.parquet      TRACKS columns           ingest      one row per (recording, track, frame)
    derived.parquet     TRACKS + DERIVED         derive      + smoothed speed, heading, a_lon, yaw rate
    scenarios.parquet   SCENARIOS                balance     one row per selected anchor t0
    windows.parquet     WINDOWS (fixed arrays)   window      one row per scenario, model-ready arrays
    predictions.parquet PREDICTIONS              predict     one row per (scenario, mode, future step, model)
    *.attention.parquet ATTENTION                predict     one row per (scenario, GAT layer, head, slot)

Coordinate conventions
----------------------
* ``x_m, y_m`` are the vehicle *centre* in the recording's **source** frame (metres). Whether that frame's
  y axis points up (right-handed: NGSIM local, CommonRoad, SUMO) or down (image axes: highD) is stored per
  recording in metadata as ``y_axis_up`` (see :class:`RecordingMeta`).
* ``heading_rad`` and ``yaw_rate_rps`` in derived.parquet are measured in the source frame
  (``atan2(vy, vx)`` of source axes), so on highD a positive yaw rate turns clockwise on screen.
* The model's **local** frame (x along ``driving_dir_rad``, y to the right of travel) is the window
  contract's (``model.contract``); ``pipeline.frames`` owns the transforms.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, get_args, get_type_hints

import polars as pl

from xtrack.model import contract

# Physical bounds (the paper's feasibility limits), slot count and maneuver classes are defined with the
# models (which must not import polars) and shared from there.
from xtrack.model.constants import (  # noqa: F401
    A_LON_MAX_MPS2,
    BRAKE_RATIO,
    DT_S,
    FUTURE_S,
    GRID_CELLS,
    HISTORY_S,
    MANEUVERS,
    N_SLOTS,
    RATE_HZ,
    T_FUT,
    T_HIST,
    YAW_RATE_MAX_RPS,
)
from xtrack.model.contract import MANEUVER_IDX, ROT_RAD, SLOT_TRACK_ID, WINDOW, Y_SIGN

# ----------------------------------------------------------------------------------------------------
# Canonical tracks table.
RECORDING_ID = "recording_id"
TRACK_ID = "track_id"
FRAME = "frame"
T_S = "t_s"
X_M = "x_m"
Y_M = "y_m"
VX_MPS = "vx_mps"
VY_MPS = "vy_mps"
AX_MPS2 = "ax_mps2"
AY_MPS2 = "ay_mps2"
LENGTH_M = "length_m"
WIDTH_M = "width_m"
VEHICLE_CLASS = "vehicle_class"
LANE_ID = "lane_id"
DRIVING_DIR_RAD = "driving_dir_rad"
LANE_OFFSET_M = "lane_offset_m"

PRECEDING_ID = "preceding_id"
FOLLOWING_ID = "following_id"
LEFT_PRECEDING_ID = "left_preceding_id"
LEFT_ALONGSIDE_ID = "left_alongside_id"
LEFT_FOLLOWING_ID = "left_following_id"
RIGHT_PRECEDING_ID = "right_preceding_id"
RIGHT_ALONGSIDE_ID = "right_alongside_id"
RIGHT_FOLLOWING_ID = "right_following_id"

#: The eight neighbour columns in the fixed slot order the window stage uses (slot 1..8; slot 0 = target).
NEIGHBOUR_COLUMNS: tuple[str, ...] = (
    PRECEDING_ID,
    FOLLOWING_ID,
    LEFT_PRECEDING_ID,
    LEFT_ALONGSIDE_ID,
    LEFT_FOLLOWING_ID,
    RIGHT_PRECEDING_ID,
    RIGHT_ALONGSIDE_ID,
    RIGHT_FOLLOWING_ID,
)

VEHICLE_CLASSES: tuple[str, ...] = ("car", "truck", "motorcycle", "other")


@dataclass(frozen=True)
class Column:
    """One column: name, polars dtype, unit ('' for none) and meaning."""

    name: str
    dtype: Any
    unit: str
    doc: str
    nullable: bool = False
    optional: bool = False  # may be absent from a file (older artifacts, sources without it): read as null


TRACKS: tuple[Column, ...] = (
    Column(RECORDING_ID, pl.String, "", "source recording id (highD recording id, NGSIM file/location, CommonRoad benchmarkID)"),
    Column(TRACK_ID, pl.Int64, "", "source vehicle id (highD/NGSIM id, CommonRoad obstacle id)"),
    Column(FRAME, pl.Int64, "", "source frame index"),
    Column(T_S, pl.Float64, "s", "seconds since recording start (source time step x step size; highD: frame / frameRate)"),
    Column(X_M, pl.Float64, "m", "vehicle centre x, source frame"),
    Column(Y_M, pl.Float64, "m", "vehicle centre y, source frame"),
    Column(VX_MPS, pl.Float64, "m/s", "source velocity x (null where the source has none)", True),
    Column(VY_MPS, pl.Float64, "m/s", "source velocity y (null where the source has none)", True),
    Column(AX_MPS2, pl.Float64, "m/s^2", "source acceleration x (null where the source has none)", True),
    Column(AY_MPS2, pl.Float64, "m/s^2", "source acceleration y (null where the source has none)", True),
    Column(LENGTH_M, pl.Float64, "m", "vehicle length (along its heading)"),
    Column(WIDTH_M, pl.Float64, "m", "vehicle width"),
    Column(VEHICLE_CLASS, pl.String, "", "one of car, truck, motorcycle, other"),
    Column(LANE_ID, pl.Int32, "", "lane id; source's own where it has one, else the adapter's lane index"),
    Column(DRIVING_DIR_RAD, pl.Float64, "rad", "road direction of travel at this point, source frame"),
    Column(LANE_OFFSET_M, pl.Float64, "m", "lateral offset of the centre from its lane's centre line, + = right "
           "of travel (null where the source has no lane geometry: NGSIM, or outside every lane)", True, True),
) + tuple(
    Column(c, pl.Int64, "", f"{c[:-3].replace('_', ' ')} vehicle's track_id at this frame (null: none)", True)
    for c in NEIGHBOUR_COLUMNS
)

# ----------------------------------------------------------------------------------------------------
# derive stage adds these.
SPEED_MPS = "speed_mps"
HEADING_RAD = "heading_rad"
A_LON_MPS2 = "a_lon_mps2"
YAW_RATE_RPS = "yaw_rate_rps"
EXCEEDS_BOUNDS = "exceeds_bounds"

DERIVED_EXTRA: tuple[Column, ...] = (
    Column(SPEED_MPS, pl.Float64, "m/s", "speed from smoothed positions (null: segment too short)", True),
    Column(HEADING_RAD, pl.Float64, "rad", "direction of motion from smoothed positions, source frame, in (-pi, pi]", True),
    Column(A_LON_MPS2, pl.Float64, "m/s^2", "longitudinal acceleration along the heading (paper's a_x)", True),
    Column(YAW_RATE_RPS, pl.Float64, "rad/s", "d heading / dt, source frame", True),
    Column(EXCEEDS_BOUNDS, pl.Boolean, "", "|a_lon| > A_LON_MAX_MPS2 or |yaw rate| > YAW_RATE_MAX_RPS"),
)
DERIVED: tuple[Column, ...] = TRACKS + DERIVED_EXTRA

# ----------------------------------------------------------------------------------------------------
# balance stage.
SCENARIO_ID = "scenario_id"
T0_FRAME = "t0_frame"
#: the key of a window (and of every prediction / attention row of it): one target at one t0
WINDOW_KEY: tuple[str, str, str] = (RECORDING_ID, TRACK_ID, T0_FRAME)
_KEY_COLUMNS = (Column(RECORDING_ID, pl.String, "", "recording"), Column(TRACK_ID, pl.Int64, "", "target"),
                Column(T0_FRAME, pl.Int64, "", "last observed frame"))  # as windows, predictions, attention hold it
T0_S = "t0_s"
MANEUVER = "maneuver"
SPLIT = "split"
SPLIT_GROUP = "split_group"

KEEP_LANE, LANE_CHANGE_LEFT, LANE_CHANGE_RIGHT = MANEUVERS  # the label strings are the model's classes
SPLITS: tuple[str, ...] = ("train", "val", "test")
#: sample-set protocols of the balance stage: the paper's balanced anchors, or the literature's every-frame
#: sample set of CS-LSTM's ``preprocess_data.m`` (``pipeline.cslstm``)
PROTOCOL_PAPER = "paper"
PROTOCOL_CSLSTM = "cslstm"
PROTOCOLS: tuple[str, ...] = (PROTOCOL_PAPER, PROTOCOL_CSLSTM)
#: how the cslstm protocol splits its samples: by vehicle id within each split group (the literature's
#: 70 / 10 / 20), or whole split groups where the paper protocol's balance of the same config puts them
#: (its seed, shares or folds), so the samples fall in the splits of the paper's windows
CSLSTM_SPLIT_VEHICLE = "vehicle"
CSLSTM_SPLIT_GROUPS = "groups"
CSLSTM_SPLITS: tuple[str, ...] = (CSLSTM_SPLIT_VEHICLE, CSLSTM_SPLIT_GROUPS)

SCENARIOS: tuple[Column, ...] = (
    Column(SCENARIO_ID, pl.Int64, "", "stable id of the scenario within the file (0..N-1, sorted order)"),
    Column(RECORDING_ID, pl.String, "", "recording of the target"),
    Column(TRACK_ID, pl.Int64, "", "target vehicle"),
    Column(T0_FRAME, pl.Int64, "", "last observed source frame"),
    Column(T0_S, pl.Float64, "s", "t_s at t0"),
    Column(MANEUVER, pl.String, "", "keep_lane | lane_change_left | lane_change_right over the future horizon"),
    Column(SPLIT, pl.String, "", "train | val | test"),
    Column(SPLIT_GROUP, pl.String, "", "the leak-free group the scenario was split by"),
)

# the literature's protocol (``balance --protocol cslstm``, ``pipeline.cslstm``) adds, per scenario, what its
# row of CS-LSTM's ``.mat`` layout holds besides the geometry (``pipeline.mat_layout``):
DS_ID = "ds_id"
VEH_ID = "veh_id"
LAT_MANEUVER = "lat_maneuver"
LON_MANEUVER = "lon_maneuver"
CSLSTM_SCENARIOS: tuple[Column, ...] = (
    Column(DS_ID, pl.Int64, "", "the .mat's dataset id (1-based): one per recording and carriageway"),
    Column(VEH_ID, pl.Int64, "", "the .mat's vehicle id (the track id, or a 1-based renumbering of it)"),
    Column(LAT_MANEUVER, pl.Int64, "", "1 keep lane, 2 left, 3 right: the lane 4 s before / after t0"),
    Column(LON_MANEUVER, pl.Int64, "", f"1 normal, 2 braking: mean speed over the next 5 s < {BRAKE_RATIO} x the past 3 s"),
)

# ----------------------------------------------------------------------------------------------------
# window stage: one row per scenario holding the window contract (``model.contract.WINDOW``: name, dtype,
# shape, unit, lateral, model input or index only). All its column names are ours too (schema.HIST_TRAJ, ...):
globals().update({n: v for n, v in vars(contract).items() if isinstance(v, str) and v in contract.BY_NAME})
assert N_SLOTS == 1 + len(NEIGHBOUR_COLUMNS)
#: numpy dtype name -> polars dtype of the window contract's entries
POLARS_DTYPES: dict[str, Any] = {"float32": pl.Float32, "float64": pl.Float64, "bool": pl.Boolean, "int64": pl.Int64}
#: name -> (numpy dtype string, shape with symbolic dims 'S', 'T_h', 'T_f'; the grid's G is fixed: GRID_CELLS)
WINDOW_ARRAYS: dict[str, tuple[str, tuple]] = {
    a.name: (a.dtype, tuple(GRID_CELLS if d == "G" else d for d in a.shape)) for a in WINDOW if a.shape}
#: arrays a windows file may lack (written before they existed): fut_mask reads as "every step exists"
WINDOW_ARRAYS_OPTIONAL: frozenset[str] = frozenset(a.name for a in WINDOW if a.shape and a.optional)
_NUMBERS = {a.name: Column(a.name, POLARS_DTYPES[a.dtype], a.unit, a.doc) for a in WINDOW if not a.shape}
_SCENARIO = {c.name: c for c in SCENARIOS}
#: scalar columns of windows.parquet besides the arrays: the scenario's and the contract's per-window numbers
WINDOW_SCALARS: tuple[Column, ...] = (_SCENARIO[SCENARIO_ID], *_KEY_COLUMNS, _SCENARIO[MANEUVER],
                                      _NUMBERS[MANEUVER_IDX], _SCENARIO[SPLIT], _NUMBERS[ROT_RAD], _NUMBERS[Y_SIGN])
# the windows' index frame (``pipeline.windows.load_windows``) splits ORIGIN_XY into two float64 columns, m:
ORIGIN_X_M, ORIGIN_Y_M = "origin_x_m", "origin_y_m"

# ----------------------------------------------------------------------------------------------------
# per-epoch training metrics of a run directory (runs/NAME/metrics.parquet, written by `xtrack train`).
EPOCH = "epoch"
TRAIN_LOSS = "train_loss"
VAL_ADE = "val_ade"
VAL_FDE = "val_fde"
LR = "lr"
#: No wall-clock column: the same seed and data give the same metrics.parquet (and checkpoints) byte for
#: byte; an epoch's duration is shown by the progress bar on stderr.
RUN_METRICS: tuple[Column, ...] = (
    Column(EPOCH, pl.Int64, "", "epoch number, 1-based"),
    Column(TRAIN_LOSS, pl.Float64, "", "mean training loss over the epoch (model's loss())"),
    Column(VAL_ADE, pl.Float64, "m", "validation ADE after the epoch"),
    Column(VAL_FDE, pl.Float64, "m", "validation FDE after the epoch"),
    Column(LR, pl.Float64, "", "learning rate"),
)

# ----------------------------------------------------------------------------------------------------
# predictions (contract of `xtrack predict`).
STEP = "step"
X_LOCAL_M = "x_local_m"
Y_LOCAL_M = "y_local_m"
MODEL = "model"
MODE = "mode"
MODE_PROB = "mode_prob"
#: Every window has K modes (K per model; 1 for single-mode models, which write mode 0 with probability 1),
#: numbered by probability: mode 0 is the most likely, so a reader that keeps mode 0 reads the point forecast.
PREDICTIONS: tuple[Column, ...] = (
    *_KEY_COLUMNS,
    Column(MODE, pl.Int64, "", "mode 0..K-1 of the window, most likely first"),
    Column(MODE_PROB, pl.Float64, "", "probability of the mode (sums to 1 over a window's modes)"),
    Column(STEP, pl.Int64, "", "future step 1..T_f"),
    Column(FRAME, pl.Int64, "", "source frame of that future step"),
    Column(T_S, pl.Float64, "s", "seconds after t0"),
    Column(X_M, pl.Float64, "m", "predicted centre x, source frame"),
    Column(Y_M, pl.Float64, "m", "predicted centre y, source frame"),
    Column(X_LOCAL_M, pl.Float64, "m", "predicted centre x, local frame"),
    Column(Y_LOCAL_M, pl.Float64, "m", "predicted centre y, local frame"),
    Column(MODEL, pl.String, "", "model name (run name or baseline)"),
)
HEADING_LOCAL_RAD = "heading_local_rad"
SCALE_X_LOCAL_M = "scale_x_local_m"
SCALE_Y_LOCAL_M = "scale_y_local_m"
MODE_MANEUVER = "mode_maneuver"
MODE_BRAKING = "mode_braking"
#: optional prediction columns: models that output controls write them (X-TRACK, physics baselines; local
#: sign convention); models whose positions are the kinematic layer's rollout of those controls (X-TRACK)
#: also write the rollout state at each step; multi-modal models write the Laplace scale of each mode's
#: position and, for maneuver-conditioned modes, the mode's maneuver
PREDICTIONS_OPTIONAL: tuple[Column, ...] = (
    Column(A_LON_MPS2, pl.Float64, "m/s^2", "predicted longitudinal acceleration over the step", True),
    Column(YAW_RATE_RPS, pl.Float64, "rad/s", "predicted yaw rate over the step, local frame sign", True),
    Column(SPEED_MPS, pl.Float64, "m/s", "speed of the kinematic rollout at the end of the step", True),
    Column(HEADING_LOCAL_RAD, pl.Float64, "rad", "heading of the kinematic rollout at the end of the step, "
           "local frame (from local x towards local y, unwrapped from the t0 heading)", True),
    Column(SCALE_X_LOCAL_M, pl.Float64, "m", "Laplace scale of the predicted local x (the mode's density of the "
           "truth is exp(-|x - x_local_m| / b) / 2b per axis)", True),
    Column(SCALE_Y_LOCAL_M, pl.Float64, "m", "Laplace scale of the predicted local y", True),
    Column(MODE_MANEUVER, pl.String, "", "lateral maneuver the mode is conditioned on (one of MANEUVERS)", True),
    Column(MODE_BRAKING, pl.Boolean, "", f"the mode is conditioned on braking (mean future speed < {BRAKE_RATIO} x "
           "speed at t0)", True),
)

# ----------------------------------------------------------------------------------------------------
# attention (sidecar of a predictions file, `<predictions without .parquet>.attention.parquet`, written by
# `xtrack predict` for models that return graph attention). Rows sorted like the windows, then layer, head, slot.
LAYER = "layer"
HEAD = "head"
SLOT = "slot"
WEIGHT = "weight"
ATTENTION: tuple[Column, ...] = (
    *_KEY_COLUMNS,
    Column(MODEL, pl.String, "", "model name, as in the predictions file"),
    Column(LAYER, pl.Int64, "", "attention layer, 1-based (GAT layer; MHA-LSTM has one)"),
    Column(HEAD, pl.Int64, "", "attention head, 0-based"),
    Column(SLOT, pl.Int64, "", "slot 0..N_SLOTS-1 (0 = the target's self loop, then NEIGHBOUR_COLUMNS order)"),
    Column(SLOT_TRACK_ID, pl.Int64, "", "track id in the slot (windows' slot_track_id; -1 = none or ghost)"),
    Column(WEIGHT, pl.Float64, "", "attention of the target on the slot; sums to 1 over the valid slots of "
           "each (window, layer, head), 0 for invalid slots"),
)


def names(cols: tuple[Column, ...]) -> list[str]:
    return [c.name for c in cols]


def required_names(cols: tuple[Column, ...]) -> list[str]:
    """Names of the columns a file must have (every one but the ``optional`` ones)."""
    return [c.name for c in cols if not c.optional]


def polars_schema(cols: tuple[Column, ...]) -> dict[str, Any]:
    return {c.name: c.dtype for c in cols}


def conform(df: pl.DataFrame, cols: tuple[Column, ...], extra: bool = False) -> pl.DataFrame:
    """Cast ``df`` to the columns ``cols`` in their order (extra columns kept at the end when ``extra``).
    An ``optional`` column missing from ``df`` is added as nulls; any other missing column is an error."""
    have = set(df.columns)
    out = df.select([pl.col(c.name).cast(c.dtype) if c.name in have or not c.optional
                     else pl.lit(None, dtype=c.dtype).alias(c.name) for c in cols])
    if extra:
        rest = [c for c in df.columns if c not in set(names(cols))]
        out = pl.concat([out, df.select(rest)], how="horizontal") if rest else out
    return out


# ----------------------------------------------------------------------------------------------------
# Per-recording metadata that travels with tracks/derived artifacts.
@dataclass
class RecordingMeta:
    """What a reader must know about a recording besides its rows.

    lane_geometry: JSON-able dict. Always has ``polylines``: a list of polylines ``[[x, y], ...]`` in the
    source frame (lane markings / lanelet bounds / SUMO lane edges) for drawing. Sources add their own keys
    (highD: ``upper_markings``/``lower_markings``; CommonRoad: ``lanelets``).
    split_group: key of the leak-free split group when the source defines one (CommonRoad map index);
    None means "split this recording by time segments".
    attributes: JSON-able dict of what the source says about the recording beyond geometry (highD from
    ``xtrack simulate``: ``{"simulation": <NN_simulation.json>}``, the parameters that made it). Artifacts
    written before it existed read back with ``{}``.
    """

    recording_id: str
    frame_rate_hz: float
    y_axis_up: bool
    source_format: str
    lane_geometry: dict = field(default_factory=lambda: {"polylines": []})
    split_group: str | None = None
    source_path: str = ""
    attributes: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, d: dict) -> RecordingMeta:
        """The meta of a JSON object; ValueError naming the problem for anything else (crafted metadata)."""
        why = recording_meta_problem(d)
        if why is not None:
            raise ValueError(why)
        return cls(**d)

    def problem(self) -> str | None:
        """What is wrong with this meta (:func:`recording_meta_problem`), None when nothing is."""
        return recording_meta_problem(self.to_json())


#: frame rates (Hz) a recording may have: every source xtrack reads records at 10-30 Hz; outside this range
#: a rate is a typo or a crafted file (1e-300 Hz makes times overflow, 0 divides by zero)
FRAME_RATE_RANGE_HZ = (1.0, 1000.0)


def frame_rate_problem(rate) -> str | None:
    """Why ``rate`` is not a usable frame rate (a finite number in :data:`FRAME_RATE_RANGE_HZ`), or None."""
    lo, hi = FRAME_RATE_RANGE_HZ
    if isinstance(rate, bool) or not isinstance(rate, (int, float)):
        return f"frame rate {rate!r} is not a number"
    if not (math.isfinite(rate) and lo <= rate <= hi):
        return f"frame rate {rate:g} Hz is outside {lo:g}..{hi:g} Hz"
    return None


def recording_meta_problem(d) -> str | None:
    """Why ``d`` is not the JSON of a :class:`RecordingMeta` (keys, types, a usable frame rate), or None."""
    if not isinstance(d, dict):
        return "recording metadata is not a JSON object"
    known = {f.name for f in fields(RecordingMeta)}
    extra = sorted(set(d) - known, key=str)
    if extra:
        return f"recording metadata has an unknown key {extra[0]!r}"
    for f in fields(RecordingMeta):  # the fields without a default are required
        if f.name not in d and f.default is MISSING and f.default_factory is MISSING:
            return f"recording metadata lacks {f.name!r}"
    for k, hint in get_type_hints(RecordingMeta).items():  # frame_rate_problem checks the rate's type
        types = get_args(hint) or (hint,)
        if k in d and k != "frame_rate_hz" and not isinstance(d[k], types):
            return f"recording metadata {k!r} is {type(d[k]).__name__}, expected {types[0].__name__}"
    if not d["recording_id"]:
        return "recording metadata has an empty recording_id"
    why = frame_rate_problem(d["frame_rate_hz"])
    return None if why is None else f"recording {d['recording_id']!r}: {why}"
