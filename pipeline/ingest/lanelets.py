"""Lanelet geometry of a CommonRoad map (``ingest.commonroad``): which lanelet each row is on, its direction
and offset there, and lane indices consistent along the road.

``lane_id`` is a **lane index consistent along the road**, not a lanelet id:

1. each row gets the lanelet whose polygon (left bound + reversed right bound) contains its centre
   (vectorised even-odd ray casting over rows x polygon edges); where several contain it (shared
   boundaries) the one with the nearest centreline wins, and rows outside every lanelet take the lanelet
   whose centreline (mean of the two bounds, resampled to equal arc length) is nearest;
2. lanelets chained by ``successor`` / ``predecessor`` form one lane (union-find);
3. lanes are numbered across ``adjacentLeft`` / ``adjacentRight`` links with ``drivingDir="same"``:
   1 = leftmost lane of the direction of travel, +1 per lane to the right. A successor transition keeps the
   lane index, a move into an adjacent lanelet changes it (= a lane change). Lane groups that no adjacency
   link connects (none in the US-101 maps) are numbered after the previous group, left to right by id.
"""

from __future__ import annotations

import numpy as np

# Rows per block in the rows x segments distance computation (bounds memory to ~ block * segments * 8 B).
_ROW_BLOCK = 8192


def _resample(line: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) points at equal arc-length fractions along polyline ``line`` (P, 2)."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0:
        return np.repeat(line[:1], n, axis=0)
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, line[:, 0]), np.interp(u, s, line[:, 1])], axis=1)


def centreline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(P, 2) centreline of a lanelet: pointwise mean of the bounds (resampled first if their counts differ)."""
    if len(left) != len(right):
        n = max(len(left), len(right))
        left, right = _resample(left, n), _resample(right, n)
    return 0.5 * (left + right)


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) bool: even-odd rule, ``pts`` (N, 2) inside closed polygon ``poly`` (V, 2). Vectorised N x V."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    px, py = pts[:, 0:1], pts[:, 1:2]  # (N, 1)
    ay, by = a[None, :, 1], b[None, :, 1]
    crosses = (ay > py) != (by > py)  # edge straddles the horizontal ray through the point
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[None, :, 0] + (py - ay) * (b[None, :, 0] - a[None, :, 0]) / (by - ay)
    hits = crosses & (px < x_at)
    return (hits.sum(axis=1) % 2) == 1


def nearest_on_polyline(pts: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance (N,) m from each point to polyline ``line`` (P, 2), the direction (N,) rad of the nearest
    segment and the signed distance (N,) m, + = right of the line's direction (y-up axes)."""
    a = line[:-1]
    d = line[1:] - a  # (M, 2)
    dd = (d**2).sum(axis=1)
    keep = dd > 0  # zero-length segments (repeated points) have no direction
    a, d, dd = a[keep], d[keep], dd[keep]
    dist = np.empty(len(pts))
    side = np.empty(len(pts))
    seg = np.empty(len(pts), dtype=np.int64)
    ax, ay, dx, dy = a[:, 0], a[:, 1], d[:, 0], d[:, 1]
    for i in range(0, len(pts), _ROW_BLOCK):  # blocks of rows, to bound the (rows, segments) temporaries
        rx = pts[i : i + _ROW_BLOCK, 0:1] - ax  # (n, M)
        ry = pts[i : i + _ROW_BLOCK, 1:2] - ay
        t = np.clip((rx * dx + ry * dy) / dd, 0.0, 1.0)
        ex, ey = rx - t * dx, ry - t * dy  # point minus its projection on each segment
        dist2 = ex * ex + ey * ey
        j = dist2.argmin(axis=1)
        r = np.arange(len(j))
        seg[i : i + _ROW_BLOCK] = j
        dist[i : i + _ROW_BLOCK] = np.sqrt(dist2[r, j])
        # cross(d, e) > 0: the point lies left of the segment (y up), so right = -cross / |d|
        side[i : i + _ROW_BLOCK] = -(dx[j] * ey[r, j] - dy[j] * ex[r, j]) / np.sqrt(dd[j])
    ang = np.arctan2(d[:, 1], d[:, 0])
    return dist, ang[seg], side


def lane_indices(lanelets: list[dict]) -> dict[int, int]:
    """lanelet id -> lane index (1 = leftmost lane, +1 per lane to the right), see the module docstring."""
    ids = [ll["id"] for ll in lanelets]
    known = set(ids)
    parent = {i: i for i in ids}

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for ll in lanelets:
        for j in ll["successors"] + ll["predecessors"]:
            if j in known:
                ri, rj = find(ll["id"]), find(j)
                if ri != rj:
                    parent[max(ri, rj)] = min(ri, rj)
    lane_of = {i: find(i) for i in ids}

    # lane -> [(other lane, +1 if other is to the right)]
    edges: dict[int, list[tuple[int, int]]] = {lane: [] for lane in set(lane_of.values())}
    for ll in lanelets:
        for tag, step in (("adjacent_right", 1), ("adjacent_left", -1)):
            j = ll[tag]
            if j is None or j not in known or lane_of[j] == lane_of[ll["id"]]:
                continue
            a, b = lane_of[ll["id"]], lane_of[j]
            edges[a].append((b, step))
            edges[b].append((a, -step))

    offset: dict[int, int] = {}
    next_base = 1
    for start in sorted(edges):  # BFS per connected lane group, deterministic by smallest id
        if start in offset:
            continue
        group = {start: 0}
        queue = [start]
        while queue:
            lane = queue.pop(0)
            for other, step in sorted(edges[lane]):
                if other not in group:  # first assignment wins if the map's links disagree
                    group[other] = group[lane] + step
                    queue.append(other)
        lo = min(group.values())
        for lane, k in group.items():
            offset[lane] = k - lo + next_base
        next_base = max(offset.values()) + 1
    return {i: offset[lane_of[i]] for i in ids}


def road_direction(lanelets: list[dict]) -> np.ndarray:
    """(2,) unit vector: length-weighted mean direction of every lanelet centreline segment."""
    total = np.zeros(2)
    for ll in lanelets:
        total += np.diff(ll["centre"], axis=0).sum(axis=0)  # sum of segment vectors = length-weighted
    norm = np.hypot(*total)
    return total / norm if norm > 0 else np.array([1.0, 0.0])


def assign_lanelets(pts: np.ndarray, lanelets: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per point (N, 2): index into ``lanelets`` (N,), inside-some-polygon flag (N,), centreline direction
    (N,) rad and signed offset from that centreline (N,) m, + = right of travel."""
    k = len(lanelets)
    dist = np.empty((k, len(pts)))
    inside = np.empty((k, len(pts)), dtype=bool)
    dirs = np.empty((k, len(pts)))
    side = np.empty((k, len(pts)))
    for j, ll in enumerate(lanelets):  # a few dozen lanelets; rows are vectorised
        poly = np.concatenate([ll["left"], ll["right"][::-1]])
        inside[j] = points_in_polygon(pts, poly)
        dist[j], dirs[j], side[j] = nearest_on_polyline(pts, ll["centre"])
    # containing lanelets first (nearest centreline among them), else the nearest centreline overall
    score = np.where(inside, dist, dist + 1e9)
    best = score.argmin(axis=0)
    cols = np.arange(len(pts))
    return best, inside[best, cols], dirs[best, cols], side[best, cols]
