"""The train stage's config (kept apart from ``pipeline.train`` so the CLI can read its defaults without
importing torch)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from xtrack.model.recipe import NO_INIT, OPTIMIZERS, PRECISIONS, SAMPLINGS, SCHEDULES, TrainRecipe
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


@dataclass(frozen=True)
class TrainConfig:
    """model: registry preset name. seed: seeds init, shuffling, augmentation. device: auto | cpu | cuda.
    max_minutes: wall-clock safety net of one invocation (None: none); a run it ends before its last epoch
    stops cleanly at a mini-batch boundary, keeps best/last, says so on stderr and records ``time_cap``
    (:func:`time_cap`) in train_config.json: its result depends on the machine's speed, unlike ``epochs``. init: run directory, .pt file or "pretrained" to start from (fine-tune), or
    "none" (random initialisation); None takes the preset's recipe (``TrainRecipe.init``; "none" whenever
    ``modes`` / ``mode_kind`` change the preset's head, which no shipped weights fit).
    modes / mode_kind: train a multi-modal variant of the preset (``model.modes``: K modes of kind "free" |
    "maneuver"); None keeps the preset's (1 = single-mode for every paper preset).
    The remaining fields are the training recipe (``model.recipe.TrainRecipe``, documented there); None
    takes the preset's own value (:meth:`resolved`)."""

    model: str = DEFAULT_MODEL
    seed: int = 0
    device: str = "auto"
    max_minutes: float | None = None
    init: str | None = None
    modes: int | None = None
    mode_kind: str | None = None
    epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    optimizer: str | None = None
    weight_decay: float | None = None
    grad_clip: float | None = None
    schedule: str | None = None
    warmup_frac: float | None = None
    min_lr_ratio: float | None = None
    patience: int | None = None
    mirror_p: float | None = None
    sampling: str | None = None
    ema_epochs: float | None = None
    min_val_windows: int | None = None
    min_epoch_steps: int | None = None
    epoch_steps: int | None = None
    lr_decay: float | None = None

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
        checks = (
            ("--epochs", c.epochs >= 1, c.epochs), ("--batch-size", c.batch_size >= 1, c.batch_size),
            ("--lr", c.lr > 0 and math.isfinite(c.lr), c.lr), ("--patience", c.patience >= 1, c.patience),
            ("--weight-decay", c.weight_decay >= 0, c.weight_decay), ("--grad-clip", c.grad_clip >= 0, c.grad_clip),
            ("--warmup-frac", 0 <= c.warmup_frac < 1, c.warmup_frac),
            ("--min-lr-ratio", 0 <= c.min_lr_ratio <= 1, c.min_lr_ratio),
            ("--mirror-p", 0 <= c.mirror_p <= 1, c.mirror_p),
            ("--ema-epochs", c.ema_epochs >= 0, c.ema_epochs),
            ("--min-val-windows", c.min_val_windows >= 0, c.min_val_windows),
            ("--min-epoch-steps", c.min_epoch_steps >= 0, c.min_epoch_steps),
            ("--epoch-steps", c.epoch_steps >= 0, c.epoch_steps),
            ("--lr-decay", 0 < c.lr_decay <= 1, c.lr_decay),
            ("--seed", c.seed >= 0, c.seed),
            ("--modes", c.modes is None or c.modes >= 1, c.modes),
            ("--max-minutes", c.max_minutes is None or c.max_minutes >= 0, c.max_minutes),
        )
        for opt, ok, val in checks:
            if not ok:
                raise InputError(opt, f"out of range: {val}")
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
        for opt, val, allowed in (("--optimizer", c.optimizer, OPTIMIZERS), ("--schedule", c.schedule, SCHEDULES),
                                  ("--sampling", c.sampling, SAMPLINGS)):
            if val not in allowed:
                raise InputError(opt, f"{val!r}: expected one of {', '.join(allowed)}")
        return self


@dataclass(frozen=True)
class TrainRuntime:
    """How a run is executed, apart from what it trains (may change on --resume, like the device).
    precision: "fp32" | "bf16" (the forward pass under bfloat16 autocast, ``model.recipe.PRECISIONS``).
    nproc: data-parallel processes on this node (``xtrack train --nproc``; 1 = one ordinary process)."""

    precision: str = "fp32"
    nproc: int = 1

    def validate(self) -> TrainRuntime:
        if self.precision not in PRECISIONS:
            raise InputError("--precision", f"{self.precision!r}: expected one of {', '.join(PRECISIONS)}")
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
