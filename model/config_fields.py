"""Config fields that document themselves: a setting's help, choices and bounds in its dataclass field.

A config dataclass declares each setting once, with :func:`setting`; its validation reads the choices and
bounds back from the field (:func:`choice_problem`, :func:`bounds`) and the command line builds each option's
help from the same field (``cli.options``), so neither restates them. Plain ``field`` metadata: ``asdict``,
``replace`` and the configs' JSON are unchanged by it.
"""

from __future__ import annotations

import math
from dataclasses import Field, dataclass, field, fields
from typing import Any


@dataclass(frozen=True)
class Bounds:
    """The values a number may take: ``lo`` .. ``hi`` (None: unbounded on that side), each end excluded
    when ``lo_open`` / ``hi_open``. Ints on both ends mark an integer setting."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, v) -> bool:
        # written so that NaN is outside every bound (every comparison with it is False)
        return ((self.lo is None or (v > self.lo if self.lo_open else v >= self.lo))
                and (self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)))

    def text(self) -> str:
        """How help shows them: ``>= 1``, ``> 0``, ``0..1``, ``in [0, 1)``."""
        lo = None if self.lo is None or self.lo == -math.inf else _num(self.lo)
        hi = None if self.hi is None or self.hi == math.inf else _num(self.hi)
        if lo is not None and hi is not None:
            if not (self.lo_open or self.hi_open):
                return f"{lo}..{hi}"
            return f"in {'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"
        if lo is not None:
            return f"{'>' if self.lo_open else '>='} {lo}"
        return "" if hi is None else f"{'<' if self.hi_open else '<='} {hi}"


def _num(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def setting(default: Any, help: str = "", *, choices: tuple = (), lo: float | None = None,
            hi: float | None = None, lo_open: bool = False, hi_open: bool = False, **extra) -> Any:
    """A dataclass field of ``default`` whose metadata holds ``help`` (one line, as ``--help`` shows it),
    ``choices`` (the allowed values), ``bounds`` (:class:`Bounds`) and any ``extra`` keys."""
    meta: dict[str, Any] = {"help": help, **extra}
    if choices:
        meta["choices"] = tuple(choices)
    if lo is not None or hi is not None:
        meta["bounds"] = Bounds(lo, hi, lo_open, hi_open)
    return field(default=default, metadata=meta)


def field_of(cls, name: str) -> Field:
    """``cls``'s dataclass field ``name`` (KeyError if it has none)."""
    return {f.name: f for f in fields(cls)}[name]


def bounds(f: Field) -> Bounds | None:
    return f.metadata.get("bounds")


def choice_problem(obj) -> tuple[str, str] | None:
    """(field name, ``"'sgd': expected one of adam, adamw"``) for the first field of the dataclass ``obj``
    whose value is not among its ``choices``; None when every value is allowed."""
    for f in fields(obj):
        allowed = f.metadata.get("choices")
        val = getattr(obj, f.name)
        if allowed and val is not None and val not in allowed:
            return f.name, _not_among(val, allowed)
    return None


def check_choice(name: str, value, allowed: tuple) -> None:
    """ValueError ``"schedule 'step': expected one of constant, cosine, exponential"`` (the wording of
    :func:`choice_problem`) unless ``value`` is in ``allowed``: for code that gets one setting, not its config."""
    if value not in allowed:
        raise ValueError(f"{name} {_not_among(value, allowed)}")


def _not_among(value, allowed: tuple) -> str:
    return f"{value!r}: expected one of {', '.join(map(str, allowed))}"
