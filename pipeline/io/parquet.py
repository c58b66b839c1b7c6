"""The Parquet writers of every xtrack artifact: one frame (:func:`write_parquet`) or a stream of frames
(:class:`ParquetStreamWriter`), atomic (:func:`~xtrack.pipeline.io.atomic.atomic_path`), with JSON metadata.

Metadata lives in the Parquet key-value store under the key ``xtrack`` as one JSON object::

    {"stage": "ingest", "config": {...}, "recordings": {rec_id: RecordingMeta.to_json()},
     "inputs": {...content hashes...}, ...stage-specific keys...}

It is the schema metadata (``write_parquet``, ``ParquetStreamWriter`` given its metadata up front) or the
deferred metadata a ``ParquetStreamWriter(out, None)`` adds when it closes (ingest: the recordings are only
known once every unit was read); ``io.readers.read_meta`` reads both.
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io.atomic import atomic_path

META_KEY = b"xtrack"


def _meta_json(meta: dict) -> str:
    return json.dumps(meta, sort_keys=True)


def _with_meta(schema: pa.Schema, meta: dict) -> pa.Schema:
    md = dict(schema.metadata or {})
    md[META_KEY] = _meta_json(meta).encode()
    return schema.with_metadata(md)


def write_parquet(df: pl.DataFrame, out: str | Path, meta: dict, row_group_size: int = 256_000) -> Path:
    """Write ``df`` with ``meta`` atomically. Deterministic: same frame + meta give the same bytes."""
    table = df.to_arrow()
    table = table.replace_schema_metadata(_with_meta(table.schema, meta).metadata)
    with atomic_path(out) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=row_group_size)
    return Path(out)


def dictionary_columns(schema: pa.Schema) -> list[str]:
    """Parquet leaf paths of ``schema`` worth dictionary-encoding: every one but the float leaves.

    Measured trajectories (positions, speeds, smoothed derivatives) almost never repeat a value, so the
    writer's dictionary attempt on a float column fills a dictionary page, gives up and re-encodes the
    chunk PLAIN: on a derived recording (28 columns, 334k rows) that is two thirds of the write time and the
    result is larger. Ids, frames, classes, lanes and flags do repeat and keep their dictionaries.
    """
    buf = pa.BufferOutputStream()
    pq.write_table(schema.empty_table(), buf)  # a 0-row file: the exact Parquet leaf paths and types
    pschema = pq.ParquetFile(pa.BufferReader(buf.getvalue())).schema
    return [c.path for c in (pschema.column(i) for i in range(len(pschema)))
            if c.physical_type not in ("FLOAT", "DOUBLE")]


class ParquetStreamWriter:
    """Append one frame at a time (e.g. per recording) into one Parquet file, atomically.

    Use as a context manager; the file appears at ``out`` only when the block exits without error.
    The schema comes from the first frame written; later frames are cast to it. Frames may be polars
    frames or Arrow tables; each is written as its own row group(s) of at most ``row_group_size`` rows
    (so a per-recording stream has recording-aligned row groups), zstd, no dictionary on float columns
    (:func:`dictionary_columns`). The bytes depend only on the rows written, not on how the frames were
    chunked in memory.

    ``meta=None`` defers the metadata: it must then be given with :meth:`set_meta` before the block ends
    (e.g. when it is only complete once every row was read) and is stored in the Parquet footer's
    key-value metadata, where :func:`read_meta` reads it.
    """

    def __init__(self, out: str | Path, meta: dict | None, row_group_size: int = 256_000):
        self.out = Path(out)
        self.meta = meta
        self.row_group_size = row_group_size
        self._deferred = meta is None
        self._ctx = atomic_path(self.out)
        self._writer: pq.ParquetWriter | None = None
        self._schema: pa.Schema | None = None
        self.rows = 0

    def __enter__(self) -> ParquetStreamWriter:
        self._tmp = self._ctx.__enter__()
        return self

    def write(self, df: pl.DataFrame | pa.Table) -> None:
        table = df.to_arrow() if isinstance(df, pl.DataFrame) else df
        if self._writer is None:
            self._schema = table.schema if self._deferred else _with_meta(table.schema, self.meta)
            self._writer = pq.ParquetWriter(self._tmp, self._schema, compression="zstd",
                                            use_dictionary=dictionary_columns(self._schema))
        # one chunk per column: page boundaries then do not depend on how the frame was assembled
        # (directly in this process, or memory-mapped from a worker's spool file). The cast only where a
        # type differs (the writer ignores schema metadata): a no-op cast still copies every column and
        # imports pyarrow.compute (~0.1 CPU s per process)
        if not table.schema.equals(self._schema, check_metadata=False):
            table = table.cast(self._schema)
        table = table.combine_chunks()
        self._writer.write_table(table, row_group_size=self.row_group_size)
        self.rows += table.num_rows

    def set_meta(self, meta: dict) -> None:
        """Replace the metadata: any time for a deferred writer (``meta=None``), else before the first write."""
        if self._writer is not None and not self._deferred:
            raise RuntimeError("metadata must be final before the first write")
        self.meta = meta

    def __exit__(self, et, ev, tb) -> bool:
        try:
            if self._writer is not None:
                if et is None and self._deferred:
                    if self.meta is None:
                        raise RuntimeError("deferred metadata was never set")
                    self._writer.add_key_value_metadata({META_KEY.decode(): _meta_json(self.meta)})
                self._writer.close()
            elif et is None:
                raise InputError(self.out, "nothing to write: no rows were produced")
        except BaseException as e:
            self._ctx.__exit__(type(e), e, e.__traceback__)
            raise
        self._ctx.__exit__(et, ev, tb)
        return False
