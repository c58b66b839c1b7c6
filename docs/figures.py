"""Draw the RMSE-vs-horizon figures of the README and docs/results.md from an evaluation report.

    python docs/figures.py REPORT/metrics.json --out docs/img/rmse_vs_horizon.png [--title "US-101 ..."]

writes two PNGs: ``--out`` with the models of the README's results table (``pipeline.palette.FIXED``, each
in its own colour), and ``<out stem>_ablations.png`` with every other model of the report beside the
references x-track, x-track-ctx and cv. Both use evaluate's plotting code (``pipeline.evaluate.plot_rmse``:
legend outside the axes, y-axis fitted to the models shown, outliers marked on the top edge). Models
reported per seed (``NAME@seedS``, ``xtrack crossval --seeds``) are drawn with seed 0, under ``NAME``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from xtrack.pipeline.evaluate import SEED_SEP, plot_rmse
from xtrack.pipeline.palette import FIXED
from xtrack.pipeline.report import read_report

#: drawn beside the ablations, so each can be read against the paper's model, the recommended one and CV
REFERENCES = ("x-track", "x-track-ctx", "cv")


def by_name(report: dict) -> dict:
    """The report with seed 0 of every ``NAME@seedS`` model renamed ``NAME`` and its other seeds dropped."""
    models = []
    for m in report["models"]:
        name, sep, seed = m["model"].partition(SEED_SEP)
        if not sep or seed == "0":
            models.append(dict(m, model=name))
    return dict(report, models=models)


def figures(report_path: Path, out: Path, title: str | None = None) -> dict[Path, dict]:
    """Write the README figure at ``out`` and the ablations figure beside it; returns {png: what was drawn}
    (``plot_rmse``'s summary) for each figure written (none for the ablations when the report has none)."""
    report = by_name(read_report(report_path))
    names = [m["model"] for m in report["models"]]
    main = [m for m in FIXED if m in names]  # the README table's order
    others = sorted(m for m in names if m not in FIXED)
    drawn = {out: plot_rmse(report, out, main, title)}
    if others:
        abl = out.with_name(f"{out.stem}_ablations{out.suffix}")
        sub = f"{title}: ablations" if title else "ablations"
        drawn[abl] = plot_rmse(report, abl, [m for m in REFERENCES if m in names] + others, sub)
    return drawn


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", type=Path, help="metrics.json of `xtrack evaluate` / run / crossval")
    ap.add_argument("--out", type=Path, required=True, help="PNG of the README's models (ablations beside it)")
    ap.add_argument("--title", default=None, help="figure title, e.g. the data set")
    a = ap.parse_args(argv)
    if not a.report.is_file():
        print(f"error: {a.report}: file not found", file=sys.stderr)
        return 2
    for png, d in figures(a.report, a.out, a.title).items():
        print(f"{png}: {len(d['models'])} models" + (f", beyond the axis: {', '.join(d['beyond'])}" if d["beyond"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
