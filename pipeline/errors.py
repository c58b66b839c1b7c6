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



#: the largest seed any xtrack command takes: SUMO's --seed is a C int, and one seed drives the simulation,
#: the splits and the training alike (``xtrack demo --seed``)
SEED_MAX = 2**31 - 1
#: the largest count (epochs, batch size, windows, steps, folds) an option may give: more than any run needs,
#: small enough for every library the value reaches (numpy, torch, SUMO take 32-bit or 64-bit ints)
COUNT_MAX = 2**31 - 1


def check_int(value, option: str, lo: int, hi: int, path: str | Path | None = None) -> int:
    """``value`` if it is an integer (not a bool) in ``lo..hi``; else InputError naming ``option`` (and
    ``path``, e.g. the config file it came from). The one bounded-integer check of every option."""
    where = f"{path}: {option}" if path is not None else option
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(None, f"{where} must be an integer in {lo}..{hi}, got {value!r}")
    if not lo <= value <= hi:
        bound = f">= {lo}" if value < lo else f"<= {hi}"
        raise InputError(None, f"{where} must be an integer {bound}, got {value}")
    return value


def check_at_most(value: float, option: str, hi: float, unit: str = "") -> float:
    """``value`` unless it exceeds ``hi`` (InputError naming ``option``): the upper bound of a duration,
    rate or size option, so that no count derived from it (frames, samples, steps) overflows."""
    if value > hi:
        raise InputError(None, f"{option} must be at most {hi:g}{unit}, got {value:g}")
    return value


#: seconds a process of a torchrun job that failed waits before reporting: long enough for rank 0 to report
#: the same input error, or for torchrun's agent (polling every 0.1 s) to stop it after another one died
REPORT_GRACE_S = 10.0


def reports_errors() -> bool:
    """Whether this process reports input errors at once: every ordinary process, and global rank 0 of a
    torchrun job (its processes validate the same inputs; one line is enough). The others wait
    ``REPORT_GRACE_S`` first: where rank 0 found the same error, the agent stops them meanwhile."""
    return os.environ.get("RANK", "0") == "0"
