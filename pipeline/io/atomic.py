"""Atomic writes: every output is written to a temporary beside it and renamed into place only when it is
complete, and only when the inputs it was made from are still the files the stage checked; a failed stage
never leaves a half-written artifact, and a full disk is one line naming the output."""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io.nodes import check_name_length, node_kind
from xtrack.pipeline.io.temps import remove_path, remove_stale_temps, temp_stem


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
        remove_path(tmp)
        if why is not None:
            raise InputError(out, f"cannot be written: {why}; nothing was written") from None
        raise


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
        raise InputError(out, f"is {node_kind(st.st_mode)}, not a regular file; refusing to replace it")
