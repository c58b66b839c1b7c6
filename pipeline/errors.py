"""User-facing input errors: one line naming the file and the problem; the CLI turns them into exit 2."""

from __future__ import annotations

import os
from pathlib import Path


class InputError(Exception):
    """Bad user input. ``str(err)`` is the one line the CLI prints: ``<path>: <problem>``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)

    def __reduce__(self):  # picklable across process pools (the default would call __init__(message))
        return (type(self), (self.path, self.problem))


def reports_errors() -> bool:
    """Whether this process prints input errors: every ordinary process, and global rank 0 of a torchrun
    job (all its processes validate the same inputs; one line is enough)."""
    return os.environ.get("RANK", "0") == "0"
