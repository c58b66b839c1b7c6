"""``xtrack export-mcap``: a tracks table (+ predictions) -> xtrack's Foxglove-readable mcap log.

The layout is defined in ``pipeline.mcap_layout``: the exact data on ``/tracks`` and ``/predictions_raw``
(read back by ``pipeline.ingest.mcap``), and ``foxglove.SceneUpdate`` channels for Foxglove's 3D panel
(``/scene/<recording>``: vehicles as cubes, lanes as line strips; ``/predictions/<model>``).
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.export.foxglove import (
    LINE_STRIP,
    LOG_NS,
    MSG,
    SCENE_UPDATE_SCHEMA,
    identity_pose,
    lanes_message,
    scene_entity,
    scene_messages,
    scene_update,
    seconds_to_ns,
)
from xtrack.pipeline.io import atomic_path, check_output
from xtrack.pipeline.mcap_layout import (
    FORMAT_VERSION,
    META_FILE,
    META_RECORDING,
    OBJECT_COLUMNS,
    PRED_KEYS,
    PREDICTION_SCHEMA_NAME,
    PREDICTION_SET_SCHEMA,
    PREDICTIONS_RAW_TOPIC,
    PREDICTIONS_TOPIC,
    SCENE_SCHEMA_NAME,
    SCENE_TOPIC,
    TRACK_FRAME_SCHEMA,
    TRACK_KEYS,
    TRACK_SCHEMA_NAME,
    TRACKS_TOPIC,
)
from xtrack.pipeline.schema import RecordingMeta

_CHANNEL = "_channel"


def _track_messages(df: pl.DataFrame) -> pl.DataFrame:
    """(recording_id, log_time ns, data) per (recording, frame)."""
    objects = pl.struct([c.name for c in OBJECT_COLUMNS])
    g = (
        df.sort(S.RECORDING_ID, S.FRAME, S.TRACK_ID)
        .group_by(S.RECORDING_ID, S.FRAME, maintain_order=True)
        .agg(pl.col(S.T_S).first(), pl.col(S.T_S).n_unique().alias("_n_t"), objects.alias("objects"))
    )
    return g.select(
        S.RECORDING_ID,
        S.FRAME,
        seconds_to_ns(pl.col(S.T_S)).alias(LOG_NS),
        pl.struct(*TRACK_KEYS, "objects").struct.json_encode().alias(MSG),
        "_n_t",
    )



def _prediction_columns(pred: pl.DataFrame) -> list[S.Column]:
    return list(S.PREDICTIONS) + [c for c in S.PREDICTIONS_OPTIONAL if c.name in pred.columns]


def _prediction_messages(pred: pl.DataFrame, tracks: pl.DataFrame, recordings: dict[str, RecordingMeta]):
    """(raw, scene) message frames with columns model, log_time ns, data."""
    cols = _prediction_columns(pred)
    pred = S.conform(pred, tuple(cols)).sort(S.MODEL, S.RECORDING_ID, S.TRACK_ID, S.T0_FRAME, S.MODE, S.STEP)
    # log at the t0 frame's time in the tracks; fall back to t0_frame / frame rate where t0 is not in the table
    t0 = tracks.select(
        S.RECORDING_ID, S.TRACK_ID, pl.col(S.FRAME).alias(S.T0_FRAME), pl.col(S.T_S).alias("_t0_s")
    )
    rate = pl.DataFrame(
        {S.RECORDING_ID: list(recordings), "_rate": [m.frame_rate_hz for m in recordings.values()]},
        schema={S.RECORDING_ID: pl.String, "_rate": pl.Float64},
    )
    pred = pred.join(t0, on=[S.RECORDING_ID, S.TRACK_ID, S.T0_FRAME], how="left").join(
        rate, on=S.RECORDING_ID, how="left"
    )
    pred = pred.with_columns(pl.coalesce("_t0_s", pl.col(S.T0_FRAME) / pl.col("_rate")).alias("_t0_s"))
    missing = pred.filter(pl.col("_t0_s").is_null())
    if missing.height:
        r = missing.row(0, named=True)
        raise InputError(None, f"predictions: recording {r[S.RECORDING_ID]!r} is not in the tracks")
    row_cols = [c.name for c in cols if c.name not in PRED_KEYS]
    g = pred.group_by(*PRED_KEYS, maintain_order=True).agg(
        pl.col("_t0_s").first(),
        pl.col(S.T_S).max().alias("_horizon_s"),
        pl.struct(row_cols).alias("rows"),
    )
    ns = seconds_to_ns(pl.col("_t0_s"))
    raw = g.select(
        S.MODEL, ns.alias(LOG_NS), pl.struct(*PRED_KEYS, "rows").struct.json_encode().alias(MSG)
    )

    # one LINE_STRIP per mode; its opacity and thickness follow the mode's probability (a single-mode
    # model's probability-1 line: opaque, 0.3 m)
    one = pl.lit(1.0)
    prob = pl.col(S.MODE_PROB)
    per_mode = pred.group_by(*PRED_KEYS, S.MODE, maintain_order=True).agg(
        prob.first(),
        pl.struct(pl.col(S.X_M).alias("x"), pl.col(S.Y_M).alias("y"), pl.lit(0.2).alias("z")).alias("_points"),
    )
    line = pl.struct(
        pl.lit(LINE_STRIP).alias("type"),
        identity_pose(pl.lit(0.0), pl.lit(0.0), 0.0, pl.lit(0.0), one).alias("pose"),
        (0.1 + 0.2 * prob).alias("thickness"),
        pl.lit(False).alias("scale_invariant"),
        pl.col("_points").alias("points"),
        pl.struct(
            pl.lit(1.0).alias("r"), pl.lit(0.1).alias("g"), pl.lit(0.6).alias("b"), (0.25 + 0.75 * prob).alias("a")
        ).alias("color"),
        pl.lit([], dtype=pl.List(pl.Struct({"_": pl.Int8}))).alias("colors"),
        pl.lit([], dtype=pl.List(pl.Int64)).alias("indices"),
    )
    lines = per_mode.group_by(*PRED_KEYS, maintain_order=True).agg(line.alias("_lines"))
    g = g.join(lines, on=list(PRED_KEYS), how="left", maintain_order="left")
    ident = pl.format("{}/{}", pl.col(S.RECORDING_ID), pl.col(S.TRACK_ID))
    ent = scene_entity(ns, ident, seconds_to_ns(pl.col("_horizon_s")), None, pl.col("_lines"))
    scene = (
        g.select(S.MODEL, S.RECORDING_ID, S.T0_FRAME, ns.alias(LOG_NS), ent.alias("_ent"))
        .group_by(S.MODEL, S.RECORDING_ID, S.T0_FRAME, maintain_order=True)
        .agg(pl.col(LOG_NS).first(), pl.col("_ent"))
        .select(S.MODEL, LOG_NS, scene_update(pl.col("_ent")).alias(MSG))
    )
    return raw, scene


LIBRARY = "xtrack"  # the mcap header's library field: how an existing log is recognised as ours


def written_by_xtrack(path: Path) -> bool:
    """True when ``path`` is an mcap log whose header names xtrack as the writing library."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return make_reader(f).get_header().library == LIBRARY
    except Exception:  # the mcap reader raises several types for foreign or damaged files
        return False


def check_out(out: str | Path, inputs=()) -> Path:
    """``io.check_output`` for an mcap log: absent, or a log xtrack wrote (its header says so)."""
    return check_output(out, "export-mcap", "mcap log", inputs=inputs, written_by=written_by_xtrack)


def write_mcap(
    df: pl.DataFrame,
    recordings: dict[str, RecordingMeta],
    out: str | Path,
    predictions: pl.DataFrame | None = None,
    *,
    source: str | Path | None = None,
) -> Path:
    """Write the tracks table ``df`` (schema.TRACKS columns; extra columns are ignored) as an mcap log at ``out``.

    recordings: RecordingMeta of every recording in ``df`` (stored as metadata records).
    predictions: optional schema.PREDICTIONS rows (source-frame x_m/y_m in metres).
    source: name used in error messages about ``df``. The file appears at ``out`` only when complete.
    """
    from mcap.writer import CompressionType, Writer  # heavy import only when writing

    check_out(out, inputs=[source] if source is not None else [])

    missing_cols = [c for c in S.required_names(S.TRACKS) if c not in df.columns]
    if missing_cols:
        raise InputError(source, f"not a tracks table: missing column(s) {', '.join(missing_cols)}")
    tracks = S.conform(df, S.TRACKS)
    if tracks.height == 0:
        raise InputError(source, "tracks table has no rows")
    rec_ids = sorted(tracks[S.RECORDING_ID].unique().to_list())
    unknown = [r for r in rec_ids if r not in recordings]
    if unknown:
        raise InputError(source, f"no recording metadata for {', '.join(map(repr, unknown[:3]))}")
    if (tracks[S.T_S] < 0).any() or tracks[S.T_S].is_nan().any():
        raise InputError(source, "t_s must be finite and >= 0 for mcap log times")

    msgs = _track_messages(tracks)
    bad_t = msgs.filter(pl.col("_n_t") > 1)
    if bad_t.height:
        r = bad_t.row(0, named=True)
        raise InputError(
            source, f"t_s differs between vehicles at recording {r[S.RECORDING_ID]!r} frame {r[S.FRAME]}"
        )
    scene = scene_messages(tracks)
    raw = pred_scene = None
    if predictions is not None and predictions.height:
        miss = [c for c in S.names(S.PREDICTIONS) if c not in predictions.columns]
        if miss:
            raise InputError(None, f"not a predictions table: missing column(s) {', '.join(miss)}")
        raw, pred_scene = _prediction_messages(predictions, tracks, recordings)

    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        sid_track = w.register_schema(
            TRACK_SCHEMA_NAME, "jsonschema", json.dumps(TRACK_FRAME_SCHEMA).encode()
        )
        sid_scene = w.register_schema(
            SCENE_SCHEMA_NAME, "jsonschema", json.dumps(SCENE_UPDATE_SCHEMA).encode()
        )
        ch_track = {
            r: w.register_channel(f"{TRACKS_TOPIC}/{r}", "json", sid_track, {"recording_id": r})
            for r in rec_ids
        }
        ch_scene = {
            r: w.register_channel(f"{SCENE_TOPIC}/{r}", "json", sid_scene, {"recording_id": r})
            for r in rec_ids
        }

        # the lanes entity goes first on each recording's scene channel (order key 0 < vehicles' 1)
        first = msgs.group_by(S.RECORDING_ID).agg(pl.col(LOG_NS).min())
        lanes = pl.DataFrame(
            {
                _CHANNEL: [ch_scene[r] for r in first[S.RECORDING_ID]],
                LOG_NS: first[LOG_NS],
                MSG: [lanes_message(recordings[r], t) for r, t in first.iter_rows()],
            },
            schema={_CHANNEL: pl.Int64, LOG_NS: pl.Int64, MSG: pl.String},
        ).with_columns(pl.lit(0).alias("_order"))
        parts = [
            lanes,
            msgs.select(
                pl.col(S.RECORDING_ID).replace_strict(ch_track, return_dtype=pl.Int64).alias(_CHANNEL),
                LOG_NS,
                MSG,
                pl.lit(1).alias("_order"),
            ),
            scene.select(
                pl.col(S.RECORDING_ID).replace_strict(ch_scene, return_dtype=pl.Int64).alias(_CHANNEL),
                LOG_NS,
                MSG,
                pl.lit(1).alias("_order"),
            ),
        ]
        if raw is not None:
            models = sorted(raw[S.MODEL].unique().to_list())
            sid_pred = w.register_schema(
                PREDICTION_SCHEMA_NAME, "jsonschema", json.dumps(PREDICTION_SET_SCHEMA).encode()
            )
            cols = [c.name for c in _prediction_columns(predictions)]
            ch_raw = {
                m: w.register_channel(
                    f"{PREDICTIONS_RAW_TOPIC}/{m}",
                    "json",
                    sid_pred,
                    {"model": m, "columns": json.dumps(cols)},
                )
                for m in models
            }
            ch_pred = {
                m: w.register_channel(f"{PREDICTIONS_TOPIC}/{m}", "json", sid_scene, {"model": m})
                for m in models
            }
            for frame, chans in ((raw, ch_raw), (pred_scene, ch_pred)):
                parts.append(
                    frame.select(
                        pl.col(S.MODEL).replace_strict(chans, return_dtype=pl.Int64).alias(_CHANNEL),
                        LOG_NS,
                        MSG,
                        pl.lit(2).alias("_order"),
                    )
                )
        allmsg = pl.concat([p.cast({"_order": pl.Int32}) for p in parts]).sort(
            LOG_NS, "_order", _CHANNEL, maintain_order=True
        )
        seq: dict[int, int] = {}
        for cid, t, data, _o in allmsg.iter_rows():  # one call per message: the mcap writer has no bulk API
            seq[cid] = seq.get(cid, -1) + 1
            w.add_message(cid, log_time=t, data=data.encode(), publish_time=t, sequence=seq[cid])
        w.add_metadata(META_FILE, {"format": "xtrack-mcap", "version": FORMAT_VERSION})
        for r in rec_ids:
            w.add_metadata(META_RECORDING, {"recording_id": r, "meta": json.dumps(recordings[r].to_json())})
        w.finish()
    return Path(out)

