"""The ``evaluate`` report's figures: RMSE against horizon (``rmse_vs_horizon.png``) and the reliability
diagrams (``reliability.png``), drawn from the report dict ``compute`` returns (``pipeline.evaluate``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: a model whose RMSE at the longest horizon exceeds this multiple of the median model's sets no axis:
#: its points beyond the axis are drawn on its top edge as triangles, their values in the legend
OUTLIER_FACTOR = 2.5


def fitted_top(values: list[list[float]], factor: float = OUTLIER_FACTOR) -> float:
    """Top of a y-axis from 0 that shows ``values`` (one list per series, NaN = none) without letting an
    outlier series flatten the others: the largest value of the series whose last finite value is at most
    ``factor`` x the median of those last values, plus 8 %."""
    last = [next((v for v in reversed(vs) if np.isfinite(v)), np.nan) for vs in values]
    finite = [v for v in last if np.isfinite(v)]
    if not finite:
        return 1.0
    limit = factor * float(np.median(finite))
    kept = [v for vs, e in zip(values, last) if np.isfinite(e) and e <= limit for v in vs if np.isfinite(v)]
    return 1.08 * max(kept) if kept else 1.08 * max(finite)


def plot_rmse(report: dict, path: Path, models: list[str] | None = None, title: str | None = None) -> dict:
    """RMSE against horizon of ``models`` (default every model of the report, in its order), one line each in
    its palette colour (``pipeline.palette``; physics baselines dashed), the legend outside the axes, the
    y-axis fitted to the models (:func:`fitted_top`). Returns what was drawn: {"models", "colors", "ylim",
    "beyond": {model: [(horizon s, RMSE m), ...]}} (for tests and the docs' figure script)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from xtrack.pipeline.catalogue import is_baseline
    from xtrack.pipeline.palette import hex_color, model_colors

    rows = {m["model"]: m for m in report["models"]}
    names = [m for m in (models if models is not None else list(rows)) if m in rows]
    colors = model_colors(names)
    hs = report["horizons_s"]
    series = {n: [np.nan if rows[n]["rmse"].get(f"{h}s") is None else rows[n]["rmse"][f"{h}s"] for h in hs]
              for n in names}
    top = fitted_top(list(series.values()))
    fig, ax = plt.subplots(figsize=(10, 4.8), dpi=100)
    beyond: dict[str, list] = {}
    for n in names:
        ys = np.asarray(series[n], dtype=np.float64)
        out = ys > top
        label = n
        if out.any():
            beyond[n] = [(h, float(y)) for h, y, o in zip(hs, ys, out) if o]
            label += f" ({beyond[n][-1][1]:.1f} m at {beyond[n][-1][0]} s)"
        c = hex_color(colors[n])
        ax.plot(hs, np.minimum(ys, top), ls="--" if is_baseline(n) else "-", color=c, lw=1.6,
                marker="o", markevery=[i for i in range(len(hs)) if not out[i]], ms=4, label=label, clip_on=False)
        if out.any():
            ax.plot(np.asarray(hs)[out], np.full(int(out.sum()), top), ls="none", marker="^", ms=8, color=c,
                    clip_on=False)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("RMSE (m)")
    ax.set_xticks(hs)
    ax.set_xlim(hs[0] - 0.1, hs[-1] + 0.1)
    ax.set_ylim(0, top)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    handles, labels = ax.get_legend_handles_labels()
    notes = [(Line2D([], [], color="0.4", ls="--"), "dashed: physics baselines (no learning)")]
    if beyond:
        notes.append((Line2D([], [], color="0.4", ls="none", marker="^"), "beyond the axis (last value in brackets)"))
    ax.legend(handles + [h for h, _ in notes], labels + [t for _, t in notes], fontsize=8, loc="upper left",
              bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, frameon=False)
    fig.tight_layout()
    fig.savefig(path, format="png", metadata={"Software": None})  # path may be a .tmp name
    plt.close(fig)
    return {"models": names, "colors": colors, "ylim": (0.0, top), "beyond": beyond}


#: (reliability entry, panel title) of the reliability diagrams
RELIABILITY_PANELS = (("maneuver", "lateral maneuver probability\n(every window and class, one vs rest)"),
                      ("modes", "mode probability\n(event: the mode has the smallest ADE)"))


def plot_reliability(report: dict, path: Path) -> bool:
    """Reliability diagrams (predicted probability vs observed frequency per bin, marker area ~ windows in
    the bin, ECE in the legend) of every model that gives probabilities; False (nothing written) if none."""
    ms = [m for m in report["models"] if m.get("reliability")]
    if not ms:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from xtrack.pipeline.palette import hex_color, model_colors

    fig, axes = plt.subplots(1, len(RELIABILITY_PANELS), figsize=(10, 4.5), dpi=100)
    colors = [hex_color(c) for c in model_colors(m["model"] for m in ms).values()]  # the models' own colours
    for ax, (key, title) in zip(axes, RELIABILITY_PANELS):
        ax.plot([0, 1], [0, 1], color="0.6", ls=":", lw=1)
        for i, m in enumerate(ms):
            r = m["reliability"].get(key)
            if not r:
                continue
            pts = [(p, o, n) for p, o, n in zip(r["predicted"], r["observed"], r["n"]) if p is not None]
            p, o, n = (np.asarray(v, dtype=np.float64) for v in zip(*pts))
            ece = "-" if r["ece"] is None else f"{r['ece']:.3f}"
            ax.plot(p, o, color=colors[i], lw=1, label=f"{m['model']} (ECE {ece})")
            ax.scatter(p, o, s=8 + 200 * n / n.sum(), color=colors[i])
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("predicted probability")
        ax.set_ylabel("observed frequency")
        ax.set_title(title, fontsize=9)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, format="png", metadata={"Software": None})  # path may be a .tmp name
    plt.close(fig)
    return True
