"""From per-window metric values (N,) to reported numbers: the aggregate (mean, rms or max; a share for
booleans; windows where a metric is undefined, NaN, left out on request) and its percentile bootstrap
intervals, alone and paired against a reference on the same windows.
"""

from __future__ import annotations

import math

import torch

AGGREGATES = ("mean", "rms", "max")


def aggregate(values: torch.Tensor, agg: str, skip_nan: bool = False) -> float:
    """One number from per-window values (N,) (NaN for N = 0). Booleans aggregate to a share. ``skip_nan``:
    windows where the metric is undefined (NaN: a missing future step) are left out."""
    if skip_nan:
        values = defined(values)
    if values.numel() == 0:
        return math.nan
    v = values.double()
    if agg == "mean":
        return float(v.mean())
    if agg == "rms":
        return float(v.square().mean().sqrt())
    return float(v.max())


def defined(values: torch.Tensor) -> torch.Tensor:
    """The values (N,) without the NaN ones (windows where the metric is undefined); unchanged when none is."""
    if values.dtype == torch.bool or not bool(torch.isnan(values).any()):
        return values
    return values[~torch.isnan(values)]


# Bootstrap intervals: resample windows with replacement (seeded), recompute the aggregate. The method is
# scipy.stats.bootstrap(method="percentile")'s, to float rounding on the same resamples
# (tests/test_metrics.py); kept by hand because scipy draws with numpy's generator, and every published
# interval was drawn with torch's: switching would move them by Monte-Carlo noise (up to ~6 % of a width).
BOOTSTRAP_SAMPLES = 2000


def bootstrap_indices(n: int, seed: int, samples: int = BOOTSTRAP_SAMPLES) -> torch.Tensor:
    """(samples, n) int64 resampled window indices, a function of (n, seed) only."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, n, (samples, n), generator=g)


def _agg_rows(values: torch.Tensor, idx: torch.Tensor, agg: str) -> torch.Tensor:
    v = values.double()[idx]  # (samples, n)
    if agg == "mean":
        return v.mean(1)
    if agg == "rms":
        return v.square().mean(1).sqrt()
    return v.amax(1)


def bootstrap_interval(values: torch.Tensor, agg: str = "mean", seed: int = 0, level: float = 0.95,
                       samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float]:
    """Percentile bootstrap interval of ``aggregate(values, agg)`` over windows (values (N,))."""
    if values.numel() == 0:
        return math.nan, math.nan
    stats = _agg_rows(values, bootstrap_indices(values.numel(), seed, samples), agg)
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    lo, hi = torch.quantile(stats, q).tolist()
    return lo, hi


def paired_interval(values: torch.Tensor, reference: torch.Tensor, agg: str = "mean", seed: int = 0,
                    level: float = 0.95, samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float, float]:
    """(difference, lo, hi): ``aggregate(values) - aggregate(reference)`` on the same N windows and its
    percentile bootstrap interval, both resampled with the same indices (a paired comparison: the
    window-to-window variation common to both cancels). A model against itself gives exactly (0, 0, 0)."""
    if values.numel() == 0:
        return math.nan, math.nan, math.nan
    idx = bootstrap_indices(values.numel(), seed, samples)
    d = _agg_rows(values, idx, agg) - _agg_rows(reference, idx, agg)
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    lo, hi = torch.quantile(d, q).tolist()
    return aggregate(values, agg) - aggregate(reference, agg), lo, hi
