"""Whole split groups to splits or cross-validation folds (step 4 of ``pipeline.balance``): no vehicle and no
overlapping time span of a recording lands in two of them."""

from __future__ import annotations

import numpy as np
import polars as pl

from xtrack.pipeline import schema


def assign_groups(cand: pl.DataFrame, shares: np.ndarray, seed: int) -> dict[str, int]:
    """Assign whole groups to bins of target ``shares`` so that every bin gets its share of *every* class.

    The balanced set of a split is limited by its rarest class, so assigning groups by total candidate count
    (mostly keep-lane) can leave a split without lane changes. Instead, with ``n[g, c]`` the candidates of
    group g and class c and ``T[c]`` the class totals, groups are taken in order of decreasing rare-class
    weight ``w[g] = sum_c n[g, c] / T[c]`` (ties broken by a ``seed`` shuffle) and each goes to the bin with
    the largest weighted deficit ``sum_c n[g, c] / T[c] * (share[b] * T[c] - got[b, c]) / T[c]``.
    Returns {group: bin index}.
    """
    counts = (cand.group_by(schema.SPLIT_GROUP, schema.MANEUVER).len()
              .pivot(on=schema.MANEUVER, index=schema.SPLIT_GROUP, values="len").fill_null(0)
              .sort(schema.SPLIT_GROUP))
    keys = counts[schema.SPLIT_GROUP].to_list()
    n = np.stack([counts[m].to_numpy().astype(float) if m in counts.columns else np.zeros(len(keys))
                  for m in schema.MANEUVERS], 1)  # (G, C)
    total = np.maximum(n.sum(0), 1.0)  # (C,)
    share = np.asarray(shares, float) / np.sum(shares)  # (S,)
    w = n / total  # (G, C) share of each class a group holds
    shuffle = np.random.default_rng(seed).permutation(len(keys))
    order = shuffle[np.argsort(-w.sum(1)[shuffle], kind="stable")]
    got = np.zeros((share.size, n.shape[1]))
    assign = {}
    for g in order:
        deficit = (share[:, None] * total[None, :] - got) / total[None, :]  # (S, C)
        b = int(np.argmax(deficit @ w[g]))
        assign[keys[g]] = b
        got[b] += n[g]
    return assign


def bin_sizes(cand: pl.DataFrame, kept: pl.DataFrame, folds: int, seed: int) -> list[int]:
    """Rows of ``kept`` in each of ``folds`` equal bins of the groups of ``cand`` (the assignment
    ``balance.assign_splits`` makes with ``folds`` and ``seed``)."""
    bins = assign_groups(cand, np.ones(folds), seed)
    per_bin = dict(kept.select(pl.col(schema.SPLIT_GROUP).replace_strict(bins, return_dtype=pl.Int64))
                   .to_series().value_counts().iter_rows())
    return [int(per_bin.get(b, 0)) for b in range(folds)]


#: the fewest cross-validation folds: test, val and train each need a fold of their own
MIN_FOLDS = 3


def fold_problem(sizes: list[int]) -> str | None:
    """Why cross-validation folds of these sizes cannot run (a fold without a window leaves a test, val or
    train split empty), or None."""
    empty = [k for k, n in enumerate(sizes) if n == 0]
    if not empty:
        return None
    have = len(sizes) - len(empty)
    fix = f"use --folds {have} or fewer" if have >= MIN_FOLDS else f"cross-validation needs at least {MIN_FOLDS} split groups"
    return (f"{len(sizes)} folds, but {len(empty)} of them (fold {empty[0]}{', ...' if len(empty) > 1 else ''}) "
            f"get no window: there are too few split groups; {fix}")
