"""Paired Parquet writer/reader for every xtrack artifact, with atomic writes and JSON metadata.

Metadata lives in the Parquet key-value store under the key ``xtrack`` as one JSON object::

    {"stage": "ingest", "config": {...}, "recordings": {rec_id: RecordingMeta.to_json()},
     "inputs": {...content hashes...}, ...stage-specific keys...}

Every write goes to a temporary file in the destination folder and is renamed into place only when it is
complete, so a failed stage never leaves a half-written artifact at ``--out``.

:func:`read_meta` reads the footer's key-value store, which holds the metadata of every writer here: the
schema metadata (``write_parquet``, ``ParquetStreamWriter`` given its metadata up front) and the deferred
metadata a ``ParquetStreamWriter(out, None)`` adds when it closes (ingest: the recordings are only known
once every unit was read). The deferred kind is not inside the embedded Arrow schema, so read it with
``read_meta`` (or ``pq.read_metadata(path).metadata``), not ``pq.read_schema(path).metadata``.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import math
import mmap
import os
import re
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from xtrack.pipeline import schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.schema import RecordingMeta

META_KEY = b"xtrack"


# ----------------------------------------------------------------------------------------------------
# Temporary files. Every temporary beside a target is named ``.<target name>.<pid>.<8 random>.tmp`` and every
# scratch folder (spools, SUMO's work folders) ``xtrack-<kind>-<target tag>-<pid>-<8 random>``: the owner's pid
# is in the name, so a later
# run of a stage can tell the leftovers of a killed process (pid no longer alive) from the temporaries of
# one still running, and removes only the former, and only those of its own target.
_RAND = r"[a-z0-9_]{8}"  # tempfile's random part: 8 of "abcdefghijklmnopqrstuvwxyz0123456789_"


def pid_alive(pid: int, since: float | None = None) -> bool:
    """True unless process ``pid`` is gone, a zombie, or (``since``: a time the owner was surely alive,
    e.g. the mtime of a file it wrote) a process started after ``since``: that pid was reused by another
    process, and the owner is gone. Another user's live process counts as alive."""
    import psutil

    if pid == os.getpid():
        return True
    try:
        proc = psutil.Process(pid)
        if proc.status() == psutil.STATUS_ZOMBIE:  # killed, never reaped: dead for our purpose
            return False
        return since is None or proc.create_time() <= since + 1.0  # (create_time has ~10 ms resolution)
    except psutil.NoSuchProcess:
        return False
    except (psutil.AccessDenied, OSError):
        return True


def _remove_path(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


_NAME_MAX = 255  # bytes of a file name (every Linux file system xtrack writes to)
_TEMP_EXTRA = 30  # bytes a temporary adds to its target's name: "." + "." + pid + "." + 8 random + ".tmp"


def temp_stem(name: str) -> str:
    """What a temporary of target ``name`` is called after its leading dot: the name itself, or, when
    ``.<name>.<pid>.<random>.tmp`` would pass the 255-byte limit of a file name, a prefix of the name
    and 8 hex digits of its hash (still one stem per target, so stale temporaries are still found)."""
    b = name.encode("utf-8", "surrogateescape")
    if len(b) + _TEMP_EXTRA <= _NAME_MAX:
        return name
    head = b[: _NAME_MAX - _TEMP_EXTRA - 9].decode("utf-8", "ignore")
    return f"{head}~{hashlib.blake2b(b, digest_size=4).hexdigest()}"


def remove_stale_temps(out: str | Path) -> list[Path]:
    """Remove the temporary files / folders of ``out`` (beside it) and the spool folders tagged with ``out``
    whose owner process is dead; return what was removed. Temporaries of live processes are kept."""
    out = Path(out)
    removed = []
    stem = temp_stem(out.name)
    pat = re.compile(rf"^\.{re.escape(stem)}\.(\d+)\.{_RAND}\.tmp$")
    if out.parent.is_dir():
        for p in out.parent.glob(f".{glob.escape(stem)}.*.tmp"):
            m = pat.match(p.name)
            if m and not pid_alive(int(m.group(1)), _mtime(p)):
                _remove_path(p)
                removed.append(p)
    for kind, base in SCRATCH_KINDS.items():
        spat = re.compile(rf"^xtrack-{kind}-{_target_tag(out)}-(\d+)-{_RAND}$")
        for p in Path(base()).glob(f"xtrack-{kind}-{_target_tag(out)}-*"):
            m = spat.match(p.name)
            if m and not pid_alive(int(m.group(1)), _mtime(p)):
                _remove_path(p)
                removed.append(p)
    return removed


def _mtime(p: Path) -> float | None:
    try:
        return os.lstat(p).st_mtime
    except OSError:
        return None


@contextlib.contextmanager
def atomic_path(out: str | Path, is_dir: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``out``; rename it onto ``out`` only if the block succeeds.

    ``out`` must be absent or a regular file (``is_dir``: absent or an empty directory): a rename never
    replaces a directory with content, a special file or a symbolic link (InputError, nothing written).
    Stale temporaries of ``out`` left by killed processes are removed first (:func:`remove_stale_temps`).
    """
    out = check_name_length(out)
    _check_replaceable_node(out, is_dir)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out.parent, f"cannot create the folder ({e.strerror})") from None
    remove_stale_temps(out)
    prefix = f".{temp_stem(out.name)}.{os.getpid()}."
    if is_dir:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=out.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=out.parent)
        os.close(fd)
        tmp = Path(name)
    try:
        yield tmp
        # mkstemp/mkdtemp create owner-only files; give the artifact the usual umask-based mode.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, (0o777 if tmp.is_dir() else 0o666) & ~umask)
        _check_replaceable_node(out, is_dir)  # again: the path may have changed while the block ran
        check_inputs_unchanged(out)  # what was written came from the inputs that were checked
        os.replace(tmp, out)  # onto an empty directory too; never onto one with content (ENOTEMPTY)
    except BaseException as e:
        why = _space_problem(e, tmp)
        _remove_path(tmp)
        if why is not None:
            raise InputError(out, f"cannot be written: {why}; nothing was written") from None
        raise


def check_name_length(path: str | Path) -> Path:
    """``path``; InputError when its file name is longer than a file name may be (255 bytes)."""
    path = Path(path)
    if len(path.name.encode("utf-8", "surrogateescape")) > _NAME_MAX:
        raise InputError(path, f"file name is longer than {_NAME_MAX} bytes, the limit of a file name")
    return path


def _space_problem(e: BaseException, tmp: Path) -> str | None:
    """Why a write of ``tmp`` failed when the cause is the disk, not xtrack: no space left, a quota, the
    file-size limit (``ulimit -f``), a read-only file system. Libraries report these in their own ways
    (OSError with or without errno, torch's RuntimeError, polars' ComputeError), so the errno and message
    are read first, then the free space and the size limit are looked at. None for any other failure."""
    import errno
    import resource

    if isinstance(e, (InputError, KeyboardInterrupt, SystemExit, GeneratorExit)):
        return None
    code = getattr(e, "errno", None)
    text = str(e).lower()
    named = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "the disk quota is exceeded",
             errno.EFBIG: "the file-size limit is reached (ulimit -f)", errno.EROFS: "the file system is read-only"}
    if code in named:
        return named[code]
    for needle, why in (("no space left", named[errno.ENOSPC]), ("quota exceeded", named[errno.EDQUOT]),
                        ("file too large", named[errno.EFBIG]), ("read-only file system", named[errno.EROFS])):
        if needle in text:
            return why
    try:
        size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file()) if tmp.is_dir() else tmp.stat().st_size
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY and size >= limit - (64 << 10):
            return named[errno.EFBIG]
        if shutil.disk_usage(tmp.parent).free < (1 << 20):
            return named[errno.ENOSPC]
    except OSError:
        pass
    return None


# ----------------------------------------------------------------------------------------------------
# Inputs replaced while a stage runs. Every stage names its inputs to check_output before any work; their
# identity (device, inode, size, modification and change times) is noted then and compared again just
# before each of the stage's outputs is renamed into place. Every read and every content hash between the
# two is therefore of one and the same file: a file replaced (a new inode), rewritten in place (mtime and
# ctime move) or deleted meanwhile makes the stage fail with nothing written, instead of writing rows of
# the new file under the old file's hash and metadata.
_WATCHED: dict[str, list[tuple[Path, tuple[int, ...]]]] = {}


def _identity(path: Path) -> tuple[int, ...]:
    st = os.stat(path)  # the file read (through a link)
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def watch_inputs(out: str | Path, inputs) -> None:
    """Note the identity of every regular-file input of the stage writing ``out`` (``check_output`` does
    this for every stage; directories and names that are not files are skipped)."""
    noted = []
    for inp in inputs:
        p = Path(inp)
        with contextlib.suppress(OSError, ValueError):
            if stat.S_ISREG(os.stat(p).st_mode):
                noted.append((p, _identity(p)))
    if noted:
        _WATCHED[os.path.abspath(out)] = noted


def check_inputs_unchanged(out: str | Path) -> None:
    """InputError unless every input noted for ``out`` (or for the directory output holding it) is the
    same file, unchanged, as when the stage started."""
    out = Path(out)
    for key in (os.path.abspath(out), os.path.abspath(out.parent)):
        for p, ident in _WATCHED.get(key, ()):
            try:
                now = _identity(p)
            except OSError:
                raise InputError(p, "was deleted or became unreadable while xtrack read it; nothing was "
                                    "written") from None
            if now != ident:
                raise InputError(p, "was replaced or changed while xtrack read it; nothing was written (run "
                                    "the command again once the file is final)")


def _check_replaceable_node(out: Path, is_dir: bool) -> None:
    """InputError unless ``out`` is absent, a regular file (file outputs) or an empty directory (``is_dir``)."""
    try:
        st = os.lstat(out)
    except FileNotFoundError:
        return
    except NotADirectoryError:
        raise InputError(out, "a parent of this path is a file, not a directory") from None
    if is_dir:
        if not stat.S_ISDIR(st.st_mode) or any(out.iterdir()):
            raise InputError(out, "exists and is not an empty directory; refusing to replace it")
    elif not stat.S_ISREG(st.st_mode):
        raise InputError(out, f"is {_node_kind(st.st_mode)}, not a regular file; refusing to replace it")


def _node_kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISLNK, "a symbolic link"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "a special file"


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
        # (directly in this process, or memory-mapped from a worker's spool file)
        table = table.cast(self._schema).combine_chunks()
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


# ----------------------------------------------------------------------------------------------------
# Spool: how process-pool workers hand large frames to the parent. Pickling a highD recording's frame
# through the pool's pipe costs ~0.3 s each way (polars) and copies it twice; an uncompressed Arrow IPC
# file in shared memory costs one memcpy to write and nothing to read (the parent memory-maps it).
def _spool_base() -> str:
    """/dev/shm when that is a writable tmpfs, else the system temporary folder."""
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else tempfile.gettempdir()


def _target_tag(out: str | Path | None) -> str:
    """8 hex digits naming the output a spool serves (its absolute path), for :func:`remove_stale_temps`."""
    key = "" if out is None else os.path.abspath(out)
    return hashlib.blake2b(key.encode(), digest_size=4).hexdigest()


#: scratch folders tagged with the output they serve: kind -> where they are made. A later run for the same
#: output removes those of dead processes (:func:`remove_stale_temps`)
SCRATCH_KINDS = {"spool": lambda: _spool_base(), "sim": tempfile.gettempdir}


@contextlib.contextmanager
def scratch_dir(owner: str | Path | None, kind: str) -> Iterator[Path]:
    """A temporary folder ``xtrack-<kind>-<owner's tag>-<pid>-<8 random>`` (kind of :data:`SCRATCH_KINDS`)
    serving output ``owner``, removed on exit; a killed process's is removed by the next run for ``owner``."""
    with tempfile.TemporaryDirectory(prefix=f"xtrack-{kind}-{_target_tag(owner)}-{os.getpid()}-",
                                     dir=SCRATCH_KINDS[kind]()) as d:
        yield Path(d)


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


def check_file(path: str | Path) -> Path:
    """The path as a Path; InputError if it is missing, a directory, not a regular file (a FIFO or a device
    would block or never end) or empty. Every reader calls it before opening an input."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except OSError as e:
        raise InputError(path, f"cannot be read ({e.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(path, "is a directory, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, f"is {_node_kind(st.st_mode)}, expected a regular file")
    if st.st_size == 0:
        raise InputError(path, "file is empty")
    return path


# ----------------------------------------------------------------------------------------------------
# Output paths: the one place that decides whether a command may write where it was told to.
MANIFEST = ".xtrack-manifest.json"  # in a directory output: which stage wrote it and which files are its own


def check_output(path: str | Path, stage: str, what: str, *, kind: str = "file", inputs=(), files=(),
                 written_by=None) -> Path:
    """Whether ``path`` may receive the output of ``stage``; InputError (nothing touched) if not. Every
    command calls it for each of its outputs before any work starts.

    Always: ``path`` (and, for a directory output, each of its ``files``) is none of ``inputs``; the nearest
    existing ancestor is a writable directory (not a file: ``FILE/x.parquet`` is refused up front).

    * ``kind="file"``: ``path`` is absent, or a regular file that ``stage`` wrote earlier: by default a
      Parquet artifact whose ``xtrack`` metadata has ``"stage": stage``; for other formats
      ``written_by(path) -> bool`` decides (the .mcap / .rrd writers pass theirs). A directory, a symbolic
      link, a special file (FIFO, device, socket) or any other file is refused: no command replaces a file
      it did not write.
    * ``kind="dir"``: ``path`` is absent, an empty directory, or a directory holding ``stage``'s
      :data:`MANIFEST`; each of ``files`` (the names the stage writes into it) that exists must be listed in
      that manifest. Nothing else in the directory is ever touched.
    * ``kind="workdir"``: absent or a directory (each artifact inside is checked on its own).

    Stale temporaries of ``path`` left by killed processes are removed (:func:`remove_stale_temps`), and
    the identity of the regular-file ``inputs`` is noted: an input replaced, changed or deleted before an
    output is renamed into place fails the stage with nothing written (:func:`watch_inputs`).
    """
    path = Path(path)
    targets = [path] + [path / f for f in files]
    for t in targets:
        for inp in inputs:
            if _same_path(t, Path(inp)):
                raise InputError(t, f"is also an input of this command ({inp}); choose another output path")
    _check_ancestors(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except OSError as e:  # e.g. a name longer than the file system allows: nothing can be there
        if kind != "file" or len(path.name.encode("utf-8", "surrogateescape")) <= _NAME_MAX:
            raise InputError(path, f"cannot be inspected ({e.strerror})") from None
        st = None
    if st is not None:
        if kind == "file":
            if not stat.S_ISREG(st.st_mode):
                raise InputError(path, f"is {_node_kind(st.st_mode)}, expected the {what} to write (a file "
                                       "path); refusing to replace it")
            owned = written_by(path) if written_by is not None else parquet_stage(path) == stage
            if not owned:
                found = parquet_stage(path) if written_by is None else None
                by = f"an xtrack {found} artifact" if found else "a file xtrack did not write"
                raise InputError(path, f"exists and is {by}, not an xtrack {what}; refusing to replace it "
                                       "(remove it or choose another output path)")
        else:
            if kind == "workdir" and stat.S_ISLNK(st.st_mode) and path.is_dir():
                st = os.stat(path)  # a work directory may be a link to one: its artifacts are checked one by one
            if not stat.S_ISDIR(st.st_mode):
                found = "a file" if stat.S_ISREG(st.st_mode) else _node_kind(st.st_mode)
                raise InputError(path, f"is {found}, expected the {what} (a directory)")
            if kind == "dir" and any(path.iterdir()):
                man_stage, own_names, refused = manifest_entries(path)
                if man_stage != stage:
                    why = ("no " + MANIFEST if man_stage is None and not refused
                           else f"its {MANIFEST} is of stage {man_stage!r}")
                    raise InputError(path, f"exists, is not empty and was not written by xtrack {stage} ({why}); "
                                           f"refusing to write the {what} into it")
                if refused:  # a manifest is input: one that names what the stage never wrote is not trusted
                    raise InputError(path / MANIFEST, f"lists {refused[0]}: not a file xtrack {stage} wrote "
                                     f"into this directory; refusing to write the {what} here (remove that "
                                     "entry or the manifest)")
                own = set(own_names)
                for f in files:
                    if os.path.lexists(path / f) and f not in own:
                        raise InputError(path / f, f"exists and was not written by xtrack {stage}; refusing "
                                                   "to replace it")
    for t in targets:
        remove_stale_temps(t)
    watch_inputs(path, inputs)
    return path


def _same_path(a: Path, b: Path) -> bool:
    if os.path.lexists(a) and os.path.lexists(b):
        try:
            return os.path.samefile(a, b)
        except OSError:
            pass
    return os.path.abspath(a) == os.path.abspath(b)


def _check_ancestors(path: Path) -> None:
    """InputError unless the nearest existing ancestor of ``path`` is a writable directory."""
    anc = Path(os.path.abspath(path)).parent
    while not os.path.lexists(anc) and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(anc, f"is not a directory, so it cannot hold {path}")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise InputError(anc, "directory is not writable")


def parquet_stage(path: str | Path) -> str | None:
    """The ``stage`` in a Parquet file's xtrack metadata; None for anything else (not Parquet, no metadata)."""
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"PAR1":
                return None
        return read_meta(path).get("stage")
    except (OSError, InputError, ValueError):
        return None


def read_manifest(folder: str | Path) -> dict | None:
    """The :data:`MANIFEST` of a directory output ({"stage", "files"}), None when absent or unreadable.

    A manifest is *input* (anyone can edit it): use :func:`manifest_entries` for the names it may be trusted
    with; this returns the raw object only."""
    p = Path(folder) / MANIFEST
    try:
        if not p.is_file() or p.is_symlink() or p.stat().st_size > _MANIFEST_MAX_BYTES:
            return None
        man = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return man if isinstance(man, dict) else None


_MANIFEST_MAX_BYTES = 1 << 20  # a manifest lists a few file names; anything larger is not one of ours
_HEAD_BYTES = 4096  # bytes of a file read to recognise it


def _head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(_HEAD_BYTES)


def _starts(*prefixes: bytes, contains: bytes = b""):
    def check(path: Path) -> bool:
        head = _head(path)
        return head.startswith(prefixes) and contains in head
    return check


def _json_with(key: str):
    def check(path: Path) -> bool:
        if path.stat().st_size > 64 << 20:
            return False
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return isinstance(d, dict) and (key in d if key else all(isinstance(v, dict) for v in d.values()))
    return check


def _torch_zip(path: Path) -> bool:
    """A zip archive as ``torch.save`` writes it (one folder holding ``data.pkl``)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (OSError, zipfile.BadZipFile, ValueError):
        return False
    return any(n.count("/") == 1 and n.endswith("/data.pkl") for n in names)


def _parquet_of(stage: str):
    return lambda path: parquet_stage(path) == stage


_PNG = b"\x89PNG\r\n\x1a\n"
_NN = r"\d{2,3}_"  # simulate's recording prefix (highD's two digits, three beyond 99 recordings)
#: what each directory-writing stage may list in its manifest: (file-name pattern, check that the file's
#: content is what that stage writes). ``tests/test_manifests.py`` checks that every name the stages write
#: (train's RUN_FILES, evaluate's REPORT_FILES, simulate's output_paths) matches its stage's rules.
MANIFEST_RULES: dict[str, tuple[tuple[str, object], ...]] = {
    "train": ((r"(best|last)\.pt", _torch_zip), (r"metrics\.parquet", _parquet_of("train")),
              (r"train_config\.json", _json_with("train"))),
    "evaluate": ((r"metrics\.json", _json_with("models")), (r"metrics\.md", _starts(b"# Evaluation on ")),
                 (r"(rmse_vs_horizon|reliability)\.png", _starts(_PNG))),
    "simulate": ((_NN + r"tracks\.csv", _starts(b"frame,id,")), (_NN + r"tracksMeta\.csv", _starts(b"id,")),
                 (_NN + r"recordingMeta\.csv", _starts(b"id,frameRate,")),
                 (_NN + r"simulation\.json", _json_with("format")), (_NN + r"vtypes\.json", _json_with("")),
                 (_NN + r"fcd\.xml", _starts(b"<?xml", contains=b"<fcd-export")),
                 (_NN + r"road\.net\.xml", _starts(b"<?xml", contains=b"<net"))),
    # pipeline.export.mat: MAT-5 files open with their 116-byte text header
    "export-mat": ((r"(Train|Val|Test)Set\.mat", _starts(b"MATLAB 5.0 MAT-file")),),
}


def name_problem(name) -> str | None:
    """Why ``name`` (an entry of a manifest) is not a plain file name inside its directory; None if it is."""
    if not isinstance(name, str):
        return "not a string"
    if name in ("", ".", "..", MANIFEST):
        return "not a file name of an output"
    if "\0" in name:
        return "holds a NUL byte"
    if "/" in name or os.sep in name or (os.altsep and os.altsep in name):
        return "not a plain file name inside the directory"
    try:
        if len(name.encode()) > 255:
            return "longer than 255 bytes"
    except UnicodeEncodeError:
        return "not a valid file name (undecodable characters)"
    return None


def _rule(stage: str, name: str):
    for pattern, check in MANIFEST_RULES.get(stage, ()):
        if re.fullmatch(pattern, name):
            return check
    return None


def own_file_problem(folder: str | Path, stage: str, name) -> str | None:
    """Why ``folder/name`` is not a file ``stage`` may replace or delete; None when it may: a plain name
    (:func:`name_problem`) of the stage's own files (:data:`MANIFEST_RULES`), and, when something is there,
    a regular file (not a symbolic link) whose content is what the stage writes."""
    why = name_problem(name)
    if why is not None:
        return why
    check = _rule(stage, name)
    if check is None:
        return f"not a file xtrack {stage} writes"
    p = Path(folder) / name
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return None
    except OSError as e:
        return f"cannot be inspected ({e.strerror})"
    if not stat.S_ISREG(st.st_mode):
        return f"is {_node_kind(st.st_mode)}, which xtrack never writes"
    try:
        ok = bool(check(p))
    except OSError:
        ok = False
    return None if ok else f"its content is not what xtrack {stage} writes"


def manifest_entries(folder: str | Path) -> tuple[str | None, list[str], list[str]]:
    """The manifest of ``folder`` as (stage, names it may be trusted with, refusals "'name' (why)").

    Every entry is checked with :func:`own_file_problem`; a manifest whose ``files`` is not a list of
    names is refused whole. (stage None: no readable manifest.)"""
    man = read_manifest(folder)
    if man is None:
        return None, [], []
    stage = man.get("stage")
    files = man.get("files", [])
    if not isinstance(stage, str):
        return None, [], [f"stage {stage!r} (not a stage name)"]
    if not isinstance(files, list):
        return stage, [], [f"files {str(files)[:60]!r} (not a list of file names)"]
    own, refused = [], []
    for f in dict.fromkeys(x if isinstance(x, str) else repr(x) for x in files):
        why = own_file_problem(folder, stage, f)
        if why is None:
            own.append(f)
        else:
            refused.append(f"{f[:80]!r} ({why})")
    return stage, own, refused


def _refusal_line(where: Path, refused: list[str], action: str) -> str:
    more = f" and {len(refused) - 3} more" if len(refused) > 3 else ""
    return f"{where}: {action} {', '.join(refused[:3])}{more}"


def write_manifest(folder: str | Path, stage: str, files) -> None:
    """Record (atomically) that ``stage`` wrote ``files`` (names inside ``folder``), keeping the names an
    earlier run of the same stage listed that still pass :func:`manifest_entries` (others are dropped, with
    one line on stderr). Write it *before* the files, so a kill midway leaves files the next run may still
    replace."""
    folder = Path(folder)
    bad = [f for f in files if name_problem(f) is not None or _rule(stage, f) is None]
    if bad:  # a stage must only ever list its own names
        raise ValueError(f"xtrack {stage} may not list {bad[0]!r} in a manifest (io.MANIFEST_RULES)")
    old_stage, old, refused = manifest_entries(folder)
    if refused and old_stage == stage:
        print("warning: " + _refusal_line(folder / MANIFEST, refused, "dropped entries"), file=sys.stderr)
    names = set(files) | (set(old) if old_stage == stage else set())
    with atomic_path(folder / MANIFEST) as tmp:
        tmp.write_text(json.dumps({"stage": stage, "files": sorted(names)}, indent=1) + "\n")


def _node_identity(p: Path) -> tuple | None:
    try:
        st = os.lstat(p)
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


@contextlib.contextmanager
def manifest_first(folder: str | Path, stage: str, files) -> Iterator[Path]:
    """:func:`write_manifest` (creating ``folder``) before the block writes ``files``; when the block fails
    before any of them was written (a setting the work rejects, an interrupt), the folder is put back as
    it was: its old manifest or none, and no folder if there was none. Exit 2 leaves nothing written."""
    folder = Path(folder)
    existed = folder.is_dir()
    man = folder / MANIFEST
    old = man.read_bytes() if man.is_file() and not man.is_symlink() else None
    before = {f: _node_identity(folder / f) for f in files}
    folder.mkdir(parents=True, exist_ok=True)
    try:
        write_manifest(folder, stage, files)  # (it too may fail: an input changed, a full disk)
        yield folder
    except BaseException:
        if all(_node_identity(folder / f) == before[f] for f in files):  # nothing of ours was written
            with contextlib.suppress(OSError):
                if old is None:
                    man.unlink(missing_ok=True)
                else:
                    with atomic_path(man) as tmp:
                        tmp.write_bytes(old)
                if not existed:
                    folder.rmdir()  # (only when empty)
        raise


_MCAP_MAGIC = b"\x89MCAP0\r\n"
_RRD_MAGIC = b"RRF2"


def written_file_problem(path: str | Path) -> str | None:
    """Why the file output ``path`` is not something xtrack wrote (None when it is): a regular file that is an
    xtrack Parquet artifact (its metadata), an xtrack mcap (its header) or a Rerun recording."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except OSError as e:
        return f"cannot be inspected ({e.strerror})"
    if not stat.S_ISREG(st.st_mode):
        return f"is {_node_kind(st.st_mode)}, which xtrack never writes"
    try:
        head = _head(path)
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if head.startswith(b"PAR1"):
        return None if parquet_stage(path) is not None else "a Parquet file without xtrack metadata"
    if head.startswith(_MCAP_MAGIC):
        try:
            from mcap.reader import make_reader

            with open(path, "rb") as f:
                ok = make_reader(f).get_header().library == "xtrack"
        except Exception:  # the mcap library raises many types for damaged files
            ok = False
        return None if ok else "an mcap file xtrack did not write"
    if head.startswith(_RRD_MAGIC):
        return None
    return "not a file xtrack writes"


def remove_written(path: str | Path) -> None:
    """Delete an output xtrack wrote: a file it can show it wrote (:func:`written_file_problem`), or of a
    directory only the files its manifest may be trusted with (:func:`manifest_entries`), then the manifest,
    then the directory if that left it empty. Never a directory tree, never a symbolic link, nothing
    outside ``path``; what is refused stays, named in one line on stderr."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISDIR(st.st_mode):
        why = written_file_problem(path)
        if why is None:
            path.unlink()
        else:
            print(f"warning: {path}: not removed: {why}", file=sys.stderr)
        return
    stage, own, refused = manifest_entries(path)
    if refused:
        print("warning: " + _refusal_line(path / MANIFEST, refused, "not removed: the manifest lists"),
              file=sys.stderr)
    for f in own:
        (path / f).unlink(missing_ok=True)
    if stage is not None:
        (path / MANIFEST).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        path.rmdir()  # only when empty


# ----------------------------------------------------------------------------------------------------
# Memory: a small input can stand for a huge table (a 3.7 MB Parquet of 40 M constant rows, a 26 MB mcap
# that decompresses to 25 GB). Stages estimate what a unit of work needs before they allocate it and refuse
# what cannot fit (exit 2) instead of being killed (SIGABRT, MemoryError, the OOM killer).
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


def recording_rows(path: str | Path, rec_id: str) -> int:
    """Rows of recording ``rec_id`` in an artifact, from its row groups' statistics (no data read): the
    row groups whose recording_id range may hold it (an upper bound when a group spans several)."""
    md = parquet_metadata(path)
    col = md.schema.names.index(schema.RECORDING_ID) if schema.RECORDING_ID in md.schema.names else None
    n = 0
    for i in range(md.num_row_groups):
        rg = md.row_group(i)
        st = rg.column(col).statistics if col is not None else None
        if st is None or not st.has_min_max or st.min <= rec_id <= st.max:
            n += rg.num_rows
    return n


def hash_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Content hash (blake2b, 16 bytes hex) of a file or, for a directory, of all files below it."""
    path = Path(path)
    h = hashlib.blake2b(digest_size=16)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(str(p.relative_to(path) if path.is_dir() else p.name).encode())
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size >= chunk:
                # hash the page cache in place (no copy into Python bytes), one window at a time so the
                # mapped pages never add more than a window to the resident set
                step = _HASH_WINDOW - _HASH_WINDOW % mmap.ALLOCATIONGRANULARITY
                for off in range(0, size, step):
                    with mmap.mmap(f.fileno(), min(step, size - off), access=mmap.ACCESS_READ, offset=off) as m:
                        h.update(m)
            else:
                while b := f.read(chunk):
                    h.update(b)
    return h.hexdigest()


_HASH_WINDOW = 16 << 20  # bytes mapped at a time by hash_file


def hash_json(obj) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True, default=str).encode(), digest_size=16).hexdigest()


# ----------------------------------------------------------------------------------------------------
# Per-recording readers shared by the stages (every artifact stores its rows grouped by recording).
def recording_ids(path: Path, meta: dict, what: str) -> list[str]:
    """Sorted recording ids of an artifact, from its ``recordings`` metadata (InputError when absent)."""
    recs = meta.get("recordings")
    if not recs:
        raise InputError(path, f"not a valid {what}: no 'recordings' metadata (was it written by xtrack?)")
    return sorted(recs)


#: bytes of memory a stage needs per row of a recording it reads, on top of the row itself, by default
#: (read, sort, numpy views); derive passes its own, measured figure
WORK_BYTES_PER_ROW = 64


def read_recording(path: str | Path, rec_id: str, columns: list[str] | None = None,
                   bytes_per_row: float | None = None) -> pl.DataFrame:
    """Rows of one recording (predicate pushed down into the Parquet scan: only the row groups whose
    recording_id statistics can match are read), sorted by (track, frame).

    Before anything is read, the memory the recording needs (its rows from the row-group statistics x
    ``bytes_per_row``, default: 3 x the columns' width + :data:`WORK_BYTES_PER_ROW`) is compared with what
    is available (:func:`check_memory`): a recording too large is refused, not a crash."""
    if bytes_per_row is None:
        n_cols = len(columns) if columns is not None else len(pq.read_schema(path).names)
        bytes_per_row = 3 * 8 * n_cols + WORK_BYTES_PER_ROW
    rows = recording_rows(path, rec_id)
    check_memory(path, rows * bytes_per_row, f"recording {rec_id} ({rows} rows)")
    lf = pl.scan_parquet(path).filter(pl.col(schema.RECORDING_ID) == rec_id)
    if columns is not None:
        lf = lf.select(columns)
    try:
        return sort_tracks(lf.collect())
    except FileNotFoundError:
        raise InputError(path, "file not found (deleted while xtrack read it?)") from None


def sort_tracks(df: pl.DataFrame) -> pl.DataFrame:
    """``df`` sorted by (track, frame); returned as is when it already is (every xtrack artifact stores
    its rows in that order within a recording, and a sort of 334k rows costs ~0.1 s per call)."""
    if {schema.TRACK_ID, schema.FRAME} - set(df.columns):
        return df.sort(schema.TRACK_ID, schema.FRAME)
    track = df[schema.TRACK_ID].to_numpy()
    frame = df[schema.FRAME].to_numpy()
    if df[schema.TRACK_ID].null_count() or df[schema.FRAME].null_count():
        return df.sort(schema.TRACK_ID, schema.FRAME)
    d_track, d_frame = np.diff(track), np.diff(frame)
    if np.all((d_track > 0) | ((d_track == 0) & (d_frame > 0))):  # strictly increasing (track, frame): nothing to do
        return df
    return df.sort(schema.TRACK_ID, schema.FRAME)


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
