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



#: seconds a process of a torchrun job that failed waits before reporting: long enough for rank 0 to report
#: the same input error, or for torchrun's agent (polling every 0.1 s) to stop it after another one died
REPORT_GRACE_S = 10.0


def reports_errors() -> bool:
    """Whether this process reports input errors at once: every ordinary process, and global rank 0 of a
    torchrun job (its processes validate the same inputs; one line is enough). The others wait
    ``REPORT_GRACE_S`` first: where rank 0 found the same error, the agent stops them meanwhile."""
    return os.environ.get("RANK", "0") == "0"
