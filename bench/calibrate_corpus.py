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

from xtrack.pipeline import regime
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
_candidate(derived_spec(V1, "probe-lat", fixed=(("lc_accel_lat_mps2", 0.5), ("max_speed_lat_scale", 1.5))))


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
            "speed_median": regime.summary(s, "speed_mps")["median"],
            "thw_median": regime.summary(s, "thw_s")["median"],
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
