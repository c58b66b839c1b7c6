"""The model catalogue: every model name `xtrack` knows, what it is, and config -> model.

Three kinds of entry (:class:`Entry`):

* ``preset``: a learned model's frozen config and training recipe, defined by one module of
  :data:`MODEL_MODULES` (its ``PRESETS``, optional ``RECIPES`` and ``build(cfg)``);
* ``baseline``: a physics baseline (``model.physics``; predicts without training);
* ``shipped``: :data:`PRETRAINED`, the trained model shipped inside the package (its checkpoint is
  ``pipeline.checkpoint``'s business; it predicts without training).

Adding a model is one module and one line in :data:`MODEL_MODULES`. The modules are imported on the first use
of the catalogue, every one of them: a listed module that does not exist is an error, so a misspelt line
cannot drop a model silently. What a *reference* (a name or a run directory / checkpoint path) names is
resolved in one place above this layer, ``pipeline.catalogue.resolve``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, fields
from functools import lru_cache
from types import ModuleType
from typing import Any

from xtrack.model.base import TrajectoryModel
from xtrack.model.constants import PHYSICS_BASELINES, PRETRAINED
from xtrack.model.recipe import TrainRecipe

#: the modules that define learned models, one line each (the registration)
MODEL_MODULES: tuple[str, ...] = (
    "xtrack.model.xnet",
    "xtrack.model.xtrack_ctx",
    "xtrack.model.cs_lstm",
    "xtrack.model.two_channel",
    "xtrack.model.mha_lstm",
    "xtrack.model.stdan",
    "xtrack.model.wsip",
)

PRESET, BASELINE, SHIPPED = "preset", "baseline", "shipped"
#: names earlier versions listed, mapped to today's entry. "x-track-slstm-lstm" was the paper's ablation
#: name of X-TRACK itself (sLSTM encoder, LSTM decoder: the same config object as "x-track"); runs and
#: work directories written before it left the catalogue may still name it (train_config.json, --models).
ALIASES: dict[str, str] = {"x-track-slstm-lstm": "x-track"}
#: config fields earlier versions had and this one does not, per arch, with the one value it still computes:
#: a saved config (a checkpoint) that carries such a field at that value loads without it; any other value
#: asks for a variant that is gone, and is refused. X-TRACK / X-TRAJ's LeakyReLU after the output layer and
#: X-TRAJ's output read as absolute positions (``model.xnet``'s docstring: measured worse; no preset used them).
RETIRED_FIELDS: dict[str, dict[str, Any]] = {"xnet": {"output_activation": False, "xy_output": "delta"}}


@dataclass(frozen=True)
class Entry:
    """One catalogue entry: ``name``, ``kind`` (preset | baseline | shipped) and ``module`` (the module that
    defines it; the shipped model is an x-track-ctx checkpoint)."""

    name: str
    kind: str
    module: str

    @property
    def trained(self) -> bool:
        """A preset is trained by `xtrack train`; baselines and the shipped model only predict."""
        return self.kind == PRESET


@lru_cache(maxsize=1)
def _modules() -> tuple[ModuleType, ...]:
    found = []
    for name in MODEL_MODULES:
        try:
            found.append(importlib.import_module(name))
        except ModuleNotFoundError as e:
            if e.name == name:
                raise RuntimeError(f"model.registry.MODEL_MODULES lists {name!r}, which does not exist") from None
            raise
    return tuple(found)


@lru_cache(maxsize=1)
def _presets() -> dict[str, tuple[Any, ModuleType]]:
    out: dict[str, tuple[Any, ModuleType]] = {}
    for mod in _modules():
        for name, cfg in getattr(mod, "PRESETS", {}).items():
            if name in out:
                raise RuntimeError(f"preset {name!r} defined by {out[name][1].__name__} and {mod.__name__}")
            out[name] = (cfg, mod)
    return out


def _arch_table() -> dict[str, tuple[type, ModuleType]]:
    return {cfg.arch: (type(cfg), mod) for cfg, mod in _presets().values()}


@lru_cache(maxsize=1)
def catalogue() -> dict[str, Entry]:
    """Every entry by name: the presets (sorted), then the physics baselines, then the shipped model."""
    out = {name: Entry(name, PRESET, mod.__name__) for name, (_, mod) in sorted(_presets().items())}
    for name in (*PHYSICS_BASELINES, PRETRAINED):
        if name in out:
            raise RuntimeError(f"preset {name!r} of {out[name].module} shadows a catalogue entry")
    out |= {name: Entry(name, BASELINE, "xtrack.model.physics") for name in PHYSICS_BASELINES}
    out[PRETRAINED] = Entry(PRETRAINED, SHIPPED, "xtrack.model.xtrack_ctx")
    for old, new in ALIASES.items():
        if old in out or new not in out:
            raise RuntimeError(f"alias {old!r} -> {new!r} does not map an old name onto an entry")
    return out


def lookup(name: str) -> Entry | None:
    """The entry ``name`` (or its alias) names, None for any other name (e.g. a run's)."""
    return catalogue().get(ALIASES.get(name, name))


def entry(name: str, kinds: tuple[str, ...] = (PRESET, BASELINE, SHIPPED)) -> Entry:
    """The entry of ``name`` (aliases mapped) of one of ``kinds``; ValueError listing those known."""
    e = lookup(name)
    if e is None or e.kind not in kinds:
        what = "model preset" if kinds == (PRESET,) else "model"
        raise ValueError(f"unknown {what} {name!r}; known: {', '.join(names(kinds))}")
    return e


def names(kinds: tuple[str, ...] = (PRESET, BASELINE, SHIPPED)) -> list[str]:
    """The catalogue's names of ``kinds``, in catalogue order."""
    return [n for n, e in catalogue().items() if e.kind in kinds]


def preset_names() -> list[str]:
    return names((PRESET,))


def preset(name: str):
    """The frozen config of preset ``name``; unknown names raise ValueError listing the known ones."""
    return _presets()[entry(name, (PRESET,)).name][0]


def recipe(name: str) -> TrainRecipe:
    """The training recipe of preset ``name`` (its module's ``RECIPES`` entry, else ``TrainRecipe()``)."""
    name = entry(name, (PRESET,)).name
    return getattr(_presets()[name][1], "RECIPES", {}).get(name, TrainRecipe())


def config_from_dict(d: dict):
    """Rebuild a config from ``dataclasses.asdict`` output (e.g. a checkpoint), dispatching on d["arch"].
    Fields it lacks take their defaults; :data:`RETIRED_FIELDS` at their one value are dropped. Unknown keys
    raise ValueError (a checkpoint from a different version should not load silently), as does a retired
    field at another value."""
    table = _arch_table()
    arch = d.get("arch")
    if arch not in table:
        raise ValueError(f"unknown model arch {arch!r}; known: {', '.join(sorted(table))}")
    cls = table[arch][0]
    d = dict(d)
    for name, value in RETIRED_FIELDS.get(arch, {}).items():
        given = d.pop(name, value)
        if given != value:
            raise ValueError(f"config for arch {arch!r} asks for {name}={given!r}, a variant this version no "
                             f"longer has (only {name}={value!r})")
    known = {f.name for f in fields(cls)}
    extra = set(d) - known
    if extra:
        raise ValueError(f"config for arch {arch!r} has unknown fields: {', '.join(sorted(extra))}")
    return cls(**d)


def build_model(cfg) -> TrajectoryModel:
    """The model for config ``cfg`` (built by the module that defines its arch)."""
    table = _arch_table()
    if cfg.arch not in table:
        raise ValueError(f"unknown model arch {cfg.arch!r}; known: {', '.join(sorted(table))}")
    return table[cfg.arch][1].build(cfg)
