"""Temporary files and scratch folders, and which of them a killed process left behind.

Every temporary beside a target is named ``.<target name>.<pid>.<8 random>.tmp`` and every scratch folder
(spools, SUMO's work folders) ``xtrack-<kind>-<target tag>-<pid>-<8 random>``: the owner's pid is in the
name, so a later run of a stage can tell the leftovers of a killed process (pid no longer alive, by psutil)
from the temporaries of one still running, and removes only the former, and only those of its own target.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from xtrack.pipeline.io.nodes import NAME_MAX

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


def remove_path(p: Path) -> None:
    """Remove ``p``, a file or a folder with its contents (gone already: nothing to do)."""
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)

_TEMP_EXTRA = 30  # bytes a temporary adds to its target's name: "." + "." + pid + "." + 8 random + ".tmp"


def temp_stem(name: str) -> str:
    """What a temporary of target ``name`` is called after its leading dot: the name itself, or, when
    ``.<name>.<pid>.<random>.tmp`` would pass the 255-byte limit of a file name, a prefix of the name
    and 8 hex digits of its hash (still one stem per target, so stale temporaries are still found)."""
    b = name.encode("utf-8", "surrogateescape")
    if len(b) + _TEMP_EXTRA <= NAME_MAX:
        return name
    head = b[: NAME_MAX - _TEMP_EXTRA - 9].decode("utf-8", "ignore")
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
                remove_path(p)
                removed.append(p)
    for kind, base in SCRATCH_KINDS.items():
        spat = re.compile(rf"^xtrack-{kind}-{_target_tag(out)}-(\d+)-{_RAND}$")
        for p in Path(base()).glob(f"xtrack-{kind}-{_target_tag(out)}-*"):
            m = spat.match(p.name)
            if m and not pid_alive(int(m.group(1)), _mtime(p)):
                remove_path(p)
                removed.append(p)
    return removed


def _mtime(p: Path) -> float | None:
    try:
        return os.lstat(p).st_mtime
    except OSError:
        return None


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
