"""The train stage's config (kept apart from ``pipeline.train`` so the CLI can read its defaults without
importing torch)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from xtrack.model.config_fields import bounds, choice_problem, field_of, setting
from xtrack.model.constants import MODE_KINDS
from xtrack.model.recipe import DEVICES, NO_INIT, PRECISIONS, TrainRecipe
from xtrack.pipeline.errors import COUNT_MAX, SEED_MAX, InputError, check_at_most, check_int

#: the model `xtrack train`, `run`, `demo` and `crossval` train when none is named: the context-aware
#: X-TRACK this project recommends (the paper's presets stay available by name)
DEFAULT_MODEL = "x-track-ctx"
RECIPE_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TrainRecipe))
#: the most modes a multi-modal head may have (each is a full kinematic rollout)
MAX_MODES = 64
#: the largest learning rate, weight decay or gradient clip accepted (orders beyond any useful value, far
#: inside float32: 1e300 overflowed into a torch RuntimeError)
OPTIMISER_MAX = 1e6
#: the most processes `train --nproc` starts on one machine (2^70 was accepted and never started)
MAX_NPROC = 1024


#: what an unset recipe field of :class:`TrainConfig` takes (``unset`` metadata: the help's default)
PRESET_RECIPE = "the preset's recipe, see `xtrack models`"


def _recipe_overrides(cls):
    """Add every ``TrainRecipe`` field (except ``init``, which ``cls`` declares itself) to ``cls`` as an
    optional override: type ``<recipe type> | None``, default None (= the preset's value), the recipe
    field's help and bounds. The recipe's fields are so stated once; the order is the recipe's."""
    notes = dict(cls.__dict__.get("__annotations__", {}))
    for f in fields(TrainRecipe):
        if f.name not in notes:
            notes[f.name] = f"{f.type} | None"
            setattr(cls, f.name, field(default=None, metadata={**f.metadata, "unset": PRESET_RECIPE}))
    cls.__annotations__ = notes
    return cls


@dataclass(frozen=True)
@_recipe_overrides
class TrainConfig:
    """model: registry preset name. seed: seeds init, shuffling, augmentation. device: auto | cpu | cuda.
    max_minutes: wall-clock safety net of one invocation (None: none); a run it ends before its last epoch
    stops cleanly at a mini-batch boundary, keeps best/last, says so on stderr and records ``time_cap``
    (:func:`time_cap`) in train_config.json: its result depends on the machine's speed, unlike ``epochs``. init: run directory, .pt file or "pretrained" to start from (fine-tune), or
    "none" (random initialisation); None takes the preset's recipe (``TrainRecipe.init``; "none" whenever
    ``modes`` / ``mode_kind`` change the preset's head, which no shipped weights fit).
    modes / mode_kind: train a multi-modal variant of the preset (``model.modes``: K modes of kind "free" |
    "maneuver"); None keeps the preset's (1 = single-mode for every paper preset).
    Then every field of the training recipe (``model.recipe.TrainRecipe``, documented there) but ``init``,
    as an optional override added by :func:`_recipe_overrides`: None takes the preset's own value
    (:meth:`resolved`)."""

    model: str = setting(DEFAULT_MODEL, "model preset")
    seed: int = setting(0, "random seed", lo=0)
    device: str = setting("auto", "where to compute (auto: a GPU when there is one)", choices=DEVICES)
    max_minutes: float | None = setting(
        None, "wall-clock safety net: stop cleanly at a mini-batch boundary after this many minutes, say so and "
        "record it in train_config.json (the result then depends on the machine's speed; --epochs does not)", lo=0.0)
    init: str | None = setting(
        None, "start from this run directory, .pt checkpoint or 'pretrained' (the shipped model; fine-tune), or "
        f"{NO_INIT!r} (random start)", unset=PRESET_RECIPE)
    modes: int | None = setting(
        None, "train a multi-modal variant with K modes, each through the kinematic layer, e.g. --modes 6 "
        "(kinematic presets)", lo=1, unset="the preset's, 1 for the paper's")
    mode_kind: str | None = setting(
        None, "kind of modes: free = learned, winner-takes-all; maneuver = keep/left/right x hold/brake, needs "
        "--modes 6", choices=MODE_KINDS, unset=MODE_KINDS[0])

    def recipe(self) -> TrainRecipe:
        """The preset's recipe with this config's overrides (InputError for an unknown preset)."""
        from xtrack.model.registry import recipe

        try:
            base = recipe(self.model)
        except ValueError as e:
            raise InputError("--model", str(e)) from None
        over = {f: getattr(self, f) for f in RECIPE_FIELDS if getattr(self, f) is not None}
        # --modes / --mode-kind keep the preset's starting weights: a multi-modal head starts new on the
        # single-mode network's encoder, interaction and decoder (``pipeline.finetune.shared_init``)
        try:
            return replace(base, **over)
        except ValueError as e:  # TrainRecipe names the field first: "optimizer 'sgd': expected one of ..."
            field = str(e).split(" ", 1)[0]
            raise InputError(f"--{field.replace('_', '-')}", str(e)) from None

    def model_config(self):
        """The preset's model config with ``modes`` / ``mode_kind`` applied (InputError for an unknown
        preset, or one without a multi-modal head)."""
        from dataclasses import fields as dc_fields

        from xtrack.model.registry import preset

        try:
            cfg = preset(self.model)
        except ValueError as e:
            raise InputError("--model", str(e)) from None
        upd = {k: v for k, v in (("modes", self.modes), ("mode_kind", self.mode_kind)) if v is not None}
        if not upd:
            return cfg
        if self.mode_kind == "maneuver" and self.modes is None:
            from xtrack.model.modes import MANEUVER_MODES

            upd["modes"] = len(MANEUVER_MODES)  # the maneuver modes are a fixed set
        if "modes" not in {f.name for f in dc_fields(cfg)}:
            raise InputError("--modes", f"model {self.model!r} has no multi-modal head (kinematic presets only)")
        try:
            return replace(cfg, **upd)
        except ValueError as e:
            raise InputError("--modes", f"model {self.model!r}: {e}") from None

    def resolved(self) -> TrainConfig:
        """This config with every recipe field filled in (what a run records and a resume keeps)."""
        r = self.recipe()
        return replace(self, **{f: getattr(r, f) for f in RECIPE_FIELDS})

    def validate(self) -> TrainConfig:
        c = self.resolved()
        # the recipe's bounds first, then the config's own (``bounds`` metadata of each field)
        own = [f for f in fields(self) if f.name not in RECIPE_FIELDS]
        for f in [*(field_of(TrainConfig, n) for n in RECIPE_FIELDS if n != "init"), *own]:
            val, ok = getattr(c, f.name), bounds(f)
            if ok is not None and val is not None and val not in ok:
                raise InputError(f"--{f.name.replace('_', '-')}", f"out of range: {val}")
        check_int(c.seed, "--seed", 0, SEED_MAX)
        # the optimiser's numbers become float32 state: finite and far inside its range (3.4e38)
        for opt, val in (("--lr", c.lr), ("--weight-decay", c.weight_decay), ("--grad-clip", c.grad_clip)):
            check_at_most(val, opt, OPTIMISER_MAX)
        if c.max_minutes is not None:
            check_at_most(c.max_minutes, "--max-minutes", 1e7, " min")
        for opt, val in (("--epochs", c.epochs), ("--batch-size", c.batch_size), ("--patience", c.patience),
                         ("--min-val-windows", c.min_val_windows), ("--min-epoch-steps", c.min_epoch_steps),
                         ("--epoch-steps", c.epoch_steps)):
            check_int(val, opt, 0, COUNT_MAX)
        if c.modes is not None:
            check_int(c.modes, "--modes", 1, MAX_MODES)
        if (c.modes, c.mode_kind) != (None, None) and c.init == NO_INIT:
            c.model_config()  # a preset without a multi-modal head, or an invalid kind / count
        return self


@dataclass(frozen=True)
class TrainRuntime:
    """How a run is executed, apart from what it trains (may change on --resume, like the device).
    precision: "fp32" | "bf16" (the forward pass under bfloat16 autocast, ``model.recipe.PRECISIONS``).
    nproc: data-parallel processes on this node (``xtrack train --nproc``; 1 = one ordinary process)."""

    precision: str = setting("fp32", "bf16 runs the forward pass under bfloat16 autocast", choices=PRECISIONS)
    nproc: int = setting(1, "data-parallel processes on this node, started by torchrun (several nodes: run "
                         "torchrun yourself, see the README)", lo=1, hi=MAX_NPROC)

    def validate(self) -> TrainRuntime:
        bad = choice_problem(self)
        if bad:
            raise InputError(f"--{bad[0]}", bad[1])
        if self.nproc < 1:
            raise InputError("--nproc", f"out of range: {self.nproc}")
        check_int(self.nproc, "--nproc", 1, MAX_NPROC)
        return self


#: fields that define the training trajectory: a resumed run must keep them
FIXED_ON_RESUME = ("model", "seed", "modes", "mode_kind", *[f for f in RECIPE_FIELDS if f != "epochs"])


def time_cap(cfg: TrainConfig, epoch: int, steps: int, planned_steps: int) -> dict:
    """The ``time_cap`` record of ``train_config.json`` for a run the wall-clock cap ended in ``epoch`` after
    ``steps`` optimiser steps in all (``cfg.epochs`` epochs, ``planned_steps`` steps planned)."""
    return {"max_minutes": cfg.max_minutes, "epoch": epoch, "epochs": cfg.epochs, "steps": steps,
            "planned_steps": planned_steps}


def time_cap_text(cap: dict) -> str:
    """One line on a ``time_cap`` record, e.g. for the run's warning and the report's footnote."""
    return (f"the wall-clock cap (max_minutes {cap['max_minutes']:g}) stopped training at epoch {cap['epoch']} "
            f"of {cap['epochs']} (step {cap['steps']} of {cap['planned_steps']}), so the result depends on "
            "this machine's speed")
