"""Traffic regime of derived data sets side by side: speed distribution and balance candidates per class.

For each ``--set NAME DERIVED SCENARIOS`` (``xtrack derive`` output and the ``xtrack balance`` output made
from it) prints one line per figure::

    NAME rows: N                      (derived rows with a speed)
    NAME speed_median_mps: N          (over every frame of every track)
    NAME speed_p10_mps / speed_p90_mps: N
    NAME share_below_10_mps / share_below_5_mps / share_below_2_mps: N
    NAME recording_median_speed_p10/p50/p90_mps: N   (spread of the per-recording median speed)
    NAME candidates_<class>: N        (balance candidates before down-sampling, all splits)
    NAME anchor_speed_median_mps_<class>: N          (speed at the candidates' t0)
    NAME share_in_<REF>_p10_p90: N    (share of this set's frames inside the first set's p10-p90 speed band)

Usage: python bench/corpus_regime.py --set us101 us/derived.parquet us/scenarios.parquet \\
           --set corpus corpus/derived.parquet corpus/scenarios.parquet
"""

from __future__ import annotations

import argparse

import polars as pl

from xtrack.pipeline.io import read_meta, read_parquet
from xtrack.pipeline.schema import FRAME, MANEUVER, MANEUVERS, RECORDING_ID, SPEED_MPS, TRACK_ID


def stats(derived: str, scenarios: str) -> tuple[dict[str, float], pl.Series]:
    d, _ = read_parquet(derived)
    d = d.select(RECORDING_ID, TRACK_ID, FRAME, SPEED_MPS).drop_nulls(SPEED_MPS)
    s = d[SPEED_MPS]
    out: dict[str, float] = {
        "rows": d.height,
        "speed_median_mps": s.median(),
        "speed_p10_mps": s.quantile(0.1),
        "speed_p90_mps": s.quantile(0.9),
        "share_below_10_mps": (s < 10).mean(),
        "share_below_5_mps": (s < 5).mean(),
        "share_below_2_mps": (s < 2).mean(),
    }
    per_rec = d.group_by(RECORDING_ID).agg(pl.col(SPEED_MPS).median())[SPEED_MPS]
    for q in (0.1, 0.5, 0.9):
        out[f"recording_median_speed_p{round(q * 100)}_mps"] = per_rec.quantile(q)
    cand = read_meta(scenarios)["candidates"]
    sc, _ = read_parquet(scenarios)
    at_t0 = sc.join(d, left_on=[RECORDING_ID, TRACK_ID, "t0_frame"], right_on=[RECORDING_ID, TRACK_ID, FRAME])
    for m in MANEUVERS:
        out[f"candidates_{m}"] = sum(split.get(m, 0) for split in cand.values())
        out[f"anchor_speed_median_mps_{m}"] = at_t0.filter(pl.col(MANEUVER) == m)[SPEED_MPS].median()
    return out, s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--set", nargs=3, action="append", required=True, metavar=("NAME", "DERIVED", "SCENARIOS")
    )
    a = ap.parse_args()
    ref_name, ref_band = None, None
    for name, derived, scenarios in a.set:
        out, s = stats(derived, scenarios)
        if ref_band is None:
            ref_name, ref_band = name, (out["speed_p10_mps"], out["speed_p90_mps"])
        out[f"share_in_{ref_name}_p10_p90"] = s.is_between(*ref_band).mean()
        for k, v in out.items():
            print(f"{name} {k}: {v:.3f}" if isinstance(v, float) else f"{name} {k}: {v}")


if __name__ == "__main__":
    main()
