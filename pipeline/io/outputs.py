"""Output paths: the one place that decides whether a command may write where it was told to
(:func:`check_output`), and what an output xtrack wrote is, so that it may be removed (:func:`remove_written`).
"""

from __future__ import annotations

import contextlib
import os
import stat
import sys
from pathlib import Path

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io.atomic import watch_inputs
from xtrack.pipeline.io.manifests import MANIFEST, manifest_entries, read_head, refusal_line
from xtrack.pipeline.io.nodes import NAME_MAX, node_kind
from xtrack.pipeline.io.readers import parquet_stage
from xtrack.pipeline.io.temps import remove_stale_temps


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
        if kind != "file" or len(path.name.encode("utf-8", "surrogateescape")) <= NAME_MAX:
            raise InputError(path, f"cannot be inspected ({e.strerror})") from None
        st = None
    if st is not None:
        if kind == "file":
            if not stat.S_ISREG(st.st_mode):
                raise InputError(path, f"is {node_kind(st.st_mode)}, expected the {what} to write (a file "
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
                found = "a file" if stat.S_ISREG(st.st_mode) else node_kind(st.st_mode)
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
        return f"is {node_kind(st.st_mode)}, which xtrack never writes"
    try:
        head = read_head(path)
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
        print("warning: " + refusal_line(path / MANIFEST, refused, "not removed: the manifest lists"),
              file=sys.stderr)
    for f in own:
        (path / f).unlink(missing_ok=True)
    if stage is not None:
        (path / MANIFEST).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        path.rmdir()  # only when empty
