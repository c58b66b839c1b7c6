"""Two traffic-regime samples (:class:`pipeline.regime.RegimeSample`) compared per statistic, and the table
that shows it.

:func:`distances` compares two sets per statistic: the Wasserstein-1 distance (in the statistic's unit,
``scipy.stats.wasserstein_distance`` with weights) and the Kolmogorov-Smirnov statistic (the largest gap
between the two weighted CDFs, 0..1; unweighted it is ``scipy.stats.ks_2samp``'s statistic).
"""

from __future__ import annotations

import math

import numpy as np

from xtrack.pipeline.regime import STAT_NAMES, STATISTICS, RegimeSample


def _weights(x: np.ndarray, w: np.ndarray | None) -> np.ndarray:
    return np.ones(x.size) if w is None else np.asarray(w, dtype=float)


def weighted_quantile(x: np.ndarray, q: float, w: np.ndarray | None = None) -> float:
    """The ``q`` quantile (0..1) of the weighted sample: the smallest value whose weighted CDF is >= q
    (NaN for an empty sample)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return math.nan
    w = _weights(x, w)
    o = np.argsort(x, kind="stable")
    cdf = np.cumsum(w[o]) / w.sum()
    return float(x[o][min(np.searchsorted(cdf, q - 1e-12), x.size - 1)])


def ks_statistic(u: np.ndarray, v: np.ndarray, wu: np.ndarray | None = None, wv: np.ndarray | None = None) -> float:
    """sup_x |F_u(x) - F_v(x)| of the two weighted empirical CDFs (0..1; NaN if either sample is empty)."""
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    if u.size == 0 or v.size == 0:
        return math.nan
    wu, wv = _weights(u, wu), _weights(v, wv)
    grid = np.unique(np.concatenate([u, v]))

    def cdf(x: np.ndarray, w: np.ndarray) -> np.ndarray:
        o = np.argsort(x, kind="stable")
        c = np.concatenate([[0.0], np.cumsum(w[o])]) / w.sum()
        return c[np.searchsorted(x[o], grid, side="right")]

    return float(np.abs(cdf(u, wu) - cdf(v, wv)).max())


def wasserstein(u: np.ndarray, v: np.ndarray, wu: np.ndarray | None = None, wv: np.ndarray | None = None) -> float:
    """Wasserstein-1 distance of the two weighted samples, in their unit (NaN if either is empty)."""
    from scipy.stats import wasserstein_distance

    if len(u) == 0 or len(v) == 0:
        return math.nan
    return float(wasserstein_distance(u, v, wu, wv))


def distances(ref: RegimeSample, other: RegimeSample) -> dict[str, dict[str, float]]:
    """{statistic: {"w1": Wasserstein-1, "ks": KS statistic}} of ``other`` against ``ref``."""
    out = {}
    for name in STAT_NAMES:
        (u, wu), (v, wv) = ref.values[name], other.values[name]
        out[name] = {"w1": wasserstein(u, v, wu, wv), "ks": ks_statistic(u, v, wu, wv)}
    return out


def summary(sample: RegimeSample, name: str) -> dict[str, float]:
    """Weighted median, p10 and p90 of one statistic."""
    x, w = sample.values[name]
    return {q: weighted_quantile(x, p, w) for q, p in (("p10", 0.1), ("median", 0.5), ("p90", 0.9))}


def markdown_table(ref: RegimeSample, others: dict[str, RegimeSample], ref_name: str = "reference") -> str:
    """Per statistic: the reference's median [p10, p90], then each other set's with its W1 / KS to the
    reference."""
    head = f"| statistic | unit | {ref_name} median [p10, p90] |"
    rule = "|---|---|---|"
    for n in others:
        head += f" {n} median [p10, p90] | {n} W1 | {n} KS |"
        rule += "---|---|---|"
    rows = [head, rule]

    def cell(s: RegimeSample, stat: str) -> str:
        q = summary(s, stat)
        return f"{q['median']:.2f} [{q['p10']:.2f}, {q['p90']:.2f}]"

    for st in STATISTICS:
        row = f"| `{st.name}` | {st.unit} | {cell(ref, st.name)} |"
        for s in others.values():
            d = distances(ref, s)[st.name]
            row += f" {cell(s, st.name)} | {d['w1']:.3f} | {d['ks']:.3f} |"
        rows.append(row)
    return "\n".join(rows)
