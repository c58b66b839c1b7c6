"""The simulation config: one frozen dataclass that determines a recording, and the vehicle-type table.

Every default reproduces the original ``xtrack simulate`` recording (a straight 2x3-lane highway, free flow),
so ``xtrack simulate --minutes 1 --seed 3`` writes the same bytes as before ramps and driver parameters
became settings. The varied corpus (:mod:`xtrack.pipeline.sim.corpus`) draws the other values per seed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from xtrack.pipeline.errors import InputError


@dataclass(frozen=True)
class VType:
    """One SUMO vehicle type of the demand mix; ``share`` within its class, lengths/widths in m, speeds m/s.

    ``speed_factor_mean``: mean of the desired speed / speed limit ratio; accel and decel are scaled by
    ``SimConfig.accel_scale`` / ``decel_scale`` per recording.
    """

    id: str
    highd_class: str  # "Car" | "Truck"
    share: float
    length_m: float
    width_m: float
    max_speed_mps: float
    speed_factor_mean: float
    accel_mps2: float
    decel_mps2: float
    max_speed_lat_mps: float


#: Three car sizes (85 % of vehicles by default) and two truck sizes. Cars spread around the speed limit;
#: trucks are capped at 90 km/h, so faster cars overtake (left changes) and return right (lcKeepRight).
VTYPES: tuple[VType, ...] = (
    VType("car_small", "Car", 0.30 / 0.85, 4.2, 1.80, 55.0, 0.95, 2.6, 4.5, 1.0),
    VType("car_mid", "Car", 0.35 / 0.85, 4.7, 1.90, 60.0, 1.0, 2.8, 4.5, 1.0),
    VType("car_large", "Car", 0.20 / 0.85, 5.1, 2.00, 60.0, 1.05, 2.8, 4.5, 1.0),
    VType("truck_rigid", "Truck", 0.05 / 0.15, 10.0, 2.50, 25.0, 1.0, 1.2, 4.0, 0.6),
    VType("truck_semi", "Truck", 0.10 / 0.15, 16.5, 2.55, 25.0, 1.0, 1.0, 4.0, 0.6),
)
#: speedFactor distribution bounds (normc clipping) and the trucks' fixed spread
CAR_SPEED_FACTOR_BOUNDS = (0.6, 1.5)
TRUCK_SPEED_FACTOR_BOUNDS = (0.8, 1.2)
TRUCK_SPEED_FACTOR_DEV = 0.05
#: trucks' lane-change eagerness relative to the cars' ``lc_speed_gain`` / ``lc_keep_right``
TRUCK_SPEED_GAIN_RATIO = 2.0 / 3.0
TRUCK_KEEP_RIGHT_RATIO = 2.0
#: the on-/off-ramp lanes' speed limit relative to the main road's
RAMP_SPEED_RATIO = 0.7


@dataclass(frozen=True)
class SimConfig:
    """Everything that determines a simulated recording (same config + SUMO version -> byte-identical CSVs).

    Road (m): ``lanes`` per carriageway, ``road_length_m`` long; the observed section ("drone view") is
    ``[observed_start_m, observed_start_m + observed_length_m]`` along x.
    Demand: ``flow_per_lane_veh_h`` per main lane and carriageway (666/lane ~ 2,000 veh/h per 3-lane
    direction ~ highD's ~1,000 vehicles per 15 min), ``truck_share`` of them trucks.
    Ramps (both carriageways alike, positions along each one's direction of travel): with ``on_ramp`` or
    ``off_ramp`` an auxiliary lane runs right of the main lanes on ``[aux_start_m, aux_start_m +
    aux_length_m]``. ``on_ramp``: a parallel ramp of ``ramp_length_m`` feeds it (``ramp_flow_veh_h``), and
    without an off-ramp it ends there (an acceleration lane: ramp vehicles must merge left). ``off_ramp``:
    it leads into an off-ramp that ``exit_share`` of the main-road vehicles take (a deceleration lane;
    with an on-ramp too, a weaving section).
    Bottleneck: ``drop_lanes`` of the main lanes (the rightmost) end at ``drop_at_m`` along travel, by
    default beyond the observed section, so a demand above the remaining lanes' capacity queues back
    through it (dense, slow, stop-and-go traffic) and drivers on the ending lanes merge left before.
    Drivers (SUMO vType attributes, cars; trucks derived): Krauss ``sigma`` (imperfection 0..1), ``tau_s``
    (desired headway, s), ``min_gap_m``; ``accel_scale`` / ``decel_scale`` multiply :data:`VTYPES`' values;
    ``speed_factor_dev`` the cars' desired-speed spread; SL2015 ``lc_assertive``, ``lc_speed_gain``,
    ``lc_cooperative``, ``lc_keep_right``; ``action_step_s``: SUMO's actionStepLength, how often a driver
    decides (s; a human's reaction time gives the speed swings of real congested traffic; 0 = every
    simulation step). Lateral motion of a lane change (SL2015 sublane model):
    ``max_speed_lat_scale`` multiplies :data:`VTYPES`' maxSpeedLat (m/s), ``lc_accel_lat_mps2`` is
    lcAccelLat (the lateral acceleration, m/s^2: below ~0.7 the lateral speed profile is a bell, not a
    plateau), ``lc_sigma`` lcSigma (lateral driving imperfection, 0 = none).
    Measurement: ``obs_noise_lon_m`` / ``obs_noise_lat_m`` (m, std along / across the road) and
    ``obs_noise_hz`` (corner frequency) of the noise added to the recorded centres, as a video tracker's
    (``convert.observation_noise``); SUMO's own positions are exact.
    """

    minutes: float = 2.0
    seed: int = 0
    lanes: int = 3
    warmup_s: float = 60.0
    road_length_m: float = 1000.0
    observed_start_m: float = 300.0
    observed_length_m: float = 400.0
    lane_width_m: float = 3.5
    median_m: float = 4.5
    top_margin_m: float = 8.0
    speed_limit_mps: float = 130 / 3.6
    flow_per_lane_veh_h: float = 666.0
    lateral_resolution_m: float = 0.8
    max_jump_m: float = 5.0
    recording_id: int = 1
    location_id: int = 0
    frame_rate_hz: int = 25
    truck_share: float = 0.15
    # ramps
    on_ramp: bool = False
    off_ramp: bool = False
    aux_start_m: float = 400.0
    aux_length_m: float = 250.0
    ramp_length_m: float = 250.0
    ramp_flow_veh_h: float = 0.0
    exit_share: float = 0.0
    # downstream bottleneck
    drop_lanes: int = 0
    drop_at_m: float = 850.0
    # drivers
    sigma: float = 0.5
    tau_s: float = 1.2
    min_gap_m: float = 2.0
    accel_scale: float = 1.0
    decel_scale: float = 1.0
    speed_factor_dev: float = 0.12
    lc_assertive: float = 1.0
    lc_speed_gain: float = 1.5
    lc_cooperative: float = 1.0
    lc_keep_right: float = 1.0
    # reaction: drivers decide every action_step_s (0 = every simulation step, SUMO's default; not written)
    action_step_s: float = 0.0
    # lateral dynamics of a lane change (SL2015); the defaults are SUMO's own and are not written
    max_speed_lat_scale: float = 1.0
    lc_accel_lat_mps2: float = 1.0
    lc_sigma: float = 0.0
    # measurement noise of the recorded positions (``convert.observation_noise``; 0 = exact positions)
    obs_noise_lon_m: float = 0.0
    obs_noise_lat_m: float = 0.0
    obs_noise_hz: float = 1.0

    def __post_init__(self) -> None:
        # one type per field (15 and 15.0 are the same config and must write the same NN_simulation.json)
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "float" and isinstance(v, int) and not isinstance(v, bool):
                object.__setattr__(self, f.name, float(v))

    def validate(self) -> None:
        if not (self.minutes > 0 and math.isfinite(self.minutes)):
            raise InputError(None, f"--minutes must be > 0, got {self.minutes}")
        if not 1 <= self.lanes <= 6:
            raise InputError(None, f"--lanes must be 1..6, got {self.lanes}")
        if self.seed < 0:
            raise InputError(None, f"--seed must be >= 0, got {self.seed}")
        if not 1 <= self.recording_id <= 999:
            raise InputError(None, f"recording id must be 1..999, got {self.recording_id}")
        if not 1 <= self.frame_rate_hz <= 100:
            raise InputError(None, f"frame rate must be 1..100 Hz, got {self.frame_rate_hz}")
        if (
            not 0
            <= self.observed_start_m
            < self.observed_start_m + self.observed_length_m
            <= self.road_length_m
        ):
            raise InputError(None, "observed section must lie inside the road")
        if not 0 <= self.truck_share <= 1:
            raise InputError(None, f"truck share must be in [0, 1], got {self.truck_share}")
        if not (0 <= self.sigma <= 1 and self.tau_s > 0 and self.accel_scale > 0 and self.decel_scale > 0):
            raise InputError(None, "sigma must be in [0, 1]; tau, accel and decel scales > 0")
        if self.has_aux:
            ramp0 = self.aux_start_m - (self.ramp_length_m if self.on_ramp else 0.0)
            if not (self.aux_length_m > 0 and 0 < ramp0 and self.aux_end_m < self.road_length_m):
                raise InputError(None, "ramps and the auxiliary lane must lie inside the road")
        if self.drop_lanes:
            after = self.aux_end_m if self.has_aux else 0.0
            if not (0 < self.drop_lanes < self.lanes and after < self.drop_at_m < self.road_length_m):
                raise InputError(
                    None, "a lane drop must leave a lane and lie after the ramps, inside the road"
                )
        if not 0 <= self.action_step_s <= 5:
            raise InputError(None, f"action step must be in [0, 5] s, got {self.action_step_s}")
        if not (self.obs_noise_lon_m >= 0 and self.obs_noise_lat_m >= 0
                and 0 < self.obs_noise_hz < self.frame_rate_hz / 2):
            raise InputError(None, "observation noise must be >= 0 m with a corner frequency in (0, rate / 2) Hz")
        if not 0 <= self.exit_share < 1:
            raise InputError(None, f"exit share must be in [0, 1), got {self.exit_share}")

    @property
    def segmented(self) -> bool:
        """Whether a carriageway is several edges (ramps or a lane drop) rather than one straight edge."""
        return self.has_aux or self.drop_lanes > 0

    @property
    def has_aux(self) -> bool:
        """Whether the carriageways have an auxiliary (acceleration / deceleration / weaving) lane."""
        return self.on_ramp or self.off_ramp

    @property
    def aux_end_m(self) -> float:
        return self.aux_start_m + self.aux_length_m

    @property
    def step_s(self) -> float:
        return 1.0 / self.frame_rate_hz

    @property
    def num_frames(self) -> int:
        return int(round(self.minutes * 60 * self.frame_rate_hz))

    @property
    def end_s(self) -> float:
        return self.warmup_s + self.num_frames * self.step_s

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict, path=None) -> SimConfig:
        """The config of a ``NN_simulation.json``'s ``config``; unknown or mistyped keys -> InputError."""
        known = {f.name: f.type for f in fields(cls)}
        extra = sorted(set(d) - set(known))
        if extra:
            raise InputError(path, f"unknown simulation setting {extra[0]!r}")
        try:
            cfg = cls(**{k: _typed(known[k], v) for k, v in d.items()})
        except (TypeError, ValueError) as e:
            raise InputError(path, f"bad simulation setting: {e}") from None
        return cfg


def _typed(type_name: str, value):
    """JSON value -> the field's type (``int`` fields stay int; ints are accepted for floats)."""
    caster = {"int": int, "float": float, "bool": bool}[type_name]
    if type_name == "bool" and not isinstance(value, bool):
        raise ValueError(f"expected true/false, got {value!r}")
    if type_name == "int" and (isinstance(value, bool) or int(value) != value):
        raise ValueError(f"expected an integer, got {value!r}")
    return caster(value)
