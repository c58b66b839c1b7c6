"""What a model reference names: the one resolver of ``predict``, ``run`` / ``demo`` / ``crossval``,
``evaluate`` and the CLI.

A reference is a catalogue name (``model.registry``: a preset, a physics baseline or ``pretrained``, the
shipped model) or a trained run: a run directory (its ``best.pt``) or a ``.pt`` checkpoint
(``pipeline.checkpoint.resolve_run``). ``pretrained`` always names the shipped model; a baseline name names
the baseline unless a path of that name exists (a run directory called ``cv``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from xtrack.model import registry
from xtrack.pipeline.errors import InputError

#: the kind of a reference to a trained run (a run directory or a .pt checkpoint); the other kinds are the
#: catalogue's (``registry.PRESET``, ``BASELINE``, ``SHIPPED``)
RUN = "run"


@dataclass(frozen=True)
class ModelRef:
    """A resolved reference: ``ref`` as given, ``kind`` (``RUN`` or a catalogue kind), ``name`` (the
    catalogue name, or the run directory's / checkpoint file's name: the default ``model`` column of its
    predictions) and ``checkpoint`` (the checkpoint file of a run or the shipped model, else None)."""

    ref: str
    kind: str
    name: str
    checkpoint: Path | None = None

    @property
    def predicts(self) -> bool:
        """Whether ``predict`` takes it as it is (a preset must be trained first)."""
        return self.kind != registry.PRESET


def resolve(ref: str | Path) -> ModelRef:
    """The :class:`ModelRef` of ``ref``; InputError for a reference that names nothing (or a run directory
    without its checkpoint)."""
    from xtrack.pipeline.checkpoint import resolve_run

    ref = str(ref)
    p = Path(ref)
    e = registry.lookup(ref)
    if e is not None and e.kind == registry.SHIPPED:
        return ModelRef(ref, e.kind, e.name, resolve_run(e.name))
    if p.exists():
        return ModelRef(ref, RUN, p.resolve().name if p.is_dir() else p.stem, resolve_run(p))
    if e is None:
        raise InputError(ref, f"no such run, checkpoint or model: {predictable()}")
    return ModelRef(ref, e.kind, e.name)


def predictable() -> str:
    """What ``predict`` takes, every name spelt out (the end of its error lines)."""
    return (f"predict takes a run directory or .pt checkpoint of a trained preset ({', '.join(registry.preset_names())}: "
            f"`xtrack train WINDOWS --model NAME --out runs/NAME`), {registry.PRETRAINED!r} (the shipped model) or "
            f"a physics baseline ({', '.join(registry.names((registry.BASELINE,)))})")


def check_names(models: tuple[str, ...] | list[str], option: str = "--models") -> list[registry.Entry]:
    """The catalogue entries of the model names ``models`` (what ``run`` / ``crossval`` train or predict
    with); InputError naming ``option`` for unknown names or none."""
    bad = [m for m in models if registry.lookup(m) is None]
    if bad:
        raise InputError(option, f"unknown model(s) {', '.join(bad)}; known: {', '.join(registry.names())}")
    if not models:
        raise InputError(option, "no model given")
    return [registry.entry(m) for m in models]


def is_baseline(name: str) -> bool:
    """Whether a report's model name is a physics baseline's (drawn dashed, no attention sidecar)."""
    e = registry.lookup(name)
    return e is not None and e.kind == registry.BASELINE
