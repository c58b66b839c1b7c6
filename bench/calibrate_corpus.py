"""One candidate draw of the simulated corpus against real traffic: simulate, derive, print the distances.

    python bench/calibrate_corpus.py --ref us/derived.parquet --spec v2 --workdir /tmp/cal/v2 \\
        [--seeds 0 --recordings 8 --minutes 5 --workers 2] [--json v2.json]

simulates ``--recordings`` recordings of ``--minutes`` each with seeds ``--seeds``.. drawn from the corpus
spec ``--spec`` (a registered one, ``xtrack.pipeline.sim.corpus.SPECS``, or a candidate of
:data:`CANDIDATES` below), ingests and derives them (``WORKDIR/corpus``, ``tracks.parquet``,
``derived.parquet``; a stage whose output exists is skipped, so a rerun only reprints), and prints on
stdout the regime table of ``bench/corpus_regime.py`` against ``--ref`` (the shared US-101 scenes' derived
table: calibration uses the shared scenes only) and one line per recording (its drawn layout, lanes,
demand, and its median speed, lane changes per vehicle-km and time headway), to see which part of the
draw is far from the reference.

The calibration that chose the ``v2`` spec is recorded in :data:`CANDIDATES` (each step's spec and why)
and in docs/benchmarks.md (each step's distances): every candidate is rerun by naming it here.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

from xtrack.pipeline import regime, regime_compare
from xtrack.pipeline.sim.corpus import SPECS, V1, CorpusConfig, CorpusSpec, Range, simulate_corpus


def derived_spec(base: CorpusSpec, name: str, ranges: dict[str, tuple] | None = None, add: tuple[Range, ...] = (),
                 **fields) -> CorpusSpec:
    """``base`` with some ranges replaced (field -> (low, high) or a Range), ranges added at the end and
    other CorpusSpec fields replaced."""
    new = []
    for r in base.ranges:
        v = (ranges or {}).get(r.field)
        new.append(r if v is None else v if isinstance(v, Range) else replace(r, low=v[0], high=v[1]))
    return replace(base, name=name, ranges=tuple(new) + tuple(add), **fields)


#: calibration candidates that are not (or not yet) registered specs, by name: see the module docstring
CANDIDATES: dict[str, CorpusSpec] = {}


def _candidate(spec: CorpusSpec) -> None:
    CANDIDATES[spec.name] = spec


# probe of the lane change's lateral dynamics alone: v1's traffic with a bell-shaped lateral speed profile
# (seeds 3-4, 2 x 4 min): peak lateral speed 1.02 [0.85, 1.32] m/s against US-101's 1.42 [0.99, 1.86]; core
# 2.2 [1.8, 3.5] s against 2.1 [1.3, 3.5] s: faster lateral motion is needed, not a softer start
_candidate(derived_spec(V1, "probe-lat", fixed=(("lc_accel_lat_mps2", 0.5), ("max_speed_lat_scale", 1.5))))

# c1, the first full candidate, from v1's gaps (docs/benchmarks.md) and the US-101 scenes' own figures:
# - speed: US-101 is congested but moving (p10-p90 4.4-17.0 m/s, 5.7 % of the time below 2 m/s); v1 spends
#   twice that time at a standstill (queues behind a lane drop) and reaches free-flow speeds US-101 never
#   shows: lower limits (60-100 km/h), fewer lane drops (40 %), a smaller Krauss sigma (fewer stop-and-go
#   waves) and demand near capacity on 3-5 lanes (US-101 has 5 and an auxiliary lane: weaving is the most
#   likely layout);
# - time headway: US-101's p10 is 0.70 s against v1's 1.16 s: tau 0.6-1.4 s, standstill gap 1-2.5 m;
# - a_lon: US-101's derived a_lon swings by +-1-2 m/s^2 within a second (p10-p90 -2.06..1.41 m/s^2 against
#   v1's -0.5..0.7): measurement noise of the positions (observation_noise; added to v1's recordings 02-03
#   after the fact, 0.1 m along the road at 1 Hz gave -1.17..1.25 m/s^2, 0.2 m at 0.7 Hz -1.79..1.85);
# - lane changes: faster lateral motion (maxSpeedLat x 1.2-2.2, lcAccelLat 0.6-1.6 m/s^2), more
#   overtaking eagerness and less keep-right (US-101 changes lanes both ways alike);
# - lane width: US-101's lanelets are 3.32-3.65 m (p10-p90) against v1's 3.5 m everywhere;
# - trucks: 2 % of US-101's vehicles are longer than 8 m.
C1_RANGES = (
    Range("lanes", 3, 5, "lanes", "main lanes per carriageway", step=1),
    Range("speed_limit_mps", 60, 100, "km/h", "speed limit (trucks stay capped at 90 km/h)", step=10,
          scale=1 / 3.6, digits=4),
    Range("flow_per_lane_veh_h", 1000, 2000, "veh/h/lane",
          "main-road demand per lane and carriageway (without a lane drop)", digits=0),
    Range("truck_share", 0.0, 0.06, "", "share of trucks (10 m rigid, 16.5 m semi)"),
    Range("ramp_flow_veh_h", 300, 1200, "veh/h", "on-ramp demand per carriageway", digits=0),
    Range("exit_share", 0.05, 0.2, "", "share of main-road vehicles leaving at the off-ramp"),
    Range("aux_start_m", 320, 420, "m", "start of the auxiliary lane (observed section: 300-700 m)", digits=0),
    Range("aux_length_m", 150, 260, "m", "acceleration / deceleration / weaving lane length", digits=0),
    Range("drop_at_m", 750, 900, "m", "where a lane drop (if any) ends the rightmost lane", digits=0),
    Range("sigma", 0.1, 0.5, "", "Krauss driver imperfection (random deceleration: stop-and-go)", digits=2),
    Range("tau_s", 0.6, 1.4, "s", "desired time headway", digits=2),
    Range("min_gap_m", 1.0, 2.5, "m", "standstill gap", digits=2),
    Range("accel_scale", 0.8, 1.3, "", "x each type's acceleration (cars 2.6-2.8, trucks 1.0-1.2 m/s^2)",
          digits=2),
    Range("decel_scale", 0.8, 1.3, "", "x each type's comfortable deceleration (4.0-4.5 m/s^2)", digits=2),
    Range("speed_factor_dev", 0.05, 0.20, "", "cars' desired-speed spread (std of speed / limit)", digits=2),
    Range("lc_assertive", 0.7, 2.0, "", "SL2015 lcAssertive: accepts smaller gaps when > 1", digits=2),
    Range("lc_speed_gain", 1.0, 4.0, "", "SL2015 lcSpeedGain (cars; trucks 2/3 of it): overtaking eagerness",
          digits=2),
    Range("lc_cooperative", 0.3, 1.0, "", "SL2015 lcCooperative: makes room for merging vehicles", digits=2),
    Range("lc_keep_right", 0.1, 1.0, "", "SL2015 lcKeepRight (cars; trucks 2x): returns right", digits=2),
    Range("lane_width_m", 3.3, 3.7, "m", "lane width", digits=2),
    Range("max_speed_lat_scale", 1.2, 2.2, "", "x each type's maxSpeedLat (cars 1.0, trucks 0.6 m/s)", digits=2),
    Range("lc_accel_lat_mps2", 0.6, 1.6, "m/s^2", "SL2015 lcAccelLat: lateral acceleration of a lane change",
          digits=2),
    Range("obs_noise_lon_m", 0.08, 0.2, "m", "position measurement noise along the road (std)", digits=3),
    Range("obs_noise_lat_m", 0.05, 0.15, "m", "position measurement noise across the road (std)", digits=3),
    Range("obs_noise_hz", 0.7, 1.0, "Hz", "corner frequency of the measurement noise", digits=2),
)
C1_LAYOUTS = (("straight", False, False, 0.15), ("on-ramp", True, False, 0.25), ("off-ramp", False, True, 0.15),
              ("weaving", True, True, 0.45))
_candidate(CorpusSpec("c1", C1_RANGES, 0.4, (1200.0, 2000.0), C1_LAYOUTS))

# c2, from c1's figures (seeds 100-105, 6 x 10 min; docs/benchmarks.md): a_lon, time headway's shape and the
# lateral speed now match; still off:
# - speed (W1 3.7 m/s): 100 km/h recordings flow freely at 22-25 m/s: limits 50-80 km/h, so free flow is
#   at US-101's upper speeds and queues at its lower ones;
# - keep-lane windows are too easy for CV (median FDE 2.1 vs 4.3 m): real drivers in dense traffic swing in
#   speed; SUMO drivers decide every 0.1 s and dawdle little: a reaction time (actionStepLength 0.3-1.0 s)
#   and a larger Krauss sigma (0.3-0.7);
# - lane changes now too quick (core 1.5 vs 2.1 s): maxSpeedLat x 1.0-1.7, lcAccelLat 0.5-1.3 m/s^2;
# - lane width: US-101's lanes are mostly 3.3-3.4 m (deciles 3.27 ... 3.65 m): 3.3-3.55 m;
# - time headway's tails (p10 0.89 vs 0.70 s, p90 3.5 vs 3.1 s): tau 0.5-1.3 s.
C2_CHANGES = {"speed_limit_mps": (50, 80), "sigma": (0.3, 0.7), "tau_s": (0.5, 1.3), "lane_width_m": (3.3, 3.55),
              "max_speed_lat_scale": (1.0, 1.7), "lc_accel_lat_mps2": (0.5, 1.3), "lc_speed_gain": (1.0, 3.0)}
C2_RANGES = tuple(replace(r, low=C2_CHANGES[r.field][0], high=C2_CHANGES[r.field][1]) if r.field in C2_CHANGES
                  else r for r in C1_RANGES) + (
    Range("action_step_s", 0.3, 1.0, "s", "SUMO actionStepLength: how often a driver decides (reaction)", digits=1),)
_candidate(CorpusSpec("c2", C2_RANGES, 0.4, (1200.0, 2000.0), C1_LAYOUTS))

# c3, from c2's figures (seeds 100-105, 6 x 10 min): lane changes (rate, lateral speed, duration), a_lon and
# the time headway's shape now match, but
# - two of the six recordings jammed (median speed 0.5 m/s: 5 lanes x 1,600 veh/h into a weaving section;
#   2.5 m/s: 1,780 veh/h/lane at a lane drop), 17 % of all frames below 0.5 m/s against US-101's 3.3 %; the
#   recordings at 1,200-1,700 veh/h/lane and 50-80 km/h without a jam had US-101's median speeds (11-13
#   m/s): demand 800-1,600 veh/h/lane (1,000-1,600 before a lane drop, in 30 % of the recordings), ramps
#   200-800 veh/h, exits 5-15 %;
# - measurement noise: US-101's yaw rate stays below 0.03 rad/s (median) at every speed and its stopped
#   vehicles are still; c2's lateral noise (5-15 cm) gave 0.5 rad/s at 0.5-2 m/s: the noise now vanishes at
#   a standstill (convert.NOISE_FULL_SPEED_MPS) and is 1-3 cm across the road;
# - lane width: c2's recordings drew 3.45-3.53 m; US-101's deciles are 3.27-3.51 m with a tail to 3.65: 3.3-3.5 m;
# - time headway's low tail (p10 0.96 vs 0.70 s): tau 0.4-1.2 s.
C3_CHANGES = {"flow_per_lane_veh_h": (800, 1600), "ramp_flow_veh_h": (200, 800), "exit_share": (0.05, 0.15),
              "tau_s": (0.4, 1.2), "lane_width_m": (3.3, 3.5), "obs_noise_lat_m": (0.01, 0.03)}
C3_RANGES = tuple(replace(r, low=C3_CHANGES[r.field][0], high=C3_CHANGES[r.field][1]) if r.field in C3_CHANGES
                  else r for r in C2_RANGES)
_candidate(CorpusSpec("c3", C3_RANGES, 0.3, (1000.0, 1600.0), C1_LAYOUTS))


def spec_named(name: str) -> CorpusSpec:
    if name in SPECS:
        return SPECS[name]
    if name in CANDIDATES:
        return CANDIDATES[name]
    raise SystemExit(f"error: --spec: unknown spec {name!r} (registered: {', '.join(SPECS)}; candidates: "
                     f"{', '.join(CANDIDATES) or 'none'})")


def build(spec: CorpusSpec, workdir: Path, seed: int, recordings: int, minutes: float, workers: int) -> Path:
    """Simulate, ingest and derive the candidate corpus in ``workdir``; returns the derived table."""
    from xtrack.pipeline.derive import derive
    from xtrack.pipeline.ingest import ingest

    corpus_dir, tracks, derived = workdir / "corpus", workdir / "tracks.parquet", workdir / "derived.parquet"
    if not derived.exists():
        if not tracks.exists():
            cfg = CorpusConfig(hours=recordings * minutes / 60, minutes=minutes, seed=seed, workers=workers)
            simulate_corpus(cfg, corpus_dir, spec=spec)
            ingest([corpus_dir], "highd", tracks, workers=workers)
        derive(tracks, derived, workers=workers)
    return derived


def per_recording(derived: Path) -> list[dict]:
    """One summary per recording: its drawn config's main fields and its own regime figures."""
    from xtrack.pipeline import io

    meta = io.read_meta(derived)
    rows = []
    for rid, rec in sorted(meta["recordings"].items()):
        s = regime.regime_stats(derived, recordings=[rid])
        cfg = (rec.get("attributes") or {}).get("simulation", {}).get("config", {})
        rows.append({
            "recording": rid, "seed": cfg.get("seed"), "lanes": cfg.get("lanes"),
            "layout": cfg.get("location_id"), "drop": cfg.get("drop_lanes"),
            "flow": cfg.get("flow_per_lane_veh_h"), "limit_kmh": round(cfg.get("speed_limit_mps", math.nan) * 3.6),
            "speed_median": regime_compare.summary(s, "speed_mps")["median"],
            "thw_median": regime_compare.summary(s, "thw_s")["median"],
            "lc_per_km": s.totals["lane_changes_per_km"],
            "frames": s.totals["frames"],
        })
    return rows


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from corpus_regime import report

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", required=True, help="derived table of the real scenes (US-101)")
    ap.add_argument("--spec", required=True)
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--seeds", type=int, default=0, help="first seed")
    ap.add_argument("--recordings", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    spec = spec_named(a.spec)
    derived = build(spec, a.workdir, a.seeds, a.recordings, a.minutes, a.workers)
    out = report([("us101", a.ref), (a.spec, str(derived))], a.workers)
    print(out["table"])
    rows = per_recording(derived)
    print()
    keys = list(rows[0])
    print(" ".join(f"{k:>12}" for k in keys))
    for r in rows:
        print(" ".join(f"{v:>12.3g}" if isinstance(v, float) else f"{v!s:>12}" for v in r.values()))
    if a.json is not None:
        a.json.write_text(json.dumps({**out, "recordings": rows, "spec": a.spec}, indent=1, sort_keys=True,
                                     default=float) + "\n")


if __name__ == "__main__":
    main()
