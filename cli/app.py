"""The Typer app object and the error guard every command uses."""

from __future__ import annotations

import errno
import functools
import os
import re
import sys
import time
from pathlib import Path

import typer

from xtrack.pipeline.errors import REPORT_GRACE_S, InputError, reports_errors


def _plain_help() -> None:
    """Help as people write it (typer 0.29's own rendering reads ``xtrack train [OPTIONS] {windows}`` and
    ``--help <bool>``): an argument is ``WINDOWS`` in the usage line (``[NAME]`` when optional, ``NAME...``
    when repeatable) and a flag, which takes no value, shows no type. Applied once, to typer's parameter
    classes; a typer without these hooks keeps its own rendering (``tests/test_cli_streams.py`` checks it).
    Types read ``<path>``, ``<int>``, ``<float>`` (a repeatable option says so in its help)."""
    from typer import core

    def usage_name(arg) -> str:
        name = (arg.metavar or arg.name or "").upper()
        name = name if arg.required else f"[{name}]"
        return name + ("..." if arg.nargs != 1 else "")

    def readable(shown):  # "<list[Path]>" -> "<path>" (repeatability is in the help), "<int range>" -> "<int>"
        if not isinstance(shown, str):
            return shown
        shown = re.sub(r"^<list\[(\w+)\]>$", lambda m: f"<{m.group(1).lower()}>", shown)
        return shown.replace(" range>", ">")

    def wrap(cls, flags: bool):
        own = cls.display_type_rich
        cls.display_type_rich = lambda p, ctx: None if flags and getattr(p, "is_flag", False) else readable(own(p, ctx))

    if hasattr(core.TyperArgument, "_usage_display_name"):
        core.TyperArgument._usage_display_name = usage_name
    for cls, flags in ((core.TyperOption, True), (core.TyperArgument, False)):
        if hasattr(cls, "display_type_rich"):
            wrap(cls, flags)


_plain_help()

app = typer.Typer(
    name="xtrack",
    no_args_is_help=True,
    add_completion=False,
    help="Physics-aware highway trajectory prediction (X-TRACK / X-TRAJ): "
    "ingest -> derive -> balance -> window -> train -> predict -> evaluate, viz.",
    pretty_exceptions_enable=False,
)


def fail(message: str, code: int = 2) -> None:
    """Print one line to stderr and exit with ``code`` (no traceback)."""
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(code=code)


def guarded(fn):
    """Turn InputError (and a few well-known user mistakes) into one line on stderr and exit code 2.

    Also one line, exit 2: an OSError about one of the command's own paths (an argument or option, or a
    path inside or beside one: an input deleted or unreadable mid-run, an output folder that cannot be
    created) and running out of memory. An OSError about any other path is a bug and keeps its traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            if not reports_errors():  # a torchrun job: rank 0 reports it, unless only this process saw it
                time.sleep(REPORT_GRACE_S)
                fail(f"rank {os.environ['RANK']}: {e}")
            fail(str(e))
        except KeyboardInterrupt:
            fail("interrupted", code=130)
        except MemoryError:
            fail("out of memory: the input is too large for the memory available to this process")
        except OSError as e:
            # a full disk or quota, a file-size limit, a read-only file system: the machine's state, wherever
            # it hit (a spool in /dev/shm too); any other OSError only when it is about the command's paths
            if e.errno not in _SPACE_ERRNOS and not _own_path(e, [*args, *kwargs.values()]):
                raise
            problem = e.strerror or (str(e).strip().splitlines() or [type(e).__name__])[0]
            fail(problem if e.filename is None else f"{os.fsdecode(e.filename)}: {problem}")

    return wrapper


_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)


def _paths(values) -> list[Path]:
    out = []
    for v in values:
        if isinstance(v, (list, tuple)):
            out += _paths(v)
        elif isinstance(v, Path) or (isinstance(v, str) and os.sep in v):
            out.append(Path(os.path.abspath(v)))
    return out


def _own_path(e: OSError, values) -> bool:
    """Whether ``e`` concerns one of the command's paths: no file name at all (a library's I/O error), or a
    name equal to, inside, or beside (a temporary, a sidecar) one of them."""
    if e.filename is None:
        return True
    f = Path(os.path.abspath(os.fsdecode(e.filename)))
    for p in _paths(values):
        if f == p or p in f.parents or f.parent == p.parent:
            return True
    return False


@app.callback()
def _root() -> None:
    """xtrack: physics-aware highway trajectory prediction. Run a stage with --help for its options."""
