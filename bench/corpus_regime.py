"""Traffic regime of derived data sets side by side, and each set's distance to the first (the reference).

For each ``--set NAME DERIVED`` (``xtrack derive`` output) computes the statistics of
``xtrack.pipeline.regime`` (speed, longitudinal acceleration, time headway, lane-change rate per
vehicle-km, lateral speed and duration of lane changes, lane width, constant velocity's error per window)
and prints, on stdout:

* per set: its totals (recordings, frames, vehicle hours and km, lane changes, candidate windows per
  class) and the speed figures of the README's corpus table (shares below 10 / 5 / 2 m/s, the spread of
  the per-recording median speed, the share of frames inside the reference's p10-p90 speed band);
* one Markdown table: per statistic the reference's median [p10, p90], then each other set's with its
  Wasserstein-1 distance (the statistic's unit) and KS statistic to the reference;
* with ``--json PATH`` the same figures as JSON (what ``bench/calibrate_corpus.py`` compares against).

Usage: python bench/corpus_regime.py --set us101 us/derived.parquet --set corpus corpus/derived.parquet \\
           [--workers 2] [--json regime.json]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from xtrack.pipeline import regime, regime_compare


def speed_figures(sample: regime.RegimeSample, parts_median: list[float], band: tuple[float, float]) -> dict:
    """The README table's speed lines of one set."""
    v, w = sample.values["speed_mps"]
    out = {f"share_below_{k}_mps": float(w[v < k].sum() / w.sum()) for k in (10, 5, 2)}
    out["share_in_reference_p10_p90"] = float(w[(v >= band[0]) & (v <= band[1])].sum() / w.sum())
    for q in (0.1, 0.5, 0.9):
        out[f"recording_median_speed_p{round(q * 100)}_mps"] = float(np.quantile(parts_median, q))
    return out


def recording_medians(derived: str, workers: int) -> list[float]:
    """Median speed of each recording (the spread of regimes across recordings)."""
    import polars as pl

    from xtrack.pipeline.schema import RECORDING_ID, SPEED_MPS

    d = pl.scan_parquet(derived).select(RECORDING_ID, SPEED_MPS).drop_nulls(SPEED_MPS)
    return d.group_by(RECORDING_ID).agg(pl.col(SPEED_MPS).median()).collect()[SPEED_MPS].to_list()


def report(sets: list[tuple[str, str]], workers: int = 1, cfg: regime.RegimeConfig = regime.RegimeConfig()) -> dict:
    """Compute every set's statistics; returns {"sets": {name: {totals, speed, summary}}, "distances":
    {name: {statistic: {w1, ks}}}, "table": markdown} (distances against the first set)."""
    samples = {name: regime.regime_stats(path, cfg, workers) for name, path in sets}
    ref_name = sets[0][0]
    ref = samples[ref_name]
    band = (regime_compare.summary(ref, "speed_mps")["p10"], regime_compare.summary(ref, "speed_mps")["p90"])
    out: dict = {"sets": {}, "distances": {}}
    for name, path in sets:
        s = samples[name]
        out["sets"][name] = {
            "derived": str(path),
            "totals": s.totals,
            "speed": speed_figures(s, recording_medians(path, workers), band),
            "summary": {st: regime_compare.summary(s, st) for st in regime.STAT_NAMES},
        }
        if name != ref_name:
            out["distances"][name] = regime_compare.distances(ref, s)
    out["table"] = regime_compare.markdown_table(ref, {n: samples[n] for n, _ in sets[1:]}, ref_name)
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", nargs=2, action="append", required=True, metavar=("NAME", "DERIVED"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON here")
    a = ap.parse_args()
    out = report([(n, p) for n, p in a.set], a.workers)
    for name, s in out["sets"].items():
        for k, v in {**s["totals"], **s["speed"]}.items():
            print(f"{name} {k}: {_fmt(v)}")
    print()
    print(out["table"])
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
