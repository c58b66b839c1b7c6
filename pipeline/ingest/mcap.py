"""``mcap`` ingest adapter: reads xtrack's mcap log (layout: ``pipeline.mcap_layout``) back into the
canonical tracks table, bit for bit, and its predictions (``read_predictions``)."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path

import polars as pl

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io import check_file
from xtrack.pipeline.mcap_layout import (
    META_RECORDING,
    OBJECT_COLUMNS,
    PRED_KEYS,
    PREDICTION_SCHEMA_NAME,
    PREDICTIONS_RAW_TOPIC,
    TRACK_KEYS,
    TRACK_SCHEMA_NAME,
    TRACKS_TOPIC,
)
from xtrack.pipeline.schema import RecordingMeta


class _Log:
    """What one mcap file holds for xtrack: raw message bytes per kind and the metadata records."""

    def __init__(self) -> None:
        self.tracks: list[bytes] = []
        self.predictions: list[tuple[bytes, list[str]]] = []
        self.recordings: dict[str, RecordingMeta] = {}


def _check(path: Path) -> None:
    if path.is_dir():
        raise InputError(path, "is a directory, expected an .mcap file")
    check_file(path)


#: largest decompressed chunk accepted (xtrack writes 1 MiB chunks; the mcap default is 1 MiB too)
MAX_CHUNK_BYTES = 256 << 20
#: memory a kept message byte costs until the table is built (the bytes, the JSON parse, the frame)
_KEPT_BYTES_FACTOR = 4


def _chunk_records(chunk, path: Path) -> list:
    """The records of one chunk, decompressed to at most its declared ``uncompressed_size`` (checked against
    :data:`MAX_CHUNK_BYTES` first: a crafted size never allocates) and CRC-checked."""
    import zlib
    from dataclasses import replace

    from mcap.stream_reader import breakup_chunk

    n = chunk.uncompressed_size
    if n > MAX_CHUNK_BYTES:
        raise InputError(path, f"an mcap chunk declares {n} bytes uncompressed (more than {MAX_CHUNK_BYTES}); "
                               "not an xtrack log, refusing to decompress it")
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)).read(n + 1)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=n + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise InputError(path, f"mcap chunk compression {chunk.compression!r} is not supported")
    if len(data) != n:
        raise InputError(path, f"an mcap chunk decompresses to another size than it declares ({n} bytes): corrupt")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise InputError(path, "an mcap chunk fails its CRC check: the file is corrupt")
    return breakup_chunk(replace(chunk, compression="", data=data), validate_crc=False)


def _load(path: Path, want_tracks: bool, want_predictions: bool) -> _Log:
    """Stream the file once (record by record; CRCs of the chunks and of the data section checked),
    keeping only the message bytes asked for; InputError for anything damaged, crafted or too large."""
    from mcap.records import Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    from xtrack.pipeline.io import check_memory

    path = Path(path)
    _check(path)
    log = _Log()
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, dict]] = {}
    kept = 0
    try:
        with open(path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True, emit_chunks=True,
                                  record_size_limit=max(1 << 20, path.stat().st_size))
            for rec in reader.records:
                for r in _chunk_records(rec, path) if isinstance(rec, Chunk) else (rec,):
                    if isinstance(r, Schema):
                        schemas[r.id] = r.name
                    elif isinstance(r, Channel):
                        channels[r.id] = (r.topic, schemas.get(r.schema_id, ""), r.metadata)
                    elif isinstance(r, Message):
                        topic, name, meta = channels.get(r.channel_id, ("", "", {}))
                        if want_tracks and name == TRACK_SCHEMA_NAME and topic.startswith(TRACKS_TOPIC):
                            log.tracks.append(r.data)
                        elif want_predictions and name == PREDICTION_SCHEMA_NAME:
                            log.predictions.append((r.data, json.loads(meta.get("columns", "[]"))))
                        else:
                            continue
                        kept += len(r.data)
                        if kept > (64 << 20) and kept % (64 << 20) < len(r.data):  # every 64 MiB kept
                            check_memory(path, kept * _KEPT_BYTES_FACTOR, "the mcap log's messages")
                    elif isinstance(r, Metadata) and r.name == META_RECORDING:
                        try:
                            m = RecordingMeta.from_json(json.loads(r.metadata["meta"]))
                        except (KeyError, ValueError, TypeError) as e:
                            raise InputError(path, f"{META_RECORDING} metadata: {e}") from None
                        log.recordings[m.recording_id] = m
        check_memory(path, kept * _KEPT_BYTES_FACTOR, "the mcap log's messages")
    except InputError:
        raise
    except Exception as e:  # the mcap library raises many types (McapError, CRCValidationError, struct.error, ...)
        detail = f"{type(e).__name__}: {e}"[:200]
        raise InputError(path, f"truncated or corrupt mcap: {detail}") from None
    return log


def _decode(path: Path, blobs: list[bytes], schema: dict, what: str) -> pl.DataFrame:
    """Parse JSON messages into one frame with ``schema`` (polars' parser is exact for shortest-repr floats)."""
    try:
        return pl.read_json(io.BytesIO(b"[" + b",".join(blobs) + b"]"), schema=schema)
    except Exception as e:  # polars' ComputeError / SchemaError for malformed JSON
        raise InputError(path, f"corrupt {what} message in mcap: {type(e).__name__}") from None


def read_tracks(path: str | Path, sort: bool = True) -> tuple[pl.DataFrame, dict[str, RecordingMeta]]:
    """The whole canonical TRACKS table of an xtrack mcap, sorted (recording_id, track_id, frame) (``sort``
    False: in message order, as ``read`` yields it for the dispatcher's frame-order check), and its metas."""
    path = Path(path)
    log = _load(path, want_tracks=True, want_predictions=False)
    if not log.tracks:
        raise InputError(path, f"no {TRACKS_TOPIC} messages (not an xtrack mcap log)")
    obj = pl.Struct({c.name: c.dtype for c in OBJECT_COLUMNS})
    schema = {**{c.name: c.dtype for c in S.TRACKS if c.name in TRACK_KEYS}, "objects": pl.List(obj)}
    frames = _decode(path, log.tracks, schema, TRACKS_TOPIC)
    df = frames.explode("objects").filter(pl.col("objects").is_not_null()).unnest("objects")
    df = S.conform(df, S.TRACKS)
    if sort:
        df = df.sort(S.RECORDING_ID, S.TRACK_ID, S.FRAME)
    missing = sorted(set(df[S.RECORDING_ID].unique().to_list()) - set(log.recordings))
    if missing:
        raise InputError(path, f"no {META_RECORDING} metadata for recording(s) {', '.join(missing[:3])}")
    return df, log.recordings


def read_predictions(path: str | Path) -> pl.DataFrame:
    """schema.PREDICTIONS rows (+ the optional columns present) stored in an xtrack mcap; empty if none."""
    path = Path(path)
    log = _load(path, want_tracks=False, want_predictions=True)
    cols = [
        c for c in S.PREDICTIONS + S.PREDICTIONS_OPTIONAL if any(c.name in cs for _, cs in log.predictions)
    ]
    cols = list(S.PREDICTIONS) + [c for c in cols if c not in S.PREDICTIONS]
    if not log.predictions:
        return pl.DataFrame(schema=S.polars_schema(tuple(cols)))
    row = pl.Struct({c.name: c.dtype for c in cols if c.name not in PRED_KEYS})
    schema = {**{c.name: c.dtype for c in S.PREDICTIONS if c.name in PRED_KEYS}, "rows": pl.List(row)}
    df = _decode(path, [b for b, _ in log.predictions], schema, PREDICTIONS_RAW_TOPIC)
    df = df.explode("rows").filter(pl.col("rows").is_not_null()).unnest("rows")
    return S.conform(df, tuple(cols)).sort(S.MODEL, S.RECORDING_ID, S.TRACK_ID, S.T0_FRAME, S.MODE, S.STEP)


# ----------------------------------------------------------------------------------------------------
# ingest adapter
def discover(source: Path) -> list[Path]:
    """The mcap file itself, or every ``*.mcap`` in a folder (sorted)."""
    source = Path(source)
    if not source.exists():
        raise InputError(source, "not found")
    if source.is_file():
        return [source]
    files = sorted(source.glob("*.mcap"))
    if not files:
        raise InputError(source, "no *.mcap files in this folder")
    return files


def read(unit: Path, **opts) -> Iterator[tuple[pl.DataFrame, RecordingMeta]]:
    """Yield each recording of an xtrack mcap log as a canonical TRACKS frame with its RecordingMeta."""
    df, metas = read_tracks(unit, sort=False)
    for (rec_id,), part in df.partition_by(S.RECORDING_ID, maintain_order=True, as_dict=True).items():
        yield part, metas[rec_id]
