"""Model registry: every preset name -> frozen config, config -> model.

Model modules are imported lazily on first use; a module that does not exist (yet) is skipped, but an
error *inside* an existing module is raised, not hidden.
"""

from __future__ import annotations

import importlib
from dataclasses import asdict, fields
from functools import lru_cache
from types import ModuleType
from typing import Any

from xtrack.model.base import TrajectoryModel
from xtrack.model.recipe import TrainRecipe

MODEL_MODULES: tuple[str, ...] = ("xtrack.model.xnet", "xtrack.model.xtrack_ctx", "xtrack.model.cs_lstm", "xtrack.model.two_channel", "xtrack.model.mha_lstm",
                                  "xtrack.model.stdan", "xtrack.model.wsip")


@lru_cache(maxsize=1)
def _modules() -> tuple[ModuleType, ...]:
    found = []
    for name in MODEL_MODULES:
        try:
            found.append(importlib.import_module(name))
        except ModuleNotFoundError as e:
            if e.name != name:  # the module exists but one of its own imports is missing
                raise
    return tuple(found)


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


def preset_names() -> list[str]:
    return sorted(_presets())


def preset(name: str):
    """The frozen config of preset ``name``; unknown names raise ValueError listing the known ones."""
    table = _presets()
    if name not in table:
        raise ValueError(f"unknown model preset {name!r}; known: {', '.join(sorted(table))}")
    return table[name][0]


def recipe(name: str) -> TrainRecipe:
    """The training recipe of preset ``name`` (its module's ``RECIPES`` entry, else ``TrainRecipe()``)."""
    table = _presets()
    if name not in table:
        raise ValueError(f"unknown model preset {name!r}; known: {', '.join(sorted(table))}")
    return getattr(table[name][1], "RECIPES", {}).get(name, TrainRecipe())


def config_from_dict(d: dict):
    """Rebuild a config from ``dataclasses.asdict`` output (e.g. a checkpoint), dispatching on d["arch"].
    Unknown keys raise ValueError (a checkpoint from a different version should not load silently)."""
    table = _arch_table()
    arch = d.get("arch")
    if arch not in table:
        raise ValueError(f"unknown model arch {arch!r}; known: {', '.join(sorted(table))}")
    cls = table[arch][0]
    known = {f.name for f in fields(cls)}
    extra = set(d) - known
    if extra:
        raise ValueError(f"config for arch {arch!r} has unknown fields: {', '.join(sorted(extra))}")
    return cls(**d)


def config_to_dict(cfg) -> dict:
    return asdict(cfg)


def build_model(cfg) -> TrajectoryModel:
    """The model for config ``cfg`` (built by the module that defines its arch)."""
    table = _arch_table()
    if cfg.arch not in table:
        raise ValueError(f"unknown model arch {cfg.arch!r}; known: {', '.join(sorted(table))}")
    return table[cfg.arch][1].build(cfg)
