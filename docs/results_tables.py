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

from xtrack.pipeline.report import md_table, read_report

ORDER = (
    "x-track", "x-traj", "x-track-lstm-lstm", "x-track-lstm-slstm", "x-track-slstm-slstm", "x-track-rel",
    "x-track-ctx", "scratch-x-track-ctx", "x-track-ctx+mirror", "x-track-ctx-noint", "x-track-ctx-slstm", "x-track-ctx-gat",
    "x-track-ctx-mm", "x-track-ctx-man", "pretrained",
    "cs-lstm", "cs-lstm-cv", "two-channel", "two-channel-cv", "mha-lstm", "mha-lstm-cv",
    "stdan", "stdan-cv", "stdan-man", "wsip", "wsip-cv",
    "cv", "ca", "ctra",
)


def _models(path: str) -> dict[str, dict]:
    """Models of a report by name; of runs trained with several seeds (``NAME@seedS``) seed 0 is shown
    under ``NAME`` (the spread over seeds is metrics.md's Table F and docs/compare_runs.py's)."""
    rows = read_report(path)["models"]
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


def _table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    """Print one markdown table: its heading, a "Model" column, then ``columns``; a row per model."""
    print(f"\n### {title}\n")
    print(md_table(["Model", *columns], rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", required=True)
    ap.add_argument("--real", required=True)
    a = ap.parse_args()
    sets = {"simulated highway": _models(a.sim), "US-101": _models(a.real)}
    names = [n for n in ORDER if any(n in s for s in sets.values())]
    names += sorted({n for s in sets.values() for n in s} - set(names))

    def ratios(n: str) -> list[str]:
        out = []
        for s in sets.values():
            for m in ("ade", "fde"):
                v, ref = s.get(n, {}).get(m), s.get("cv", {}).get(m)
                out.append("-" if v is None or not ref else f"{v / ref:.3f}")
        return out

    _table("Table 0: ADE / FDE as a ratio to constant velocity's (same windows)",
           ["sim ADE / CV", "sim FDE / CV", "US-101 ADE / CV", "US-101 FDE / CV"],
           [[n, *ratios(n)] for n in names])
    _table("Table I: ADE / FDE (m), 5 s horizon", ["sim ADE", "sim FDE", "US-101 ADE", "US-101 FDE"],
           [[n, *(_f(s.get(n, {}).get(m)) for s in sets.values() for m in ("ade", "fde"))] for n in names])
    for k, s in sets.items():
        _table(f"Table II: RMSE (m) by prediction horizon - {k}", [f"{h} s" for h in range(1, 6)],
               [[n, *(_f(s.get(n, {}).get("rmse", {}).get(f"{h}s")) for h in range(1, 6))] for n in names])
    feas = ("infeasible_share", "within_infeasible_share", "junction_infeasible_share")
    _table("Table III: infeasible predictions (share; within the trajectory / at the junction with t0)",
           ["sim infeasible", "sim within", "sim junction", "US-101 infeasible", "US-101 within",
            "US-101 junction"],
           [[n, *(_f(s.get(n, {}).get("feasibility", {}).get(c), 2) for s in sets.values() for c in feas)]
            for n in names])

    def intervals(m: dict) -> list[str]:
        iv, vs = m.get("intervals", {}), m.get("vs_cv", {})
        cells = [f"{_f(m['ade'])} {_ci(iv.get('ade'))}", f"{_f(m['fde'])} {_ci(iv.get('fde'))}"]
        for metric in ("ade", "fde"):
            d = vs.get(metric)
            cells.append("-" if d is None else f"{d['diff']:+.3f} {_ci(d['ci'])}")
        return cells

    for k, s in sets.items():
        _table(f"Table IV: 95 % bootstrap intervals and paired differences to CV - {k}",
               ["ADE [95 % CI]", "FDE [95 % CI]", "ADE - CV [95 % CI]", "FDE - CV [95 % CI]"],
               [[n, *intervals(s[n])] for n in names if n in s])

    att = {n: [s.get(n, {}).get("attention") or {} for s in sets.values()] for n in names}
    _table("Table V: attention, normalised entropy over the valid neighbour slots (1 = uniform)",
           ["sim layer 1", "sim layer 2", "US-101 layer 1", "US-101 layer 2"],
           [[n, *(_f(a.get(f"entropy_layer{i}"), 2) for a in att[n] for i in (1, 2))] for n in names if any(att[n])])

    mm = ("min_ade", "min_fde", "miss_rate", "nll", "maneuver_brier", "maneuver_brier_climatology")
    for k, s in sets.items():
        rows = [[n, f"{s[n]['modes']:.0f}", *(_f(s[n].get(c)) for c in mm)]
                for n in names if (s.get(n, {}).get("modes") or 1) > 1]
        if rows:
            _table(f"Table VI: multi-modal - {k} (mode 0 = the most likely one is scored in the tables above)",
                   ["K", "minADE_K", "minFDE_K", "miss rate (2 m)", "NLL (nats/pos.)", "Brier",
                    "Brier (class freq.)"], rows)

if __name__ == "__main__":
    main()
