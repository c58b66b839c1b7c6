"""Guards on what a stage is about to hold: the memory a unit of work needs, NaN / inf in a table.

Memory: a small input can stand for a huge table (a 3.7 MB Parquet of 40 M constant rows, a 26 MB mcap
that decompresses to 25 GB). Stages estimate what a unit of work needs before they allocate it and refuse
what cannot fit (exit 2) instead of being killed (SIGABRT, MemoryError, the OOM killer).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import polars as pl

from xtrack.pipeline.errors import InputError


def memory_available() -> int:
    """Bytes this process may still allocate: the least of the system's available memory, the
    address-space and data limits (``ulimit -v`` / ``-d``) minus what the process uses, and its cgroup's
    limit minus the cgroup's usage."""
    import resource

    import psutil

    proc = psutil.Process().memory_info()
    avail = [psutil.virtual_memory().available]
    for lim, used in ((resource.RLIMIT_AS, proc.vms), (resource.RLIMIT_DATA, proc.rss)):
        soft = resource.getrlimit(lim)[0]
        if soft != resource.RLIM_INFINITY:
            avail.append(max(0, soft - used))
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        with contextlib.suppress(OSError, ValueError):
            limit = Path(limit_file).read_text().strip()
            if limit != "max" and int(limit) < 1 << 60:
                avail.append(max(0, int(limit) - int(Path(usage_file).read_text())))
                break
    return int(min(avail))


def check_memory(path: str | Path, need_bytes: float, what: str) -> None:
    """InputError naming ``path`` when ``what`` needs more memory than :func:`memory_available`."""
    avail = memory_available()
    if need_bytes > avail:
        raise InputError(path, f"{what} needs about {need_bytes / 2**30:.1f} GiB of memory and "
                               f"{avail / 2**30:.1f} GiB is available: refusing it rather than running out "
                               "of memory (split the input, or run where more memory is free)")

def refuse_non_finite(df: pl.DataFrame, path: str | Path, columns=None, ident=(), what: str = "") -> None:
    """InputError naming the file, the column and the first row (by ``ident``) when a float column of
    ``df`` (``columns``, default all) holds NaN or inf. Missing values (null) are not NaN: every xtrack
    writer stores "unknown" as null, so a NaN in an artifact was put there by something else."""
    cols = [c for c in (columns if columns is not None else df.columns)
            if c in df.columns and df.schema[c] in (pl.Float32, pl.Float64)]
    if not cols:
        return
    bad = df.select([(pl.col(c).is_nan() | pl.col(c).is_infinite()).any().alias(c) for c in cols]).row(0, named=True)
    for c in cols:
        if bad[c]:
            rows = df.filter(pl.col(c).is_nan() | pl.col(c).is_infinite())
            r = rows.row(0, named=True)
            who = ", ".join(f"{k} {r[k]}" for k in ident if k in r)
            raise InputError(path, f"{what}column {c} holds {rows.height} NaN / infinite value(s) ({r[c]}"
                                   f"{', first at ' + who if who else ''}): refusing it")
