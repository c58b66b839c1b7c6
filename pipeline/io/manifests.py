"""Manifests of directory outputs: which stage wrote a directory and which files in it are its own.

A manifest is *input* (anyone can edit it): every entry is trusted only when it is a plain name of one of
its stage's files (:data:`MANIFEST_RULES`) and the file there has that stage's content.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
import sys
from collections.abc import Iterator
from pathlib import Path

from xtrack.pipeline.io.atomic import atomic_path
from xtrack.pipeline.io.nodes import node_kind
from xtrack.pipeline.io.readers import parquet_stage

MANIFEST = ".xtrack-manifest.json"  # in a directory output: which stage wrote it and which files are its own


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


def read_head(path: Path) -> bytes:
    """The file's first bytes, enough to tell what wrote it (the manifest rules' content checks)."""
    with open(path, "rb") as f:
        return f.read(_HEAD_BYTES)


def _starts(*prefixes: bytes, contains: bytes = b""):
    def check(path: Path) -> bool:
        head = read_head(path)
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
#: (train's RUN_FILES, pipeline.report's REPORT_FILES, simulate's output_paths) matches its stage's rules.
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
        return f"is {node_kind(st.st_mode)}, which xtrack never writes"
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


def refusal_line(where: Path, refused: list[str], action: str) -> str:
    """One warning line: ``where``, ``action`` and the first three ``refused`` names (and how many more)."""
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
        print("warning: " + refusal_line(folder / MANIFEST, refused, "dropped entries"), file=sys.stderr)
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
