"""The one runner of per-unit work: an ordered process pool, shared-memory spools and progress bars.

Every stage that works recording by recording (ingest: per source unit; derive, balance, window: per
recording) calls :func:`map_ordered`; training and the other long loops take their bar from
:func:`progress`. Results come back **in job order** whatever the number of workers, so an output file
never depends on ``workers``.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import polars as pl
import pyarrow as pa
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from xtrack.pipeline import io

STDERR = Console(stderr=True)


def progress(label_field: bool = True, extra: Iterable[str] = (), enabled: bool = True,
             transient: bool = True) -> Progress:
    """A rich progress bar on stderr: description, bar, done/total, ``extra`` columns, elapsed time.

    ``extra``: rich format strings of task fields, e.g. ``"loss {task.fields[loss]:.4f}"``. Transient bars
    vanish when done (a stage's summary line replaces them; an error leaves only the error line).
    """
    cols = [TextColumn("[bold]{task.description}")] if label_field else []
    cols += [BarColumn(), MofNCompleteColumn(), *(TextColumn(e) for e in extra), TimeElapsedColumn()]
    return Progress(*cols, console=STDERR, disable=not enabled, transient=transient)


@contextlib.contextmanager
def worker_threads(workers: int) -> Iterator[None]:
    """While open, processes started from here get ``POLARS_MAX_THREADS`` = cores / workers.

    A spawn pool starts its workers on demand (at ``submit``), so the variable must stay set for the
    pool's whole life, not just while it is constructed; this process's own polars thread pool is already
    initialised and unaffected. An explicit ``POLARS_MAX_THREADS`` of the user's is left alone.
    """
    if "POLARS_MAX_THREADS" in os.environ or workers <= 1:
        yield
        return
    os.environ["POLARS_MAX_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))
    try:
        yield
    finally:
        os.environ.pop("POLARS_MAX_THREADS", None)


# ----------------------------------------------------------------------------------------------------
# Frames in a worker's result travel as spool files (``io.spool_write``), not through the pool's pipe:
# pickling a highD recording's frame costs ~0.3 s each way and copies it twice.
@dataclass(frozen=True)
class _SpoolFile:
    path: Path
    polars: bool  # the job returned a polars frame (else an Arrow table)


class _Spooled:
    """Wrap a job so that, in a pool worker, the frames in its result travel as spool files."""

    def __init__(self, fn: Callable, folder: str):
        self.fn, self.folder = fn, folder

    def __call__(self, *args):
        return _to_spool(self.fn(*args), self.folder)


def _to_spool(r, folder: str):
    if isinstance(r, (pl.DataFrame, pa.Table)):
        return _SpoolFile(io.spool_write(r, folder), isinstance(r, pl.DataFrame))
    if isinstance(r, (tuple, list)):
        return type(r)(_to_spool(x, folder) for x in r)
    return r


def _from_spool(r):
    if isinstance(r, _SpoolFile):
        table = io.spool_read(r.path)
        return pl.from_arrow(table) if r.polars else table
    if isinstance(r, (tuple, list)):
        return type(r)(_from_spool(x) for x in r)
    return r


def _watch_parent(parent_pid: int) -> None:
    """Pool-worker initializer: exit as soon as the parent process is gone.

    A worker of a parent killed with SIGKILL would otherwise finish its job and wait on the dead pool's
    queue (measured: 40+ s). Polling ``getppid`` (the worker is re-parented when its parent dies) is
    portable, and unlike ``PR_SET_PDEATHSIG`` it does not fire when merely the *thread* that started the
    worker ends.
    """
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(_WATCH_S)
        os._exit(1)  # nothing of the worker is worth keeping: the parent that would read it is gone

    threading.Thread(target=watch, name="xtrack-parent-watch", daemon=True).start()


_WATCH_S = 0.2  # how often a pool worker checks that its parent is alive


def map_ordered(fn: Callable, jobs: list[tuple], workers: int, label: str, bar: bool = True,
                owner: str | Path | None = None) -> Iterator:
    """Yield ``fn(*job)`` for each job **in job order**, with a progress bar on stderr.

    ``workers > 1`` runs jobs in a spawn process pool (``fn`` and its arguments must be picklable; spawn,
    not fork: forking a process whose polars thread pool is running can deadlock). Polars frames and Arrow
    tables in a worker's result (the result itself, or items of result tuples / lists, nested) come back
    through shared-memory Arrow IPC files; at most ``workers + 1`` results are pending, so memory stays
    bounded by a few units however fast the workers run ahead of the consumer. An exception of a job is
    raised here, in job order (``InputError`` pickles with its path and problem).

    ``owner``: the output path the results go to; it tags the spool folder, so a later run for the same
    output removes the spool a killed run left (``io.remove_stale_temps``). Workers exit within
    ``_WATCH_S`` of their parent's death (a worker still starting up, within ``_WATCH_S`` of its initializer).
    """
    with progress(enabled=bar and len(jobs) > 1) as prog:
        task = prog.add_task(label, total=len(jobs))
        if workers <= 1 or len(jobs) <= 1:
            for j in jobs:
                r = fn(*j)
                prog.advance(task)
                yield r
            return
        with worker_threads(workers), io.spool_dir(owner) as spool, ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn"),
            initializer=_watch_parent, initargs=(os.getpid(),),
        ) as ex:
            job = _Spooled(fn, str(spool))
            pending: deque[Future] = deque()
            it = iter(jobs)
            try:
                for j in it:
                    pending.append(ex.submit(job, *j))
                    if len(pending) > workers:
                        break
                while pending:
                    r = pending.popleft().result()
                    nxt = next(it, None)
                    if nxt is not None:
                        pending.append(ex.submit(job, *nxt))
                    prog.advance(task)
                    yield _from_spool(r)
            finally:
                for f in pending:
                    f.cancel()
