"""What a path is: the kind of file-system node, the checks every reader makes of an input file, and the
255-byte limit of a file name."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from xtrack.pipeline.errors import InputError

NAME_MAX = 255  # bytes of a file name (every Linux file system xtrack writes to)


def check_name_length(path: str | Path) -> Path:
    """``path``; InputError when its file name is longer than a file name may be (255 bytes)."""
    path = Path(path)
    if len(path.name.encode("utf-8", "surrogateescape")) > NAME_MAX:
        raise InputError(path, f"file name is longer than {NAME_MAX} bytes, the limit of a file name")
    return path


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
        raise InputError(path, f"is {node_kind(st.st_mode)}, expected a regular file")
    if st.st_size == 0:
        raise InputError(path, "file is empty")
    return path


def node_kind(mode: int) -> str:
    """What a path of ``st_mode`` ``mode`` that is no regular file is, in words ("a directory", ...)."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISLNK, "a symbolic link"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "a special file"
