"""xtrack's own mcap log: a time-ordered, Foxglove-readable copy of a tracks table (+ predictions).

Layout of a file written by :func:`xtrack.pipeline.export.mcap.write_mcap` (``xtrack export-mcap``); every channel is JSON (message
encoding ``json``, schema encoding ``jsonschema``), chunks are zstd-compressed, messages are written in
``log_time`` order across all channels:

``/tracks/<recording_id>`` (schema ``xtrack.TrackFrame``), one channel per recording
    One message per (recording, frame)::

        {"recording_id": str, "frame": int, "t_s": float,
         "objects": [{<every schema.TRACKS column except recording_id, frame, t_s>}, ...]}

    objects sorted by track_id; null values are JSON ``null``. ``log_time`` = ``publish_time`` =
    round(t_s * 1e9) ns, so each recording's timeline starts at its own t = 0 (recordings overlap in time
    and are kept apart by channel, whose channel metadata holds ``recording_id``). Floats are written with
    the shortest repr that round-trips, so :func:`xtrack.pipeline.ingest.mcap.read` restores the canonical table bit for bit.
``/scene/<recording_id>`` (schema ``foxglove.SceneUpdate``)
    For Foxglove's 3D panel: at the first frame an entity ``lanes`` (LINE_STRIPs of every lane polyline in
    ``RecordingMeta.lane_geometry``, lifetime forever), then per frame one entity ``vehicles`` (replaced each
    frame) with one CubePrimitive per vehicle: centre at (x_m, y_m, 0.75), yaw = atan2(vy, vx) when the
    speed is above 0.5 m/s, else the driving direction; size length x width x 1.5 m; colour by class.
    Frame id ``map`` (the recording's source frame; y up for CommonRoad/SUMO, y down for highD).
``/predictions/<model>`` (schema ``foxglove.SceneUpdate``), only with predictions
    At each t0 frame's log time, one entity per target (id ``<recording_id>/<track_id>``) holding one
    LINE_STRIP of the predicted centres per mode (source frame, z = 0.2 m; opacity 0.25 + 0.75 p and
    thickness 0.1 + 0.2 p m for a mode of probability p), lifetime = the prediction horizon.
``/predictions_raw/<model>`` (schema ``xtrack.PredictionSet``), only with predictions
    The same predictions as data, one message per (recording, target, t0)::

        {"recording_id", "track_id", "t0_frame", "model", "rows": [{mode, mode_prob, step, frame, t_s,
         x_m, y_m, x_local_m, y_local_m[, a_lon_mps2, yaw_rate_rps, ...optional columns]}, ...]}

    rows sorted by mode (most likely first), then step: every mode of a multi-modal model.

    read back by :func:`xtrack.pipeline.ingest.mcap.read_predictions`.

Metadata records: ``xtrack`` (``{"format": "xtrack-mcap", "version": "1"}``) and one ``xtrack.recording``
per recording (``{"recording_id": id, "meta": RecordingMeta JSON}``), which :func:`xtrack.pipeline.ingest.mcap.read` restores.

This module defines the layout; ``pipeline.export.mcap.write_mcap`` (``xtrack export-mcap``) writes it and
``pipeline.ingest.mcap`` (the ``mcap`` ingest adapter, ``xtrack ingest --format mcap``) reads it back.
"""

from __future__ import annotations

import polars as pl

from xtrack.pipeline import schema as S

FORMAT_VERSION = "1"
TRACKS_TOPIC = "/tracks"
SCENE_TOPIC = "/scene"
PREDICTIONS_TOPIC = "/predictions"
PREDICTIONS_RAW_TOPIC = "/predictions_raw"
TRACK_SCHEMA_NAME = "xtrack.TrackFrame"
PREDICTION_SCHEMA_NAME = "xtrack.PredictionSet"
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
META_FILE = "xtrack"
META_RECORDING = "xtrack.recording"
#: message fields that are not per-object: one per (recording, frame) / per prediction
TRACK_KEYS = (S.RECORDING_ID, S.FRAME, S.T_S)
OBJECT_COLUMNS: tuple[S.Column, ...] = tuple(c for c in S.TRACKS if c.name not in TRACK_KEYS)
PRED_KEYS = (S.RECORDING_ID, S.TRACK_ID, S.T0_FRAME, S.MODEL)


def json_type(dtype) -> dict:
    if dtype == pl.String:
        return {"type": "string"}
    if dtype == pl.Boolean:
        return {"type": "boolean"}
    return {"type": "integer"} if dtype.is_integer() else {"type": "number"}


def json_property(c: S.Column) -> dict:
    t = json_type(c.dtype)
    if c.nullable:
        t = {"type": [t["type"], "null"]}
    return {**t, "description": f"{c.doc}" + (f" [{c.unit}]" if c.unit else "")}


TRACK_FRAME_SCHEMA: dict = {
    "title": TRACK_SCHEMA_NAME,
    "description": "All vehicles of one recording at one frame (xtrack canonical tracks columns)",
    "type": "object",
    "properties": {
        **{c.name: json_property(c) for c in S.TRACKS if c.name in TRACK_KEYS},
        "objects": {
            "type": "array",
            "items": {"type": "object", "properties": {c.name: json_property(c) for c in OBJECT_COLUMNS}},
        },
    },
    "required": [*TRACK_KEYS, "objects"],
}

PREDICTION_SET_SCHEMA: dict = {
    "title": PREDICTION_SCHEMA_NAME,
    "description": "One predicted trajectory (xtrack predictions columns)",
    "type": "object",
    "properties": {
        **{c.name: json_property(c) for c in S.PREDICTIONS if c.name in PRED_KEYS},
        "rows": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    c.name: json_property(c)
                    for c in S.PREDICTIONS + S.PREDICTIONS_OPTIONAL
                    if c.name not in PRED_KEYS
                },
            },
        },
    },
    "required": [*PRED_KEYS, "rows"],
}
