"""Typer options built from the config dataclasses' fields, so no command restates a setting's help, choices
or bounds (they are declared once, with ``model.config_fields.setting``), and the deprecated spellings.

Typer reads a command's options from its signature, so every command still lists its parameters; each one's
``typer.Option`` comes from :func:`option`. The config checks the values (one ``error:`` line naming the
option): the help only shows the choices and bounds.
"""

from __future__ import annotations

import sys
from dataclasses import fields

import typer

from xtrack.model.config_fields import bounds, field_of


def help_text(cls, name: str, help: str | None = None, default: str | None = None) -> str:
    """The help of ``cls``'s setting ``name``: its metadata's help (or ``help``), its choices and bounds, and
    ``(default: DEFAULT)`` where ``default`` is given or the field's ``unset`` metadata says what None means
    (defaults typer cannot show: the option's default is None)."""
    f = field_of(cls, name)
    default = f.metadata.get("unset") if default is None else default
    text = help or f.metadata.get("help", "")
    allowed, b = f.metadata.get("choices"), bounds(f)
    notes = [" | ".join(map(str, allowed)) if allowed else b.text() if b is not None else ""]
    notes += [f"default: {default}"] if default is not None else []
    notes = "; ".join(n for n in notes if n)
    return f"{text} ({notes})" if notes else text


def option(cls, name: str, *decls: str, help: str | None = None, default: str | None = None, **kw):
    """``typer.Option(*decls, help=...)`` for ``cls``'s setting ``name`` (:func:`help_text`); ``kw`` go to
    ``typer.Option`` unchanged (``min=``, ``hidden=``, ...)."""
    return typer.Option(*decls, help=help_text(cls, name, help, default), **kw)


def given(cls, values: dict) -> dict:
    """The settings of ``cls`` among a command's parameter ``values`` that the user gave (not None), in the
    config's field order: what the command passes on, and what ``train --resume`` checks."""
    return {f.name: values[f.name] for f in fields(cls) if values.get(f.name) is not None}


def deprecated(old: str, new: str) -> None:
    """One line on stderr for an old spelling that still works (users' scripts keep running). Commands call
    it once their work is done, so that a failed command's stderr stays its one ``error:`` line."""
    print(f"warning: {old} is deprecated and will go; use {new}", file=sys.stderr)
