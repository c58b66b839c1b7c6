"""The simulation config: one frozen dataclass that determines a recording, and the vehicle-type table.

Every default reproduces the original ``xtrack simulate`` recording (a straight 2x3-lane highway, free flow),
so ``xtrack simulate --minutes 1 --seed 3`` writes the same bytes as before ramps and driver parameters
became settings. The varied corpus (:mod:`xtrack.pipeline.sim.corpus`) draws the other values per seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from xtrack.model.config_fields import setting
from xtrack.pipeline.errors import SEED_MAX, InputError, check_int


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


#: recorded frames per recording at most (3 hours at 25 Hz; SUMO steps at the frame rate)
MAX_FRAMES = 270_000
#: SUMO's work per recording at most (:attr:`SimConfig.vehicle_steps`): 1e9 is ~100x the densest corpus
#: recording (15 min at 10 Hz, 4 lanes of 2,200 veh/h into a lane drop: ~1e7), minutes to hours of SUMO time
MAX_VEHICLE_STEPS = 1e9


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

    # lo / hi: inclusive bounds of every numeric setting (ints: an integer setting), checked by validate. Beyond
    # them SUMO rejects the value (seed >= 2^31, a negative width) or the run never ends in practice (a warm-up
    # of 1e12 s, 1e9 veh/h). help / option: what `xtrack simulate --help` shows for the settings it takes.
    minutes: float = setting(2.0, "recorded minutes per recording after the warm-up", lo=1e-3, hi=180.0,
                             option="--minutes")
    seed: int = setting(0, "SUMO seed (same seed -> identical files); with --hours the first seed", lo=0,
                        hi=SEED_MAX, option="--seed")
    lanes: int = setting(3, "lanes per carriageway", lo=1, hi=6, option="--lanes")
    warmup_s: float = setting(60.0, lo=0.0, hi=3600.0)
    road_length_m: float = setting(1000.0, lo=50.0, hi=20_000.0)
    observed_start_m: float = setting(300.0, lo=0.0, hi=20_000.0)
    observed_length_m: float = setting(400.0, lo=1.0, hi=20_000.0)
    lane_width_m: float = setting(3.5, lo=2.0, hi=6.0)
    median_m: float = setting(4.5, lo=0.0, hi=100.0)
    top_margin_m: float = setting(8.0, lo=0.0, hi=100.0)
    speed_limit_mps: float = setting(130 / 3.6, lo=1.0, hi=70.0)
    flow_per_lane_veh_h: float = setting(666.0, lo=1.0, hi=4000.0)
    lateral_resolution_m: float = setting(0.8, lo=0.05, hi=6.0)
    max_jump_m: float = setting(5.0, lo=0.1, hi=100.0)
    recording_id: int = setting(1, lo=1, hi=999)
    location_id: int = setting(0, lo=0, hi=2**31 - 1)
    frame_rate_hz: int = setting(25, "recorded frames per second", lo=1, hi=100, option="--frame-rate")
    truck_share: float = setting(0.15, lo=0.0, hi=1.0)
    # ramps
    on_ramp: bool = False
    off_ramp: bool = False
    aux_start_m: float = setting(400.0, lo=0.0, hi=20_000.0)
    aux_length_m: float = setting(250.0, lo=0.0, hi=20_000.0)
    ramp_length_m: float = setting(250.0, lo=0.0, hi=20_000.0)
    ramp_flow_veh_h: float = setting(0.0, lo=0.0, hi=4000.0)
    exit_share: float = setting(0.0, lo=0.0, hi=1.0)
    # downstream bottleneck
    drop_lanes: int = setting(0, lo=0, hi=5)
    drop_at_m: float = setting(850.0, lo=0.0, hi=20_000.0)
    # drivers
    sigma: float = setting(0.5, lo=0.0, hi=1.0)
    tau_s: float = setting(1.2, lo=0.05, hi=10.0)
    min_gap_m: float = setting(2.0, lo=0.0, hi=20.0)
    accel_scale: float = setting(1.0, lo=0.05, hi=10.0)
    decel_scale: float = setting(1.0, lo=0.05, hi=10.0)
    speed_factor_dev: float = setting(0.12, lo=0.0, hi=1.0)
    lc_assertive: float = setting(1.0, lo=0.01, hi=10.0)
    lc_speed_gain: float = setting(1.5, lo=0.0, hi=100.0)
    lc_cooperative: float = setting(1.0, lo=0.0, hi=1.0)
    lc_keep_right: float = setting(1.0, lo=0.0, hi=100.0)
    # reaction: drivers decide every action_step_s (0 = every simulation step, SUMO's default; not written)
    action_step_s: float = setting(0.0, lo=0.0, hi=5.0)
    # lateral dynamics of a lane change (SL2015); the defaults are SUMO's own and are not written
    max_speed_lat_scale: float = setting(1.0, lo=0.05, hi=10.0)
    lc_accel_lat_mps2: float = setting(1.0, lo=0.05, hi=10.0)
    lc_sigma: float = setting(0.0, lo=0.0, hi=1.0)
    # measurement noise of the recorded positions (``convert.observation_noise``; 0 = exact positions)
    obs_noise_lon_m: float = setting(0.0, lo=0.0, hi=5.0)
    obs_noise_lat_m: float = setting(0.0, lo=0.0, hi=5.0)
    obs_noise_hz: float = setting(1.0, lo=0.01, hi=50.0)

    def __post_init__(self) -> None:
        # one type per field (15 and 15.0 are the same config and must write the same NN_simulation.json)
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "float" and isinstance(v, int) and not isinstance(v, bool):
                object.__setattr__(self, f.name, float(v))

    def validate(self, path=None) -> None:
        """InputError (naming the option, or the setting and ``path`` of a ``--config`` file) unless every
        setting is within :data:`BOUNDS` and the layout fits the road. Run before anything is created:
        SUMO is never started with a setting it would reject or one that would make it run for days."""
        for name, (lo, hi) in BOUNDS.items():
            v = getattr(self, name)
            opt = OPTIONS.get(name, name) if path is None else name
            where = opt if path is None else f"{path}: {opt}"
            if isinstance(lo, int) and isinstance(hi, int):
                check_int(v, opt, lo, hi, path)
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise InputError(None, f"{where} must be a number in {lo:g}..{hi:g}, got {v!r}")
        if self.num_frames > MAX_FRAMES:
            raise InputError(path, f"--minutes {self.minutes:g} at --frame-rate {self.frame_rate_hz} is "
                                   f"{self.num_frames} frames; at most {MAX_FRAMES} per recording")
        if self.vehicle_steps > MAX_VEHICLE_STEPS:
            raise InputError(path, f"the settings ask SUMO for about {self.vehicle_steps:.1e} vehicle-steps (demand x "
                                   f"road length / speed limit x simulated time x frame rate); at most "
                                   f"{MAX_VEHICLE_STEPS:.0e} (hours of SUMO time): lower the flows, road_length_m, "
                                   "--minutes, warmup_s or --frame-rate")
        if self.num_frames < 1:
            raise InputError(path, f"--minutes {self.minutes:g} at --frame-rate {self.frame_rate_hz} records no frame")
        if self.lateral_resolution_m > self.lane_width_m:
            raise InputError(path, "lateral_resolution_m must not exceed lane_width_m")
        if (
            not 0
            <= self.observed_start_m
            < self.observed_start_m + self.observed_length_m
            <= self.road_length_m
        ):
            raise InputError(path, "observed section must lie inside the road")
        if self.has_aux:
            ramp0 = self.aux_start_m - (self.ramp_length_m if self.on_ramp else 0.0)
            if not (self.aux_length_m > 0 and 0 < ramp0 and self.aux_end_m < self.road_length_m):
                raise InputError(path, "ramps and the auxiliary lane must lie inside the road")
        if self.drop_lanes:
            after = self.aux_end_m if self.has_aux else 0.0
            if not (0 < self.drop_lanes < self.lanes and after < self.drop_at_m < self.road_length_m):
                raise InputError(
                    path, "a lane drop must leave a lane and lie after the ramps, inside the road"
                )
        if not 0 <= self.action_step_s <= 5:
            raise InputError(None, f"action step must be in [0, 5] s, got {self.action_step_s}")
        if not (self.obs_noise_lon_m >= 0 and self.obs_noise_lat_m >= 0
                and 0 < self.obs_noise_hz < self.frame_rate_hz / 2):
            raise InputError(None, "observation noise must be >= 0 m with a corner frequency in (0, rate / 2) Hz")
        if not 0 <= self.exit_share < 1:
            raise InputError(path, f"exit share must be in [0, 1), got {self.exit_share}")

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
    def vehicle_steps(self) -> float:
        """Free-flow estimate of SUMO's work: vehicles on the road at a time (the demand of both carriageways
        times the time to drive the road at the speed limit) x simulated steps. Congestion only adds to it."""
        demand_veh_s = (2 * self.lanes * self.flow_per_lane_veh_h + 2 * self.ramp_flow_veh_h) / 3600.0
        on_road = demand_veh_s * self.road_length_m / self.speed_limit_mps
        return on_road * self.end_s * self.frame_rate_hz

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
        typed = {}
        for k, v in d.items():
            try:
                typed[k] = _typed(known[k], v)
            except (TypeError, ValueError, OverflowError):
                raise InputError(path, f"simulation setting {k}: expected {_TYPE_WORDS[known[k]]}, got {v!r}") from None
        try:
            return cls(**typed)
        except (TypeError, ValueError) as e:
            raise InputError(path, f"bad simulation setting: {e}") from None


#: inclusive bounds of every numeric setting (ints: integer settings), as the fields declare them
BOUNDS: dict[str, tuple[float, float]] = {
    f.name: (f.metadata["bounds"].lo, f.metadata["bounds"].hi) for f in fields(SimConfig) if "bounds" in f.metadata}
#: command-line options of the settings ``xtrack simulate`` takes directly (the others come from --config)
OPTIONS: dict[str, str] = {f.name: f.metadata["option"] for f in fields(SimConfig) if "option" in f.metadata}


def check_options(given: dict[str, object], *, config=None, hours: float | None = None, fmt: str = "highd") -> None:
    """InputError unless ``xtrack simulate``'s options go together. ``given``: option name -> value of the
    options set on the command line among --minutes, --seed, --lanes, --frame-rate, --hours, --workers,
    --corpus (None = not set), in that order; ``config``: the --config path or None; ``hours``: --hours.

    --config rebuilds a recording as recorded (no other setting); --hours draws the lanes per seed and
    writes highD only; --workers and --corpus belong to a corpus (--hours)."""
    set_ = [opt for opt, v in given.items() if v is not None]
    if config is not None:
        if set_:
            raise InputError(config, f"--config rebuilds the recording as recorded; drop {set_[0]}")
    elif hours is not None:
        if "--lanes" in set_:
            raise InputError(None, "--lanes is drawn per seed with --hours; drop it")
        if fmt != "highd":
            raise InputError(None, "--hours writes highD recordings only (drop --format)")
    else:
        for opt in ("--workers", "--corpus"):
            if opt in set_:
                raise InputError(None, f"{opt} is an option of a corpus: use it with --hours")


_TYPE_WORDS = {"int": "an integer", "float": "a number", "bool": "true or false"}


def _typed(type_name: str, value):
    """JSON value -> the field's type (``int`` fields stay int; ints are accepted for floats)."""
    caster = {"int": int, "float": float, "bool": bool}[type_name]
    if type_name == "bool" and not isinstance(value, bool):
        raise ValueError(f"expected true/false, got {value!r}")
    if type_name == "int" and (isinstance(value, bool) or int(value) != value):
        raise ValueError(f"expected an integer, got {value!r}")
    return caster(value)
