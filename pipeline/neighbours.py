"""The eight surrounding vehicles of every (recording, frame, vehicle), found from positions.

Used by every adapter whose source has no neighbour columns (NGSIM adjacent lanes, SUMO, CommonRoad).

Input helper columns (not part of ``schema.TRACKS``; the adapter builds them and drops them afterwards):

* ``lon_m``       position along the carriageway's direction of travel, m (larger = further ahead)
* ``lane_rank``   integer lane order, +1 = one lane further to the *right* of travel
* ``carriageway`` int or str; vehicles of different carriageways are never neighbours

Definitions (``docs/CONTRACTS.md``), with ``front = lon + length/2`` and ``rear = lon - length/2``:

* same lane: ``preceding`` / ``following`` = the nearest vehicle ahead / behind by ``lon_m``
  (lon ties are broken by track id so the result is deterministic);
* adjacent lane (``lane_rank -/+ 1`` for left/right):
  ``alongside`` = a vehicle whose longitudinal extent overlaps (``|dlon| < (len_a + len_b) / 2``,
  nearest by ``|dlon|`` if two), ``preceding`` = the nearest ahead that does not overlap
  (smallest ``rear_b >= front_a``), ``following`` = the nearest behind that does not overlap
  (largest ``front_b <= rear_a``).

Vehicles of one lane do not overlap each other physically, so ordering them by ``lon``, ``front`` or
``rear`` is the same order; that is why an as-of join on ``rear``/``front`` finds the nearest
non-overlapping vehicle and why only the two lon-adjacent vehicles can be the nearest overlapping one.
Everything is sorts and ``np.searchsorted`` as-of lookups over one int64 key per
(recording, carriageway, frame, lane); there are no per-row or per-vehicle Python loops (about 2 s for a
million rows on one core).
"""

from __future__ import annotations

import numpy as np
import polars as pl

from xtrack.pipeline.schema import (
    FOLLOWING_ID,
    FRAME,
    LEFT_ALONGSIDE_ID,
    LEFT_FOLLOWING_ID,
    LEFT_PRECEDING_ID,
    LENGTH_M,
    NEIGHBOUR_COLUMNS,
    PRECEDING_ID,
    RECORDING_ID,
    RIGHT_ALONGSIDE_ID,
    RIGHT_FOLLOWING_ID,
    RIGHT_PRECEDING_ID,
    TRACK_ID,
)

#: helper input columns of :func:`find_neighbours` (see the module docstring)
LON_M = "lon_m"
LANE_RANK = "lane_rank"
CARRIAGEWAY = "carriageway"


def find_neighbours(df: pl.DataFrame) -> pl.DataFrame:
    """Add the eight ``schema.NEIGHBOUR_COLUMNS`` (Int64 track ids, null = none) to ``df``.

    df: one row per (recording_id, frame, track_id) with columns recording_id, frame, track_id,
    lon_m (m), lane_rank (int), carriageway (int or str), length_m (m). Other columns are kept; existing
    neighbour columns are replaced. Row order of ``df`` is preserved.
    """
    missing = [
        c
        for c in (RECORDING_ID, FRAME, TRACK_ID, LON_M, LANE_RANK, CARRIAGEWAY, LENGTH_M)
        if c not in df.columns
    ]
    if missing:
        raise ValueError(f"find_neighbours: missing column(s) {', '.join(missing)}")
    df = df.drop([c for c in NEIGHBOUR_COLUMNS if c in df.columns])
    if df.height == 0:
        return df.with_columns([pl.lit(None, dtype=pl.Int64).alias(c) for c in NEIGHBOUR_COLUMNS])

    # One Int64 key per (recording, carriageway, frame, lane): group * n_lanes + lane index, with a spare
    # lane index on both sides so "lane - 1" / "lane + 1" of the adjacent-lane lookups stays in the group.
    codes = df.select(
        pl.col(RECORDING_ID).cast(pl.String).cast(pl.Categorical).to_physical().cast(pl.Int64).alias("r"),
        pl.col(CARRIAGEWAY).cast(pl.String).cast(pl.Categorical).to_physical().cast(pl.Int64).alias("c"),
        pl.col(FRAME).cast(pl.Int64).alias("f"),
        pl.col(LANE_RANK).cast(pl.Int64).alias("l"),
    )
    lo = codes.select(pl.all().min()).row(0, named=True)
    hi = codes.select(pl.all().max()).row(0, named=True)
    n_c, n_f, n_l = hi["c"] + 1, hi["f"] - lo["f"] + 1, hi["l"] - lo["l"] + 3
    if (hi["r"] + 1) * n_c * n_f * n_l >= 2**62:
        # a property of the input (frame or lane numbers spanning ~1e18), not a bug: readers report it
        raise OverflowError(f"frames {lo['f']}..{hi['f']} and lanes {lo['l']}..{hi['l']} span too wide a range "
                            "(the neighbour search key does not fit in 64 bits)")
    r, c, f, ln = (codes[k].to_numpy() for k in ("r", "c", "f", "l"))
    key = ((r * n_c + c) * n_f + (f - lo["f"])) * n_l + (ln - lo["l"] + 1)

    tid = df[TRACK_ID].cast(pl.Int64).to_numpy()
    lon = df[LON_M].cast(pl.Float64).to_numpy()
    half = df[LENGTH_M].cast(pl.Float64).to_numpy() / 2
    front, rear = lon + half, lon - half

    cols: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    # Same lane: neighbours in the (lane key, lon, track id) order.
    order = np.lexsort((tid, lon, key))
    k_s, t_s = key[order], tid[order]
    nxt = np.empty(len(order), dtype=bool)
    nxt[:-1] = k_s[1:] == k_s[:-1]
    nxt[-1] = False
    prv = np.empty(len(order), dtype=bool)
    prv[1:] = nxt[:-1]
    prv[0] = False
    cols[PRECEDING_ID] = _scatter(order, np.roll(t_s, -1), nxt)
    cols[FOLLOWING_ID] = _scatter(order, np.roll(t_s, 1), prv)

    lanes = _LaneIndex(key, tid, lon, front, rear)
    for offset, names_ in (
        (-1, (LEFT_PRECEDING_ID, LEFT_ALONGSIDE_ID, LEFT_FOLLOWING_ID)),
        (+1, (RIGHT_PRECEDING_ID, RIGHT_ALONGSIDE_ID, RIGHT_FOLLOWING_ID)),
    ):
        for name, vals in zip(names_, lanes.adjacent(offset)):
            cols[name] = vals

    out = pl.DataFrame(
        [
            pl.select(pl.when(pl.Series(cols[c][1])).then(pl.Series(cols[c][0])))
            .to_series()
            .alias(c)
            .cast(pl.Int64)
            for c in NEIGHBOUR_COLUMNS
        ]
    )
    return pl.concat([df, out], how="horizontal")


def _scatter(order: np.ndarray, values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values/valid given in ``order`` -> arrays in row order."""
    v = np.empty_like(values)
    m = np.empty_like(valid)
    v[order] = values
    m[order] = valid
    return v, m


class _LaneIndex:
    """Candidates sorted per (lane key) by lon, rear and front, for vectorised as-of lookups.

    Values are quantised to integer micrometres and offset by ``group * span`` so that one sorted int64
    array holds every lane in order and ``np.searchsorted`` finds the as-of position within a lane.
    """

    def __init__(self, key, tid, lon, front, rear):
        self.uniq, self.g = np.unique(key, return_inverse=True)
        self.key, self.tid, self.lon, self.front, self.rear = key, tid, lon, front, rear
        self.base = float(np.min(rear))
        self.q = {n: self._quant(v) for n, v in (("lon", lon), ("front", front), ("rear", rear))}
        self.span = int(max(int(q.max()) for q in self.q.values())) + 1
        if (len(self.uniq) + 1) * self.span >= 2**62:
            raise ValueError("find_neighbours: too many lanes x frames for the int64 as-of index")
        self.sorted = {}
        for n, q in self.q.items():
            comp = self.g * self.span + q
            order = np.lexsort((tid, comp))
            self.sorted[n] = (order, comp[order])

    def _quant(self, v: np.ndarray) -> np.ndarray:
        return np.round((v - self.base) * 1e6).astype(np.int64)

    def _asof(self, qg, qok, qv, what: str, forward: bool, inclusive_side: str):
        """Index (row) of the first candidate >= qv (forward) or the last <= qv (backward) in group qg."""
        order, comp = self.sorted[what]
        target = qg * self.span + qv
        # sorted needles keep searchsorted cache-friendly (about 3x faster on a million rows)
        o = np.argsort(target)
        j = np.empty(len(target), dtype=np.int64)
        j[o] = np.searchsorted(comp, target[o], side=inclusive_side)
        if not forward:
            j = j - 1
        inside = (j >= 0) & (j < len(comp))
        jj = np.clip(j, 0, len(comp) - 1)
        rows = order[jj]
        ok = qok & inside & (self.g[rows] == qg)
        return rows, ok

    def adjacent(self, offset: int):
        """(preceding, alongside, following) as (track ids, valid) in lane ``lane + offset`` of every row."""
        qk = self.key + offset
        qg = np.searchsorted(self.uniq, qk)
        qg_c = np.clip(qg, 0, len(self.uniq) - 1)
        qok = self.uniq[qg_c] == qk
        q = self.q
        # preceding: smallest rear >= our front; following: largest front <= our rear
        p_rows, p_ok = self._asof(qg_c, qok, q["front"], "rear", True, "left")
        f_rows, f_ok = self._asof(qg_c, qok, q["rear"], "front", False, "right")
        # the two lon-adjacent candidates (lon_b <= lon_a, lon_b >= lon_a); the nearest overlapping one is alongside
        b_rows, b_ok = self._asof(qg_c, qok, q["lon"], "lon", False, "right")
        a_rows, a_ok = self._asof(qg_c, qok, q["lon"], "lon", True, "left")
        b_ov = b_ok & (self.front[b_rows] > self.rear)
        a_ov = a_ok & (self.rear[a_rows] < self.front)
        b_d = self.lon - self.lon[b_rows]
        a_d = self.lon[a_rows] - self.lon
        pick_a = a_ov & (~b_ov | (a_d < b_d))
        along = np.where(pick_a, self.tid[a_rows], self.tid[b_rows])
        return (self.tid[p_rows], p_ok), (along, a_ov | b_ov), (self.tid[f_rows], f_ok)
