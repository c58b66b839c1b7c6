"""Foxglove's 3D scene in an mcap log: the ``foxglove.SceneUpdate`` JSON schema (the subset these files
use) and the messages of the ``/scene/<recording>`` channels (vehicles as cubes coloured by class, lanes as
line strips); ``export.mcap`` writes them beside the exact data channels (layout: ``pipeline.mcap_layout``).

Message frames here and in ``export.mcap`` carry the log time in ns (``LOG_NS``) and the JSON (``MSG``).
"""

from __future__ import annotations

import json

import polars as pl

from xtrack.pipeline import schema as S
from xtrack.pipeline.mcap_layout import SCENE_SCHEMA_NAME
from xtrack.pipeline.schema import RecordingMeta

VEHICLE_HEIGHT_M = 1.5
_MIN_SPEED_FOR_HEADING_MPS = 0.5  # below this the velocity direction is noise; use the road direction
_CLASS_RGB: dict[str, tuple[float, float, float]] = {
    "car": (0.20, 0.60, 1.00),
    "truck": (1.00, 0.60, 0.10),
    "motorcycle": (0.30, 0.90, 0.30),
    "other": (0.70, 0.70, 0.70),
}
#: the message frames' columns: the JSON message, and its log time in ns
MSG = "_data"
LOG_NS = "_log_time"

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POSE = {
    "type": "object",
    "properties": {
        "position": _VEC3,
        "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
    },
}
#: the subset of Foxglove's official foxglove.SceneUpdate JSON schema that these files use
SCENE_UPDATE_SCHEMA: dict = {
    "title": SCENE_SCHEMA_NAME,
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "cubes": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
                        },
                    },
                    "lines": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "type": {
                                    "title": "foxglove.LineType",
                                    "oneOf": [
                                        {"title": "LINE_STRIP", "const": 0},
                                        {"title": "LINE_LOOP", "const": 1},
                                        {"title": "LINE_LIST", "const": 2},
                                    ],
                                },
                                "pose": _POSE,
                                "thickness": {"type": "number"},
                                "scale_invariant": {"type": "boolean"},
                                "points": {"type": "array", "items": _VEC3},
                                "color": _COLOR,
                                "colors": {"type": "array", "items": _COLOR},
                                "indices": {"type": "array", "items": {"type": "integer"}},
                            },
                        },
                    },
                    **{
                        k: {"type": "array", "items": {"type": "object"}}
                        for k in ("arrows", "spheres", "cylinders", "triangles", "texts", "models")
                    },
                },
            },
        },
    },
}

LINE_STRIP = 0
_EMPTY_PRIMITIVES = ("arrows", "spheres", "cylinders", "triangles", "texts", "models")


def seconds_to_ns(expr: pl.Expr) -> pl.Expr:
    """Int64 ns of a time in s (rounded to the nearest ns)."""
    return (expr * 1e9).round().cast(pl.Int64)


def _time_struct(ns: pl.Expr) -> pl.Expr:
    return pl.struct((ns // 1_000_000_000).alias("sec"), (ns % 1_000_000_000).alias("nsec"))


def identity_pose(x: pl.Expr, y: pl.Expr, z: float, qz: pl.Expr, qw: pl.Expr) -> pl.Expr:
    """A foxglove.Pose struct: position (x, y, z) m, a rotation about z only (quaternion z, w)."""
    return pl.struct(
        pl.struct(x.alias("x"), y.alias("y"), pl.lit(z).alias("z")).alias("position"),
        pl.struct(pl.lit(0.0).alias("x"), pl.lit(0.0).alias("y"), qz.alias("z"), qw.alias("w")).alias(
            "orientation"
        ),
    )


def scene_entity(
    ns: pl.Expr, ident: pl.Expr, lifetime_ns: pl.Expr, cubes: pl.Expr | None, lines: pl.Expr | None
) -> pl.Expr:
    """A foxglove.SceneEntity struct (empty lists for the primitive kinds not used)."""
    empty = pl.lit([], dtype=pl.List(pl.Struct({"_": pl.Int8})))
    return pl.struct(
        _time_struct(ns).alias("timestamp"),
        pl.lit("map").alias("frame_id"),
        ident.alias("id"),
        _time_struct(lifetime_ns).alias("lifetime"),
        pl.lit(False).alias("frame_locked"),
        empty.alias("metadata"),
        (cubes if cubes is not None else empty).alias("cubes"),
        (lines if lines is not None else empty).alias("lines"),
        *[empty.alias(k) for k in _EMPTY_PRIMITIVES],
    )


def scene_update(entities: pl.Expr) -> pl.Expr:
    """A foxglove.SceneUpdate's JSON of a list of :func:`scene_entity` structs (no deletions)."""
    empty = pl.lit([], dtype=pl.List(pl.Struct({"_": pl.Int8})))
    return pl.struct(empty.alias("deletions"), entities.alias("entities")).struct.json_encode()


def scene_messages(df: pl.DataFrame) -> pl.DataFrame:
    """(recording_id, log_time ns, data): one foxglove.SceneUpdate per (recording, frame)."""
    vx, vy = pl.col(S.VX_MPS), pl.col(S.VY_MPS)
    moving = (vx.pow(2) + vy.pow(2)).sqrt().fill_null(0.0) > _MIN_SPEED_FOR_HEADING_MPS
    yaw = pl.when(moving).then(pl.arctan2(vy, vx)).otherwise(pl.col(S.DRIVING_DIR_RAD))
    cls = pl.col(S.VEHICLE_CLASS)
    rgb = [
        cls.replace_strict(
            {k: v[i] for k, v in _CLASS_RGB.items()}, default=_CLASS_RGB["other"][i], return_dtype=pl.Float64
        )
        for i in range(3)
    ]
    cube = pl.struct(
        identity_pose(
            pl.col(S.X_M), pl.col(S.Y_M), VEHICLE_HEIGHT_M / 2, (yaw / 2).sin(), (yaw / 2).cos()
        ).alias("pose"),
        pl.struct(
            pl.col(S.LENGTH_M).alias("x"), pl.col(S.WIDTH_M).alias("y"), pl.lit(VEHICLE_HEIGHT_M).alias("z")
        ).alias("size"),
        pl.struct(rgb[0].alias("r"), rgb[1].alias("g"), rgb[2].alias("b"), pl.lit(0.9).alias("a")).alias(
            "color"
        ),
    )
    g = (
        df.sort(S.RECORDING_ID, S.FRAME, S.TRACK_ID)
        .with_columns(cube.alias("_cube"))
        .group_by(S.RECORDING_ID, S.FRAME, maintain_order=True)
        .agg(pl.col(S.T_S).first(), pl.col("_cube").alias("_cubes"))
    )
    ns = seconds_to_ns(pl.col(S.T_S))
    ent = scene_entity(ns, pl.lit("vehicles"), pl.lit(0), pl.col("_cubes"), None)
    return g.select(S.RECORDING_ID, ns.alias(LOG_NS), scene_update(pl.concat_list(ent)).alias(MSG))


def lanes_message(meta: RecordingMeta, log_ns: int) -> str:
    """A foxglove.SceneUpdate with entity ``lanes``: every lane polyline of the recording, shown forever."""
    white = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 0.8}
    pose = {
        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }
    lines = [
        {
            "type": LINE_STRIP,
            "pose": pose,
            "thickness": 0.15,
            "scale_invariant": False,
            "points": [{"x": float(p[0]), "y": float(p[1]), "z": 0.0} for p in line],
            "color": white,
            "colors": [],
            "indices": [],
        }
        for line in meta.lane_geometry.get("polylines", [])
    ]
    entity = {
        "timestamp": {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000},
        "frame_id": "map",
        "id": "lanes",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "cubes": [],
        "lines": lines,
        **{k: [] for k in _EMPTY_PRIMITIVES},
    }
    return json.dumps({"deletions": [], "entities": [entity]})
