"""Reading an artifact: its footer, its ``xtrack`` metadata (structure and numbers checked), its columns
and its table.

:func:`read_meta` reads the footer's key-value store, which holds the metadata of every writer of
``io.parquet``: the schema metadata and the deferred metadata a ``ParquetStreamWriter(out, None)`` adds when
it closes. The deferred kind is not inside the embedded Arrow schema, so read it with ``read_meta`` (or
``pq.read_metadata(path).metadata``), not ``pq.read_schema(path).metadata``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq

from xtrack.pipeline import schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io.nodes import check_file
from xtrack.pipeline.io.parquet import META_KEY
from xtrack.pipeline.schema import RecordingMeta


def read_meta(path: str | Path) -> dict:
    """The ``xtrack`` metadata of a Parquet artifact ({} if it has none)."""
    path = Path(path)
    check_file(path)
    try:
        # the footer's key-value store: it holds the schema metadata and any deferred metadata
        md = pq.read_metadata(path).metadata or {}
    except Exception as e:  # pyarrow raises several types for non-Parquet input
        raise InputError(path, f"not a readable Parquet file ({type(e).__name__})") from None
    raw = md.get(META_KEY)
    if not raw:
        return {}
    return _checked_meta(path, raw)


_RATE_LO, _RATE_HI = schema.FRAME_RATE_RANGE_HZ
#: numbers the stages read back from an artifact's metadata (or its ``config``): (type, lower bound, upper
#: bound); a model step's rate and duration within the frame rates every source is held to
_META_NUMBERS: dict[str, tuple[type | tuple[type, ...], float, float]] = {
    "t_hist": (int, 1, math.inf), "t_fut": (int, 1, math.inf), "layers": (int, 1, math.inf),
    "heads": (int, 1, math.inf), "slots": (int, 1, math.inf),
    "dt_s": ((int, float), (1 - 1e-9) / _RATE_HI, (1 + 1e-9) / _RATE_LO),
    "rate_hz": ((int, float), _RATE_LO * (1 - 1e-9), _RATE_HI * (1 + 1e-9)),
    "history_s": ((int, float), 1e-9, math.inf), "future_s": ((int, float), 1e-9, math.inf),
    "stride_s": ((int, float), 1e-9, math.inf), "segment_s": ((int, float), 1e-9, math.inf),
}


def _checked_meta(path: Path, raw: bytes) -> dict:
    """The metadata JSON of an artifact, its structure checked: a file made or edited elsewhere may hold
    anything under the ``xtrack`` key (InputError naming the file, never a traceback later)."""
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise InputError(path, "its xtrack metadata is not valid JSON (damaged, or not written by xtrack)") from None
    if not isinstance(meta, dict):
        raise InputError(path, f"its xtrack metadata is a JSON {type(meta).__name__}, not an object (damaged, or "
                               "not written by xtrack)")
    for key, types in (("stage", str), ("config", dict), ("inputs", dict), ("recordings", dict)):
        if key in meta and not isinstance(meta[key], types):
            raise InputError(path, f"its xtrack metadata {key!r} is a {type(meta[key]).__name__}, expected a "
                                   f"{types.__name__} (damaged, or not written by xtrack)")
    for where, d in (("", meta), ("config ", meta.get("config") or {})):
        for key, (kind, lo, hi) in _META_NUMBERS.items():
            if key not in d:
                continue
            v = d[key]
            ok = (not isinstance(v, bool) and isinstance(v, kind) and (kind is int or math.isfinite(v))
                  and lo <= v <= hi)
            if not ok:
                within = f">= {lo:g}" if hi == math.inf else f"in {lo:.4g}..{hi:.4g}"
                raise InputError(path, f"its xtrack metadata {where}{key!r} is {v!r}, expected a "
                                       f"{'whole' if kind is int else 'finite'} number {within} (damaged, or not "
                                       "written by xtrack)")
    shapes = meta.get("array_shapes")
    if "array_shapes" in meta and not (isinstance(shapes, dict) and all(
            isinstance(v, list) and all(isinstance(n, int) and not isinstance(n, bool) and 0 < n < 1 << 31 for n in v)
            for v in shapes.values())):
        raise InputError(path, "its xtrack metadata 'array_shapes' is not a map of shapes (damaged, or not written "
                               "by xtrack)")
    for rec_id, rec in (meta.get("recordings") or {}).items():
        why = schema.recording_meta_problem(rec)
        if why is None and rec["recording_id"] != rec_id:
            why = f"recording {rec_id!r} is described as {rec['recording_id']!r}"
        if why is not None:
            raise InputError(path, f"invalid xtrack metadata: {why}")
    return meta


def read_parquet(
    path: str | Path, columns: list[str] | None = None, required: list[str] | None = None, what: str = "table"
) -> tuple[pl.DataFrame, dict]:
    """Read an artifact and its metadata; ``required`` columns missing -> InputError naming them."""
    path = Path(path)
    meta = read_meta(path)
    names = pq.read_schema(path).names
    need = list(required or []) + [c for c in (columns or []) if c not in (required or [])]
    missing = [c for c in need if c not in names]
    if missing:
        raise InputError(path, f"not a valid {what}: missing column(s) {', '.join(missing)}")
    try:
        df = pl.read_parquet(path, columns=columns)
    except FileNotFoundError:
        raise InputError(path, "file not found (deleted while xtrack read it?)") from None
    return df, meta


def recordings(meta: dict) -> dict[str, RecordingMeta]:
    return {k: RecordingMeta.from_json(v) for k, v in meta.get("recordings", {}).items()}


def parquet_stage(path: str | Path) -> str | None:
    """The ``stage`` in a Parquet file's xtrack metadata; None for anything else (not Parquet, no metadata)."""
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"PAR1":
                return None
        return read_meta(path).get("stage")
    except (OSError, InputError, ValueError):
        return None



def check_columns(path: Path, need: list[str], what: str) -> None:
    """InputError naming the columns of ``need`` that the Parquet file at ``path`` lacks."""
    have = set(pq.read_schema(path).names)
    missing = [c for c in need if c not in have]
    if missing:
        raise InputError(path, f"not a valid {what}: missing column(s) {', '.join(missing)}")


def num_rows(path: Path) -> int:
    return parquet_metadata(path).num_rows


def parquet_metadata(path: str | Path) -> pq.FileMetaData:
    """The Parquet footer of ``path``; InputError naming the file when it cannot be read (gone mid-run)."""
    try:
        return pq.ParquetFile(path).metadata
    except FileNotFoundError:
        raise InputError(path, "file not found (deleted while xtrack read it?)") from None
    except OSError as e:
        raise InputError(path, f"cannot be read ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
