"""The literature's train / val / test split of the cslstm sample set: 70 / 10 / 20 by vehicle id per split
group (the rule: "Split" in ``pipeline.cslstm``'s docstring); used by ``balance --protocol cslstm``
(``pipeline.cslstm_balance``) and ``export-mat``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import schema
from xtrack.pipeline.cslstm import ATTR, round_half_up


def split_ids(ids: np.ndarray, shares: tuple[float, float, float]) -> tuple[int, int]:
    """(train, val) id thresholds of one split group's vehicle ids (``pipeline.cslstm``): id <= the first is
    train, <= the second val, the rest test."""
    lo, hi = int(ids.min()), int(ids.max())
    n = hi - lo + 1
    tot = float(sum(shares))
    a1, a2 = shares[0] / tot, (shares[0] + shares[1]) / tot
    return lo - 1 + int(round_half_up(np.float64(a1 * n))), lo - 1 + int(round_half_up(np.float64(a2 * n)))


def split_group(rec: dict) -> str:
    """The group a recording's vehicles are split in (``pipeline.cslstm``)."""
    attrs = rec.get("attributes") or {}
    if ATTR in attrs:
        return str(attrs[ATTR]["split"])
    return str(rec.get("split_group") or rec["recording_id"])


def split_rules(path: Path, recs: dict[str, dict], shares: tuple[float, float, float]) -> dict[str, object]:
    """{split group: (train, val) id thresholds, or the split of recordings read from a .mat}: the vehicle-id
    split of every group over all tracks of its recordings (``pipeline.cslstm``)."""
    groups = {r: split_group(m) for r, m in recs.items()}
    ranges = (pl.scan_parquet(path).group_by(schema.RECORDING_ID)
              .agg(pl.col(schema.TRACK_ID).min().alias("lo"), pl.col(schema.TRACK_ID).max().alias("hi"))
              .collect())
    out: dict[str, object] = {}
    for r, lo, hi in ranges.sort(schema.RECORDING_ID).iter_rows():
        g = groups[r]
        if ATTR in (recs[r].get("attributes") or {}):
            out[g] = g if g in schema.SPLITS else schema.SPLITS[0]
        else:
            old = out.get(g, (lo, hi))
            out[g] = (min(lo, old[0]), max(hi, old[1]))
    return {g: v if isinstance(v, str) else split_ids(np.array(v), shares) for g, v in out.items()}


def row_splits(rec_ids: pl.Series, track: np.ndarray, recs: dict[str, dict], rules: dict[str, object]) -> np.ndarray:
    """(N,) int8 split of rows (recording id, track id; grouped by recording) under ``split_rules``: an index
    into ``schema.SPLITS``."""
    out = np.empty(track.size, np.int8)
    start = 0
    for run in rec_ids.rle().to_list():  # rows come grouped by recording: one run each
        sel = slice(start, start + run["len"])
        start += run["len"]
        rule = rules[split_group(recs[run["value"]])]
        if isinstance(rule, str):
            out[sel] = schema.SPLITS.index(rule)
        else:
            ids = track[sel]
            out[sel] = np.where(ids <= rule[0], 0, np.where(ids <= rule[1], 1, 2))
    return out
