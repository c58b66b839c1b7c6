"""Samples that repeat one of another scene of the same split group (CommonRoad's overlapping scenes), shared
by both sample-set protocols (``pipeline.balance``, ``pipeline.cslstm``)."""

from __future__ import annotations

import polars as pl

from xtrack.pipeline import schema

X0_M, Y0_M = "_x0_m", "_y0_m"  # target position at t0, only for duplicate-scene detection


def drop_duplicate_scenes(cand: pl.DataFrame) -> pl.DataFrame:
    """Drop anchors that repeat an anchor of another recording of the same split group.

    CommonRoad cuts several scenes per map index from the same traffic (on US-101, ``-22_1`` and ``-22_3``
    hold the same vehicles with the same ids and positions); counting both would weight those vehicles
    twice and, in test, count the same prediction twice. Two anchors are the same when group, track id,
    t0 frame and the target's position at t0 (to 1 cm) agree; the first recording in sorted order is kept.
    """
    key = [schema.SPLIT_GROUP, schema.TRACK_ID, schema.T0_FRAME, X0_M, Y0_M]
    return (cand.with_columns(pl.col(X0_M).round(2), pl.col(Y0_M).round(2))
            .unique(subset=key, keep="first", maintain_order=True))
