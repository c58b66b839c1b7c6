"""A varied simulated corpus: one recording per seed, parameters drawn per seed from documented ranges.

``xtrack simulate --hours H --workers N --out DIR`` runs ``K = ceil(H * 60 / minutes)`` recordings with seeds
``S0, S0 + 1, ..., S0 + K - 1`` as recording ids ``1..K`` in a process pool (``runner.map_ordered``); each is
a complete highD triple plus ``NN_simulation.json`` (its full :class:`SimConfig`), so one recording can be
rebuilt alone with ``xtrack simulate --config DIR/NN_simulation.json``. File names have two digits (highD's
``NN``) up to 99 recordings and three beyond.

The parameters of recording ``k`` are a deterministic function of its seed (:func:`draw_config`: a numpy
PCG64 generator seeded with it, values drawn in the order of :data:`RANGES` and rounded to the digits
shown in the JSON, then the bottleneck, then the ramp layout). The ranges are there to cover free-flowing highD-like traffic as
well as NGSIM US-101's regime (dense, slow, stop-and-go, merges): congestion needs a bottleneck and demand
above its capacity. Half the recordings have a downstream lane drop (the rightmost lane ends past the
observed section) with a main-road demand of 1,200-2,200 veh/h/lane, so a queue with stop-and-go waves backs
up through the observed section; on-ramp merges (acceleration lane or weaving section, up to 1,400 veh/h
from the ramp) congest some of the others. The README holds the table of
:func:`ranges_markdown` (a test checks that they agree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from xtrack.pipeline import io
from xtrack.pipeline.errors import SEED_MAX, InputError, check_int
from xtrack.pipeline.runner import map_ordered
from xtrack.pipeline.sim.config import SimConfig
from xtrack.pipeline.sim.run import MANIFEST_STAGE, check_out_dir, check_outputs, output_paths, simulate
from xtrack.pipeline.sim.tools import find_sumo

MAX_RECORDINGS = 999


@dataclass(frozen=True)
class Range:
    """A ``SimConfig`` field drawn uniformly from ``[low, high]`` (``step``: drawn on that grid, inclusive;
    ``scale``: the field holds ``value * scale``, e.g. km/h -> m/s), rounded to ``digits`` decimals."""

    field: str
    low: float
    high: float
    unit: str
    note: str
    digits: int = 3
    step: float | None = None
    scale: float = 1.0


#: per-seed draws of the first corpus (``v1``, the one the first shipped model was trained on), in drawing
#: order; values of the ramp fields only matter when the layout has that ramp.
# fmt: off
RANGES_V1: tuple[Range, ...] = (
    Range("lanes", 2, 4, "lanes", "main lanes per carriageway", step=1),
    Range("speed_limit_mps", 80, 130, "km/h", "speed limit (trucks stay capped at 90 km/h)", step=10,
          scale=1 / 3.6, digits=4),
    Range("flow_per_lane_veh_h", 400, 2000, "veh/h/lane",
          "main-road demand per lane and carriageway (without a lane drop)", digits=0),
    Range("truck_share", 0.0, 0.25, "", "share of trucks (10 m rigid, 16.5 m semi)"),
    Range("ramp_flow_veh_h", 200, 1400, "veh/h", "on-ramp demand per carriageway", digits=0),
    Range("exit_share", 0.05, 0.25, "", "share of main-road vehicles leaving at the off-ramp"),
    Range("aux_start_m", 320, 420, "m", "start of the auxiliary lane (observed section: 300-700 m)", digits=0),
    Range("aux_length_m", 150, 260, "m", "acceleration / deceleration / weaving lane length", digits=0),
    Range("drop_at_m", 750, 900, "m", "where a lane drop (if any) ends the rightmost lane", digits=0),
    Range("sigma", 0.2, 0.8, "", "Krauss driver imperfection (random deceleration: stop-and-go)", digits=2),
    Range("tau_s", 0.8, 1.6, "s", "desired time headway", digits=2),
    Range("min_gap_m", 1.5, 3.0, "m", "standstill gap", digits=2),
    Range("accel_scale", 0.8, 1.2, "", "x each type's acceleration (cars 2.6-2.8, trucks 1.0-1.2 m/s^2)",
          digits=2),
    Range("decel_scale", 0.8, 1.2, "", "x each type's comfortable deceleration (4.0-4.5 m/s^2)", digits=2),
    Range("speed_factor_dev", 0.05, 0.20, "", "cars' desired-speed spread (std of speed / limit)", digits=2),
    Range("lc_assertive", 0.7, 2.0, "", "SL2015 lcAssertive: accepts smaller gaps when > 1", digits=2),
    Range("lc_speed_gain", 0.5, 3.0, "", "SL2015 lcSpeedGain (cars; trucks 2/3 of it): overtaking eagerness",
          digits=2),
    Range("lc_cooperative", 0.3, 1.0, "", "SL2015 lcCooperative: makes room for merging vehicles", digits=2),
    Range("lc_keep_right", 0.3, 2.0, "", "SL2015 lcKeepRight (cars; trucks 2x): returns right", digits=2),
)
# fmt: on
#: share of recordings with a downstream bottleneck (the rightmost main lane ends at ``drop_at_m``, past
#: the observed section) and their main-road demand, veh/h/lane: mostly above what the remaining lanes
#: carry (Krauss lane capacity ~ 3600 / (tau + (length + minGap) / speed) veh/h: ~2,000-3,500 at the drawn
#: tau), so a queue backs up through the observed section (the README's 5-hour corpus: 6 of its 9
#: lane-drop recordings have a median speed below 10 m/s)
BOTTLENECK_SHARE_V1 = 0.5
BOTTLENECK_FLOW_V1 = (1200.0, 2200.0)
#: ramp layouts (``on_ramp``, ``off_ramp``) and their probabilities; both ramps = a weaving section
LAYOUTS_V1: tuple[tuple[str, bool, bool, float], ...] = (
    ("straight", False, False, 0.20),
    ("on-ramp", True, False, 0.30),
    ("off-ramp", False, True, 0.15),
    ("weaving", True, True, 0.35),
)


@dataclass(frozen=True)
class CorpusSpec:
    """The distribution a corpus's recordings are drawn from: ``ranges`` (drawn in this order), the share
    of recordings with a downstream lane drop and their demand (veh/h/lane), the ramp layouts
    (name, on_ramp, off_ramp, probability; ``location_id`` = index), and ``fixed``: SimConfig fields every
    recording takes, as (field, value) pairs."""

    name: str
    ranges: tuple[Range, ...]
    bottleneck_share: float
    bottleneck_flow: tuple[float, float]
    layouts: tuple[tuple[str, bool, bool, float], ...]
    fixed: tuple[tuple[str, float], ...] = ()
    doc: str = ""


#: the first corpus's draws (README "A varied simulated corpus" until issue 28; the v1 shipped model)
V1 = CorpusSpec("v1", RANGES_V1, BOTTLENECK_SHARE_V1, BOTTLENECK_FLOW_V1, LAYOUTS_V1,
                doc="free flow to stop-and-go on 2-4 lanes (the first shipped model's corpus)")

#: the draws calibrated on the shared US-101 scenes' traffic statistics (``pipeline.regime``; the steps and
#: their reasons: ``bench/calibrate_corpus.py``, candidate c3; the distances: docs/benchmarks.md): dense,
#: mostly moving traffic on 3-5 lanes with merges and weaving, drivers with a reaction time, lane changes
#: as fast as US-101's, US-101's narrower lanes, and the position noise of measured trajectories.
# fmt: off
RANGES_V2: tuple[Range, ...] = (
    Range("lanes", 3, 5, "lanes", "main lanes per carriageway", step=1),
    Range("speed_limit_mps", 50, 80, "km/h", "speed limit (trucks stay capped at 90 km/h)", step=10,
          scale=1 / 3.6, digits=4),
    Range("flow_per_lane_veh_h", 800, 1600, "veh/h/lane",
          "main-road demand per lane and carriageway (without a lane drop)", digits=0),
    Range("truck_share", 0.0, 0.06, "", "share of trucks (10 m rigid, 16.5 m semi)"),
    Range("ramp_flow_veh_h", 200, 800, "veh/h", "on-ramp demand per carriageway", digits=0),
    Range("exit_share", 0.05, 0.15, "", "share of main-road vehicles leaving at the off-ramp"),
    Range("aux_start_m", 320, 420, "m", "start of the auxiliary lane (observed section: 300-700 m)", digits=0),
    Range("aux_length_m", 150, 260, "m", "acceleration / deceleration / weaving lane length", digits=0),
    Range("drop_at_m", 750, 900, "m", "where a lane drop (if any) ends the rightmost lane", digits=0),
    Range("sigma", 0.3, 0.7, "", "Krauss driver imperfection (random deceleration: stop-and-go)", digits=2),
    Range("tau_s", 0.4, 1.2, "s", "desired time headway", digits=2),
    Range("min_gap_m", 1.0, 2.5, "m", "standstill gap", digits=2),
    Range("accel_scale", 0.8, 1.3, "", "x each type's acceleration (cars 2.6-2.8, trucks 1.0-1.2 m/s^2)",
          digits=2),
    Range("decel_scale", 0.8, 1.3, "", "x each type's comfortable deceleration (4.0-4.5 m/s^2)", digits=2),
    Range("speed_factor_dev", 0.05, 0.20, "", "cars' desired-speed spread (std of speed / limit)", digits=2),
    Range("lc_assertive", 0.7, 2.0, "", "SL2015 lcAssertive: accepts smaller gaps when > 1", digits=2),
    Range("lc_speed_gain", 1.0, 3.0, "", "SL2015 lcSpeedGain (cars; trucks 2/3 of it): overtaking eagerness",
          digits=2),
    Range("lc_cooperative", 0.3, 1.0, "", "SL2015 lcCooperative: makes room for merging vehicles", digits=2),
    Range("lc_keep_right", 0.1, 1.0, "", "SL2015 lcKeepRight (cars; trucks 2x): returns right", digits=2),
    Range("lane_width_m", 3.3, 3.5, "m", "lane width", digits=2),
    Range("max_speed_lat_scale", 1.0, 1.7, "", "x each type's maxSpeedLat (cars 1.0, trucks 0.6 m/s)", digits=2),
    Range("lc_accel_lat_mps2", 0.5, 1.3, "m/s^2", "SL2015 lcAccelLat: lateral acceleration of a lane change",
          digits=2),
    Range("obs_noise_lon_m", 0.08, 0.2, "m", "position measurement noise along the road (std)", digits=3),
    Range("obs_noise_lat_m", 0.01, 0.03, "m", "position measurement noise across the road (std)", digits=3),
    Range("obs_noise_hz", 0.7, 1.0, "Hz", "corner frequency of the measurement noise", digits=2),
    Range("action_step_s", 0.3, 1.0, "s", "SUMO actionStepLength: how often a driver decides (reaction)", digits=1),
)
# fmt: on
LAYOUTS_V2: tuple[tuple[str, bool, bool, float], ...] = (
    ("straight", False, False, 0.15),
    ("on-ramp", True, False, 0.25),
    ("off-ramp", False, True, 0.15),
    ("weaving", True, True, 0.45),
)
V2 = CorpusSpec("v2", RANGES_V2, 0.3, (1000.0, 1600.0), LAYOUTS_V2,
                doc="calibrated on the shared US-101 scenes: dense traffic on 3-5 lanes, measured positions")
SPECS: dict[str, CorpusSpec] = {s.name: s for s in (V1, V2)}
DEFAULT_SPEC = "v1"
#: the default spec's draws (what ``xtrack simulate --hours`` uses without ``--corpus``)
RANGES = SPECS[DEFAULT_SPEC].ranges
BOTTLENECK_SHARE = SPECS[DEFAULT_SPEC].bottleneck_share
BOTTLENECK_FLOW = SPECS[DEFAULT_SPEC].bottleneck_flow
LAYOUTS = SPECS[DEFAULT_SPEC].layouts


@dataclass(frozen=True)
class CorpusConfig:
    """``hours`` of traffic as recordings of ``minutes`` each (15: highD's ~17-minute recordings), seeds
    ``seed``, ``seed + 1``, ... run by ``workers`` processes, recorded at ``frame_rate_hz`` (10 Hz: NGSIM's
    rate, a multiple of the 5 Hz model rate; SUMO runs ~2.7x faster than at highD's 25 Hz in dense
    traffic, docs/benchmarks.md)."""

    hours: float
    minutes: float = 15.0
    seed: int = 0
    workers: int = 1
    frame_rate_hz: int = 10
    spec: str = DEFAULT_SPEC

    @property
    def recordings(self) -> int:
        return max(1, math.ceil(self.hours * 60 / self.minutes - 1e-9))

    @property
    def digits(self) -> int:
        """File-name digits of the recording ids: highD's two, three for more than 99 recordings."""
        return max(2, len(str(self.recordings)))

    def validate(self) -> None:
        if not (self.hours > 0 and math.isfinite(self.hours)):
            raise InputError(None, f"--hours must be > 0, got {self.hours}")
        if not (self.minutes > 0 and math.isfinite(self.minutes)):
            raise InputError(None, f"--minutes must be > 0, got {self.minutes}")
        if self.recordings > MAX_RECORDINGS:
            raise InputError(None, f"--hours {self.hours:g} at --minutes {self.minutes:g} is {self.recordings} "
                             f"recordings; at most {MAX_RECORDINGS} (use longer --minutes)")  # fmt: skip
        check_int(self.seed, "--seed", 0, SEED_MAX - self.recordings + 1)
        check_int(self.workers, "--workers", 1, 1024)
        if self.spec not in SPECS:
            raise InputError(None, f"--corpus must be one of {', '.join(SPECS)}, got {self.spec!r}")

    def configs(self, spec: CorpusSpec | None = None) -> list[SimConfig]:
        """The recordings' configs, recording ids 1..K (drawn from ``spec``, default the named ``self.spec``)."""
        spec = SPECS[self.spec] if spec is None else spec
        return [
            draw_config(self.seed + k, self.minutes, recording_id=k + 1, frame_rate_hz=self.frame_rate_hz,
                        spec=spec)
            for k in range(self.recordings)
        ]


def draw_config(seed: int, minutes: float, recording_id: int = 1, frame_rate_hz: int = 10,
                spec: CorpusSpec | None = None) -> SimConfig:
    """The :class:`SimConfig` of ``seed`` under ``spec`` (default: :data:`DEFAULT_SPEC`): every range
    field drawn, then the bottleneck (``spec.bottleneck_share``), then the layout of ``spec.layouts``
    (``location_id`` = its index); fields of an absent ramp or lane drop keep their defaults."""
    spec = SPECS[DEFAULT_SPEC] if spec is None else spec
    rng = np.random.Generator(np.random.PCG64(seed))
    values: dict[str, float | int] = dict(spec.fixed)
    for r in spec.ranges:
        if r.step is None:
            v = float(rng.uniform(r.low, r.high))
        else:
            v = r.low + r.step * int(rng.integers(0, round((r.high - r.low) / r.step) + 1))
        v = round(v * r.scale, r.digits)
        values[r.field] = int(v) if r.step == 1 else v
    if rng.uniform() < spec.bottleneck_share:
        values["drop_lanes"] = 1
        values["flow_per_lane_veh_h"] = round(float(rng.uniform(*spec.bottleneck_flow)))
    else:
        values["drop_at_m"] = SimConfig.drop_at_m
    probs = np.array([p for *_, p in spec.layouts])
    layout = int(rng.choice(len(spec.layouts), p=probs / probs.sum()))
    _, on, off, _ = spec.layouts[layout]
    base = SimConfig()
    if not on:
        values["ramp_flow_veh_h"] = base.ramp_flow_veh_h
    if not off:
        values["exit_share"] = base.exit_share
    if not (on or off):
        values["aux_start_m"], values["aux_length_m"] = base.aux_start_m, base.aux_length_m
    return replace(base, minutes=minutes, seed=seed, recording_id=recording_id, frame_rate_hz=frame_rate_hz,
                   location_id=layout, on_ramp=on, off_ramp=off, **values)  # fmt: skip


def ranges_markdown(spec: CorpusSpec | None = None) -> str:
    """The draw table of ``spec`` (default: :data:`DEFAULT_SPEC`) as Markdown (the README shows it)."""
    spec = SPECS[DEFAULT_SPEC] if spec is None else spec
    rows = ["| setting | range | unit | what |", "|---|---|---|---|"]
    for r in spec.ranges:
        span = f"{r.low:g}-{r.high:g}" + (f" (step {r.step:g})" if r.step not in (None, 1) else "")
        rows.append(f"| `{r.field}` | {span} | {r.unit} | {r.note} |")
    lo, hi = spec.bottleneck_flow
    rows.append(f"| `drop_lanes` | 1 in {spec.bottleneck_share:.0%} of recordings, else 0 | lanes | downstream "
                f"bottleneck; these recordings draw `flow_per_lane_veh_h` from {lo:g}-{hi:g} |")  # fmt: skip
    layouts = ", ".join(f"{name} {p:.0%}" for name, _, _, p in spec.layouts)
    rows.append(f"| layout (`on_ramp`, `off_ramp`) | {layouts} | | `location_id` = index in this list |")
    for f, v in spec.fixed:
        rows.append(f"| `{f}` | {v:g} (every recording) | | |")
    return "\n".join(rows)


def _one(cfg: SimConfig, out_dir: str, digits: int) -> list[str]:
    """Pool job: one recording (module level so the spawn pool can pickle it)."""
    return [str(p) for p in simulate(cfg, out_dir, "highd", digits, manifest=False)]


def simulate_corpus(corpus: CorpusConfig, out_dir: str | Path, spec: CorpusSpec | None = None) -> list[Path]:
    """Write every recording of ``corpus`` to ``out_dir`` (highD + ``NN_simulation.json`` each); returns the paths.
    ``spec``: draw from this spec instead of the registered one ``corpus.spec`` names (calibration
    candidates, ``bench/calibrate_corpus.py``).

    Every output path is checked before the first simulation starts; recordings are written atomically as
    they finish, so an interrupted build leaves complete recordings only (each file appears whole).
    """
    (corpus if spec is None else replace(corpus, spec=DEFAULT_SPEC)).validate()
    find_sumo()
    out_dir = check_out_dir(out_dir)
    configs = corpus.configs(spec)
    for cfg in configs:
        cfg.validate()
        check_outputs(output_paths(cfg, out_dir, "highd", corpus.digits))
    names = [p.name for cfg in configs for p in output_paths(cfg, out_dir, "highd", corpus.digits)]
    jobs = [(cfg, str(out_dir), corpus.digits) for cfg in configs]
    done: list[Path] = []
    with io.manifest_first(out_dir, MANIFEST_STAGE, names):  # (a failure before the first file: as before)
        for paths in map_ordered(_one, jobs, corpus.workers, "simulate", owner=out_dir):
            done += [Path(p) for p in paths]
    return done
