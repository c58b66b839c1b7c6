"""Spool: how process-pool workers hand large frames to the parent. Pickling a highD recording's frame
through the pool's pipe costs ~0.3 s each way (polars) and copies it twice; an uncompressed Arrow IPC file
in shared memory costs one memcpy to write and nothing to read (the parent memory-maps it)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pyarrow as pa

from xtrack.pipeline.io.temps import scratch_dir


@contextlib.contextmanager
def spool_dir(owner: str | Path | None = None) -> Iterator[Path]:
    """A temporary folder for spool files (in /dev/shm when possible) serving output ``owner``; removed on
    exit. Its name carries ``owner``'s tag and this process's pid; only this process reads its files."""
    with scratch_dir(owner, "spool") as d:
        yield d


def spool_write(df: pl.DataFrame | pa.Table, folder: str | Path) -> Path:
    """Write a frame as an uncompressed Arrow IPC file under ``folder``; return its path."""
    table = df.to_arrow() if isinstance(df, pl.DataFrame) else df
    fd, name = tempfile.mkstemp(suffix=".arrow", dir=folder)
    with os.fdopen(fd, "wb") as f, pa.ipc.new_file(f, table.schema) as w:
        w.write_table(table)
    return Path(name)


def spool_read(path: str | Path) -> pa.Table:
    """The table of a spool file, memory-mapped (zero copy); the file is unlinked (the mapping lives on
    until the table is freed)."""
    with pa.memory_map(str(path), "r") as src:
        table = pa.ipc.open_file(src).read_all()
    os.unlink(path)
    return table
