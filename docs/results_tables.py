"""Print docs/results.md's tables (the paper's layout) from the ``report/metrics.json`` of two reports.

    python docs/results_tables.py --sim sim/run/report/metrics.json --real us101/cv-all/report/metrics.json

Table 0: ADE / FDE as a ratio to CV's on the same windows (below 1 = better than constant velocity).
Table I: ADE / FDE (m) at the 5 s horizon, both data sets side by side (the paper's Table I).
Table II: RMSE (m) at 1..5 s, one block per data set (the paper's Table II).
Table III: feasibility (share of infeasible predictions, within the trajectory / at the junction with t0).
Table IV: 95 % bootstrap intervals of ADE / FDE and the paired differences to CV (metrics.md table D).
Table V: attention's normalised entropy over the neighbour slots (1 = uniform), models with attention.
Table VI: multi-modal metrics (K, minADE_K, minFDE_K, miss rate at 2 m, NLL, maneuver Brier score).
Rows follow ``ORDER`` (the paper's presets, ablations, X-TRACK-ctx, the baselines, physics); models missing
from a report print as "-".
"""

from __future__ import annotations

import argparse
import json

ORDER = (
    "x-track", "x-traj", "x-track-lstm-lstm", "x-track-lstm-slstm", "x-track-slstm-slstm", "x-track-rel",
    "x-track-ctx", "sim2real-x-track-ctx", "x-track-ctx+mirror", "x-track-ctx-noint", "x-track-ctx-slstm", "x-track-ctx-gat",
    "x-track-ctx-mm", "x-track-ctx-man", "pretrained",
    "cs-lstm", "cs-lstm-cv", "two-channel", "two-channel-cv", "mha-lstm", "mha-lstm-cv",
    "cv", "ca", "ctra",
)


def _models(path: str) -> dict[str, dict]:
    """Models of a report by name; of runs trained with several seeds (``NAME@seedS``) seed 0 is shown
    under ``NAME`` (the spread over seeds is metrics.md's Table F and docs/compare_runs.py's)."""
    with open(path) as f:
        rows = json.load(f)["models"]
    out = {}
    for m in rows:
        name, _, seed = m["model"].partition("@seed")
        if seed in ("", "0"):
            out[name] = m
    return out


def _f(x, nd: int = 3) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def _ci(ci) -> str:
    return "-" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", required=True)
    ap.add_argument("--real", required=True)
    a = ap.parse_args()
    sets = {"simulated highway": _models(a.sim), "US-101": _models(a.real)}
    names = [n for n in ORDER if any(n in s for s in sets.values())]
    names += sorted({n for s in sets.values() for n in s} - set(names))

    print("### Table 0: ADE / FDE as a ratio to constant velocity's (same windows)\n")
    print("| Model | sim ADE / CV | sim FDE / CV | US-101 ADE / CV | US-101 FDE / CV |")
    print("|---|---|---|---|---|")
    for n in names:
        row = []
        for s in sets.values():
            cv = s.get("cv", {})
            for m in ("ade", "fde"):
                v, ref = s.get(n, {}).get(m), cv.get(m)
                row.append("-" if v is None or not ref else f"{v / ref:.3f}")
        print(f"| {n} | " + " | ".join(row) + " |")

    print("\n### Table I: ADE / FDE (m), 5 s horizon\n")
    print("| Model | sim ADE | sim FDE | US-101 ADE | US-101 FDE |")
    print("|---|---|---|---|---|")
    for n in names:
        row = [_f(sets[k].get(n, {}).get(m)) for k in sets for m in ("ade", "fde")]
        print(f"| {n} | " + " | ".join(row) + " |")

    for k, s in sets.items():
        print(f"\n### Table II: RMSE (m) by prediction horizon - {k}\n")
        print("| Model | 1 s | 2 s | 3 s | 4 s | 5 s |")
        print("|---|---|---|---|---|---|")
        for n in names:
            r = s.get(n, {}).get("rmse", {})
            print(f"| {n} | " + " | ".join(_f(r.get(f"{h}s")) for h in range(1, 6)) + " |")

    print("\n### Table III: infeasible predictions (share; within the trajectory / at the junction with t0)\n")
    print("| Model | sim infeasible | sim within | sim junction | US-101 infeasible | US-101 within | US-101 junction |")
    print("|---|---|---|---|---|---|---|")
    for n in names:
        row = []
        for s in sets.values():
            fe = s.get(n, {}).get("feasibility", {})
            row += [_f(fe.get(c), 2) for c in ("infeasible_share", "within_infeasible_share",
                                                 "junction_infeasible_share")]
        print(f"| {n} | " + " | ".join(row) + " |")

    for k, s in sets.items():
        print(f"\n### Table IV: 95 % bootstrap intervals and paired differences to CV - {k}\n")
        print("| Model | ADE [95 % CI] | FDE [95 % CI] | ADE - CV [95 % CI] | FDE - CV [95 % CI] |")
        print("|---|---|---|---|---|")
        for n in names:
            m = s.get(n)
            if m is None:
                continue
            iv, vs = m.get("intervals", {}), m.get("vs_cv", {})
            cells = [f"{_f(m['ade'])} {_ci(iv.get('ade'))}", f"{_f(m['fde'])} {_ci(iv.get('fde'))}"]
            for metric in ("ade", "fde"):
                d = vs.get(metric)
                cells.append("-" if d is None else f"{d['diff']:+.3f} {_ci(d['ci'])}")
            print(f"| {n} | " + " | ".join(cells) + " |")

    print("\n### Table V: attention, normalised entropy over the valid neighbour slots (1 = uniform)\n")
    print("| Model | sim layer 1 | sim layer 2 | US-101 layer 1 | US-101 layer 2 |")
    print("|---|---|---|---|---|")
    for n in names:
        att = [s.get(n, {}).get("attention") or {} for s in sets.values()]
        if any(att):
            row = [_f(a.get(f"entropy_layer{i}"), 2) for a in att for i in (1, 2)]
            print(f"| {n} | " + " | ".join(row) + " |")

    mm = ("modes", "min_ade", "min_fde", "miss_rate", "nll", "maneuver_brier", "maneuver_brier_climatology")
    for k, s in sets.items():
        rows = [n for n in names if (s.get(n, {}).get("modes") or 1) > 1]
        if not rows:
            continue
        print(f"\n### Table VI: multi-modal - {k} (mode 0 = the most likely one is scored in the tables above)\n")
        print("| Model | K | minADE_K | minFDE_K | miss rate (2 m) | NLL (nats/pos.) | Brier | Brier (class freq.) |")
        print("|---|---|---|---|---|---|---|---|")
        for n in rows:
            m = s[n]
            print(f"| {n} | {m['modes']:.0f} | " + " | ".join(_f(m.get(c)) for c in mm[1:]) + " |")


if __name__ == "__main__":
    main()
