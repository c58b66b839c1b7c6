"""Finding and running the SUMO binaries (``sumo``, ``netconvert``) and cleaning their XML output."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path

from xtrack.pipeline.errors import InputError

#: env var pointing at the ``sumo`` binary to use (netconvert is looked up beside it); tests point it at
#: a missing path to exercise the "SUMO not installed" error.
SUMO_BINARY_ENV = "XTRACK_SUMO_BINARY"
INSTALL_HINT = "SUMO is not installed: install the simulation extra with pip install 'xtrack[sim]'"


@dataclass(frozen=True)
class SumoTools:
    sumo: Path
    netconvert: Path
    home: Path | None


def find_sumo() -> SumoTools:
    """Locate ``sumo`` and ``netconvert``: $XTRACK_SUMO_BINARY, else the ``eclipse-sumo`` wheel, $SUMO_HOME, PATH.

    Raises InputError naming the ``sim`` extra when they cannot be found.
    """
    override = os.environ.get(SUMO_BINARY_ENV)
    candidates: list[tuple[Path, Path | None]] = []
    if override:
        candidates.append((Path(override), None))
    else:
        try:
            import sumo as sumo_pkg  # the eclipse-sumo wheel

            home = Path(sumo_pkg.SUMO_HOME)
            candidates.append((home / "bin" / "sumo", home))
        except (ImportError, AttributeError):
            pass
        if os.environ.get("SUMO_HOME"):
            home = Path(os.environ["SUMO_HOME"])
            candidates.append((home / "bin" / "sumo", home))
        which = shutil.which("sumo")
        if which:
            candidates.append((Path(which), None))
    for sumo_bin, home in candidates:
        netconvert = sumo_bin.with_name("netconvert" + sumo_bin.suffix)
        if sumo_bin.is_file() and netconvert.is_file() and os.access(sumo_bin, os.X_OK):
            return SumoTools(sumo_bin, netconvert, home)
    where = f" (looked at {override})" if override else ""
    raise InputError(None, INSTALL_HINT + where)


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent: int):
    """A ``preexec_fn``: the SUMO child is SIGKILLed when xtrack dies, even by ``kill -9`` (Linux
    ``PR_SET_PDEATHSIG``; it fires when the thread that started the child ends: every caller runs SUMO
    from its main thread, and a pool worker's jobs run in the worker's main thread). Then the parent-death
    watch: a parent that died before the signal was armed is noticed by ``getppid`` and the child exits."""
    def arm() -> None:
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # not Linux: no such call (SUMO may then outlive a killed xtrack)
            pass
        if os.getppid() != parent:
            os._exit(1)
    return arm


def run_tool(cmd: list[str], tools: SumoTools, cwd: Path) -> None:
    """Run a SUMO binary in ``cwd``; a non-zero exit raises InputError with the last line it printed. The
    child dies with this process (:func:`_die_with_parent`)."""
    env = dict(os.environ)
    if tools.home is not None:
        env["SUMO_HOME"] = str(tools.home)  # else sumo warns it cannot validate XML
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
                       preexec_fn=_die_with_parent(os.getpid()))
    if r.returncode != 0:
        tail = (r.stderr or r.stdout).strip().splitlines()
        msg = tail[-1] if tail else f"exit code {r.returncode}"
        raise InputError(Path(cmd[0]).name, f"SUMO failed: {msg}")


def _version_text(tools: SumoTools) -> str:
    return subprocess.run([str(tools.sumo), "--version"], capture_output=True, text=True).stdout


def sumo_has_parquet(tools: SumoTools) -> bool:
    """Whether this SUMO build writes Parquet FCD (``Build features: ... Parquet``)."""
    return "Parquet" in _version_text(tools)


def sumo_version(tools: SumoTools) -> str:
    """The first line of ``sumo --version`` ("Eclipse SUMO sumo 1.28.0"); its build features follow it."""
    text = _version_text(tools).strip()
    return text.splitlines()[0] if text else "unknown"


def copy_without_header(src: Path, dest: Path) -> None:
    """Copy SUMO XML output minus its ``<!-- generated on <date> ... -->`` header (dates and temp paths),
    so the same seed gives the same bytes."""
    with open(src, "rb") as f, open(dest, "wb") as g:
        first = f.readline()
        g.write(first)
        line = f.readline()
        while line and not line.strip():
            line = f.readline()
        if line.startswith(b"<!--"):
            while line and not line.rstrip().endswith(b"-->"):
                line = f.readline()
        else:
            g.write(line)
        shutil.copyfileobj(f, g)
