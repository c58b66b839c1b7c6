"""CommonRoad 2018b XML scenarios (the real NGSIM US-101 scenes) -> canonical ``schema.TRACKS`` frames.

One XML file is one recording: ``recording_id`` = the ``benchmarkID`` attribute (e.g. ``USA_US101-22_1_T-1``),
``split_group`` = its map index (``USA_US101-22``): scenes of one map overlap in time, so they must share a
split. Every ``obstacle`` (2018b) / ``dynamicObstacle`` (2020a) with ``role`` dynamic and a ``trajectory``
becomes one track (``track_id`` = obstacle id); obstacles with only an ``initialState`` (4 in the US-101
files) and the planning-problem ego (which has no trajectory) are skipped.

Per state (initialState + trajectory states, ``time/exact`` = step):

* ``frame`` = step, ``t_s`` = step * timeStepSize.
* ``x_m, y_m`` = ``position/point`` (already the vehicle centre, map frame, y axis up).
* ``vx, vy`` = ``velocity`` * (cos, sin)(``orientation``); ``ax, ay`` = ``acceleration`` * (cos, sin)
  (``orientation``). These are the file's own scalar speed / acceleration projected on the file's heading
  (so a lateral acceleration component is never present; derive re-computes from positions anyway).
  Missing ``velocity`` / ``acceleration`` elements give nulls.
* ``length_m, width_m`` = ``shape/rectangle``; ``vehicle_class`` from ``type`` (see ``_CLASS_OF_TYPE``;
  every US-101 obstacle is ``car``).

Lanes. ``lane_id`` is a **lane index consistent along the road**, not a lanelet id: how each row gets its
lanelet and each lanelet its lane index, :mod:`.lanelets` says. The lanelet -> lane-index mapping is kept in
``RecordingMeta.lane_geometry["lanelets"]``.

``driving_dir_rad`` = direction of the chosen lanelet's centreline segment nearest to the centre (map frame);
``lane_offset_m`` = signed distance of the centre from that centreline, + = right of travel (null for a
centre inside no lanelet).

Neighbours come from :func:`pipeline.neighbours.find_neighbours` with ``lon_m`` = projection of the centre on
the length-weighted mean centreline direction of the map (the US-101 segments are straight, so one global
direction is exact enough; a curved map would need arc length), ``lane_rank`` = lane index,
``carriageway`` = 0 (all lanelets of these maps have the same direction of travel).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.lanelets import assign_lanelets, centreline, lane_indices, road_direction
from xtrack.pipeline.ingest.validate import first_duplicate, parse_xml
from xtrack.pipeline.neighbours import CARRIAGEWAY, LANE_RANK, LON_M, find_neighbours
from xtrack.pipeline.schema import RecordingMeta

SOURCE_FORMAT = "commonroad"
#: the ``commonRoadVersion`` values whose layout this reader knows (obstacle / dynamicObstacle, lanelets)
VERSIONS = ("2018b", "2020a")

#: CommonRoad ObstacleType -> schema.VEHICLE_CLASSES (anything else -> "other")
_CLASS_OF_TYPE: dict[str, str] = {
    "car": "car",
    "taxi": "car",
    "priorityVehicle": "car",
    "truck": "truck",
    "bus": "truck",
    "motorcycle": "motorcycle",
    "bicycle": "motorcycle",
}

# helper input columns of find_neighbours (names owned by pipeline.neighbours)
_LON, _RANK, _CW = LON_M, LANE_RANK, CARRIAGEWAY


# ----------------------------------------------------------------------------------------------------
# discovery and XML parsing
def discover(source: Path) -> list[Path]:
    """The scenario files under ``source``: the file itself, or every ``*.xml`` in a folder (sorted)."""
    source = Path(source)
    if not source.exists():
        raise InputError(source, "not found")
    if source.is_file():
        if source.suffix.lower() != ".xml":
            raise InputError(source, "expected a CommonRoad .xml scenario file")
        return [source]
    files = sorted(source.glob("*.xml"))
    if not files:
        raise InputError(source, "no CommonRoad *.xml scenario files in this folder")
    return files


def _floats(elems, path: Path, what: str) -> np.ndarray:
    try:
        vals = np.array([float(e.text) for e in elems], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"non-numeric {what}") from None
    if not np.isfinite(vals).all():
        raise InputError(path, f"non-finite {what} ({vals[~np.isfinite(vals)][0]})")
    return vals


def _bound(lanelet: ET.Element, tag: str, path: Path) -> np.ndarray:
    """(P, 2) points of a lanelet bound, m."""
    b = lanelet.find(tag)
    if b is None:
        raise InputError(path, f"lanelet {lanelet.get('id')} has no {tag}")
    xs = _floats(b.iterfind("point/x"), path, f"lanelet {lanelet.get('id')} {tag} x")
    ys = _floats(b.iterfind("point/y"), path, f"lanelet {lanelet.get('id')} {tag} y")
    if len(xs) < 2 or len(xs) != len(ys):
        raise InputError(path, f"lanelet {lanelet.get('id')} {tag} needs >= 2 points with x and y")
    return np.stack([xs, ys], axis=1)


def _parse_lanelets(root: ET.Element, path: Path) -> list[dict]:
    out = []
    for el in root.iterfind("lanelet"):
        lid = _int_attr(el, "id", path)

        out.append(
            {
                "id": lid,
                "left": _bound(el, "leftBound", path),
                "right": _bound(el, "rightBound", path),
                "adjacent_left": _adjacent(el, "adjacentLeft", path),
                "adjacent_right": _adjacent(el, "adjacentRight", path),
                "successors": [_int_attr(r, "ref", path) for r in el.iterfind("successor")],
                "predecessors": [_int_attr(r, "ref", path) for r in el.iterfind("predecessor")],
            }
        )
    if not out:
        raise InputError(path, "scenario has no lanelets")
    ids = [ll["id"] for ll in out]
    dup = next((i for i in ids if ids.count(i) > 1), None)
    if dup is not None:
        raise InputError(path, f"lanelet id {dup} is defined twice")
    known = set(ids)
    for ll in out:
        for kind in ("successors", "predecessors", "adjacent_left", "adjacent_right"):
            refs = ll[kind] if isinstance(ll[kind], list) else [] if ll[kind] is None else [ll[kind]]
            missing = [r for r in refs if r not in known]
            if missing:
                raise InputError(path, f"lanelet {ll['id']}: its {kind.replace('_', ' ').rstrip('s')} {missing[0]} is "
                                       "not a lanelet of the scenario")
    return out


def _adjacent(el: ET.Element, tag: str, path: Path) -> int | None:
    a = el.find(tag)
    # opposite-direction neighbours belong to the other carriageway, never a lane change target
    if a is None or a.get("drivingDir", "same") != "same":
        return None
    return _int_attr(a, "ref", path)


def _int_attr(el: ET.Element, name: str, path: Path) -> int:
    v = el.get(name)
    try:
        return int(v)
    except (TypeError, ValueError):
        raise InputError(path, f"<{el.tag}> has no integer '{name}' attribute") from None


def _state_values(
    ob: ET.Element, traj: ET.Element, states: list[ET.Element], sub: str, required: bool, path: Path, tid: int
) -> list[float | None]:
    """Values of ``sub`` (e.g. ``velocity/exact``) for every state of one obstacle, None where a state lacks it."""
    # fast path: one ElementPath query per field and obstacle; per-state lookups only if some state lacks it
    elems = [*ob.iterfind(f"initialState/{sub}"), *traj.iterfind(f"state/{sub}")]
    vals = [e.text for e in elems] if len(elems) == len(states) else [s.findtext(sub) for s in states]
    if required and any(v is None for v in vals):
        raise InputError(path, f"obstacle {tid}: a state has no {sub}")
    try:
        out = [None if v is None else float(v) for v in vals]
    except (TypeError, ValueError):
        raise InputError(path, f"obstacle {tid}: non-numeric {sub}") from None
    # float() reads "inf", "-Infinity", "nan", "1e999", ...: positions, speeds and steps must be finite
    bad = next((v for v in out if v is not None and not math.isfinite(v)), None)
    if bad is not None:
        raise InputError(path, f"obstacle {tid}: non-finite {sub} ({bad})")
    return out


def _parse_obstacles(root: ET.Element, path: Path) -> pl.DataFrame:
    """One row per (obstacle, state); columns track_id, frame, x, y, orientation, v, a, length, width, class."""
    cols: dict[str, list] = {k: [] for k in ("tid", "step", "x", "y", "ori", "v", "a")}
    meta: dict[str, list] = {"tid": [], "len": [], "wid": [], "cls": []}
    obstacles = list(root.iterfind("obstacle")) + list(root.iterfind("dynamicObstacle"))
    for ob in obstacles:
        role = ob.findtext("role")
        if role is not None and role.strip() != "dynamic":
            continue
        traj = ob.find("trajectory")
        if traj is None:
            continue
        tid = _int_attr(ob, "id", path)
        states = [s for s in (ob.find("initialState"), *traj.iterfind("state")) if s is not None]
        n = len(states)

        def field(sub: str, required: bool, ob=ob, traj=traj, states=states, tid=tid) -> list[float | None]:
            return _state_values(ob, traj, states, sub, required, path, tid)

        steps = field("time/exact", True)
        cols["tid"].extend([tid] * n)
        cols["step"].extend(steps)
        cols["x"].extend(field("position/point/x", True))
        cols["y"].extend(field("position/point/y", True))
        cols["ori"].extend(field("orientation/exact", True))
        cols["v"].extend(field("velocity/exact", False))
        cols["a"].extend(field("acceleration/exact", False))
        rect = ob.find("shape/rectangle")
        if rect is None:
            raise InputError(path, f"obstacle {tid}: shape is not a rectangle")
        try:
            size = float(rect.findtext("length")), float(rect.findtext("width"))
        except (TypeError, ValueError):
            raise InputError(path, f"obstacle {tid}: rectangle without numeric length/width") from None
        if not all(0 < v < math.inf for v in size):
            raise InputError(path, f"obstacle {tid}: rectangle length/width must be finite and > 0, got {size}")
        meta["len"].append(size[0])
        meta["wid"].append(size[1])
        meta["tid"].append(tid)
        meta["cls"].append(_CLASS_OF_TYPE.get((ob.findtext("type") or "").strip(), "other"))

    states = pl.DataFrame(
        cols,
        schema={
            "tid": pl.Int64,
            "step": pl.Float64,
            "x": pl.Float64,
            "y": pl.Float64,
            "ori": pl.Float64,
            "v": pl.Float64,
            "a": pl.Float64,
        },
    )
    if states.height == 0:
        raise InputError(path, "scenario has no dynamic obstacle with a trajectory")
    if (states["step"] != states["step"].round()).any():
        raise InputError(path, "non-integer time step in a state")
    if (states["step"] < 0).any():
        first = states.filter(pl.col("step") < 0).row(0, named=True)
        raise InputError(path, f"obstacle {first['tid']}: negative time step {first['step']:g} (steps count "
                               "from 0 at the scenario start)")
    obs = pl.DataFrame(meta, schema={"tid": pl.Int64, "len": pl.Float64, "wid": pl.Float64, "cls": pl.String})
    if first_duplicate(obs, ("tid",)) is not None:
        raise InputError(path, "duplicate obstacle id")
    states = states.with_columns(pl.col("step").cast(pl.Int64)).join(obs, on="tid", how="left",
                                                                     maintain_order="left")
    if first_duplicate(states, ("tid", "step")) is not None:
        raise InputError(path, "an obstacle has two states at the same time step")
    return states  # in file order: the dispatcher checks the frame order, then sorts


# ----------------------------------------------------------------------------------------------------
# the adapter
def split_group_of(benchmark_id: str) -> str:
    """Map index of a CommonRoad benchmark id: ``USA_US101-22_1_T-1`` -> ``USA_US101-22``."""
    parts = benchmark_id.split("_")
    return "_".join(parts[:-2]) if len(parts) >= 4 else benchmark_id


def read(unit: Path, **opts) -> Iterator[tuple[pl.DataFrame, RecordingMeta]]:
    """Yield the one recording of scenario file ``unit`` as a canonical TRACKS frame and its RecordingMeta."""
    unit = Path(unit)
    df, meta = parse_scenario(unit)
    df = find_neighbours(df).drop(_LON, _RANK, _CW)
    yield S.conform(df, S.TRACKS), meta


def parse_scenario(path: Path) -> tuple[pl.DataFrame, RecordingMeta]:
    """Everything but the neighbour columns: TRACKS columns (without neighbours) + lon_m, lane_rank, carriageway."""
    path = Path(path)
    root = parse_xml(path, "CommonRoad scenario")
    if root.tag != "commonRoad":
        raise InputError(path, f"not a CommonRoad scenario (root element <{root.tag}>)")
    rec_id = root.get("benchmarkID")
    if not rec_id:
        raise InputError(path, "commonRoad element has no benchmarkID")
    try:
        dt = float(root.get("timeStepSize", ""))
    except ValueError:
        dt = float("nan")
    if not (dt > 0 and math.isfinite(dt)):
        raise InputError(path, f"commonRoad element needs a finite timeStepSize > 0 (seconds), got "
                               f"{root.get('timeStepSize')!r}")

    version = root.get("commonRoadVersion")
    if version is not None and version not in VERSIONS:  # (a scene that names none is read as 2018b)
        raise InputError(path, f"CommonRoad version {version!r} is not one xtrack reads ({', '.join(VERSIONS)}): "
                               "its elements may mean something else")
    lanelets = _parse_lanelets(root, path)
    for ll in lanelets:
        ll["centre"] = centreline(ll["left"], ll["right"])
    index_of = lane_indices(lanelets)
    st = _parse_obstacles(root, path)

    pts = st.select("x", "y").to_numpy()
    best, inside, dirs, offset = assign_lanelets(pts, lanelets)
    lane_idx = np.array([index_of[ll["id"]] for ll in lanelets], dtype=np.int32)[best]
    u = road_direction(lanelets)
    ori = st["ori"]
    cos_o, sin_o = ori.cos(), ori.sin()

    df = pl.DataFrame(
        {
            S.RECORDING_ID: pl.Series([rec_id], dtype=pl.String).new_from_index(0, st.height),
            S.TRACK_ID: st["tid"],
            S.FRAME: st["step"],
            S.T_S: st["step"].cast(pl.Float64) * dt,
            S.X_M: st["x"],
            S.Y_M: st["y"],
            S.VX_MPS: st["v"] * cos_o,
            S.VY_MPS: st["v"] * sin_o,
            S.AX_MPS2: st["a"] * cos_o,
            S.AY_MPS2: st["a"] * sin_o,
            S.LENGTH_M: st["len"],
            S.WIDTH_M: st["wid"],
            S.VEHICLE_CLASS: st["cls"],
            S.LANE_ID: pl.Series(lane_idx, dtype=pl.Int32),
            S.DRIVING_DIR_RAD: pl.Series(dirs, dtype=pl.Float64),
            # offset from the lane's centre line only where the centre is on that lane (else null)
            S.LANE_OFFSET_M: pl.Series(np.where(inside, offset, np.nan), dtype=pl.Float64).fill_nan(None),
            _LON: pl.Series(pts @ u, dtype=pl.Float64),
            _RANK: pl.Series(lane_idx, dtype=pl.Int64),
            _CW: pl.Series(np.zeros(st.height, dtype=np.int64)),
        }
    )

    geometry = {
        "polylines": [b.tolist() for ll in lanelets for b in (ll["left"], ll["right"])],
        "lanelets": [
            {
                "id": ll["id"],
                "left": ll["left"].tolist(),
                "right": ll["right"].tolist(),
                "lane_index": index_of[ll["id"]],
                "adjacent_left": ll["adjacent_left"],
                "adjacent_right": ll["adjacent_right"],
                "successors": ll["successors"],
                "predecessors": ll["predecessors"],
            }
            for ll in lanelets
        ],
        "road_direction": u.tolist(),
    }
    meta = RecordingMeta(
        recording_id=rec_id,
        frame_rate_hz=1.0 / dt,
        y_axis_up=True,
        source_format=SOURCE_FORMAT,
        lane_geometry=geometry,
        split_group=split_group_of(rec_id),
        source_path=str(path),
    )
    return df, meta
