"""The training recipe a model preset is meant to be trained with (optimiser, schedule, clipping, ...).

A recipe belongs to the preset, like its layer sizes: the paper's presets keep the paper's recipe (Adam,
lr 1e-3, batch 32, no clipping, constant learning rate; epochs and early stopping, which the paper does not
give, are this project's), the baselines their original code's, and the
presets of this project their own. ``xtrack train`` starts from the preset's recipe; every field can be
overridden on the command line. Model modules expose ``RECIPES: dict[preset name, TrainRecipe]``; a
preset without an entry trains with ``TrainRecipe()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from xtrack.model.config_fields import choice_problem, setting

OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("constant", "cosine", "exponential")
SAMPLINGS = ("uniform", "balanced")
#: how a run computes, not part of a recipe: "fp32" everywhere, or "bf16": the networks' forward pass under
#: bfloat16 autocast (matmuls in bf16; kinematic rollouts, sLSTM states and losses in float32 or wider)
PRECISIONS = ("fp32", "bf16")
#: where a run computes: "auto" (a GPU when there is one, else the CPU), "cpu" or "cuda"
DEVICES = ("auto", "cpu", "cuda")
#: ``TrainRecipe.init`` for a random initialisation (the model's own)
NO_INIT = "none"


@dataclass(frozen=True)
class TrainRecipe:
    """epochs: passes over the train split. batch_size: windows per optimiser step. lr: peak learning rate.
    optimizer: "adam" | "adamw" (decoupled weight decay). weight_decay: L2 (adam) or decoupled (adamw).
    grad_clip: max global gradient norm (0 = no clipping). schedule: "constant" | "cosine" (per step, from
    lr to lr * min_lr_ratio over the whole run, after ``warmup_frac`` of the steps of linear warm-up) |
    "exponential" (lr x ``lr_decay`` ** (epochs done), stepped at each epoch's end like torch's ExponentialLR:
    STDAN's recipe). lr_decay: factor per epoch of the "exponential" schedule (unused by the others).
    patience: epochs without a better validation ADE before early stopping.
    mirror_p: probability that a training window is mirrored left <-> right (0 = off; it can hurt where
    traffic is not left-right symmetric, e.g. keep-right rules). sampling: "uniform" (every window once
    per epoch) or "balanced" (windows drawn with replacement so that each maneuver class is equally
    likely: the balanced test protocol, learned from an unbalanced train split).
    ema_epochs: 0 = off; else validation, best.pt and predictions use an exponential moving average of
    the weights with a horizon of that many epochs (decay per step 1 - 1 / (ema_epochs * steps per
    epoch)): on small validation sets the epoch-to-epoch noise of the raw weights decides which epoch
    "wins"; the average moves smoothly.
    min_val_windows: with fewer validation windows than this, the validation ADE is too noisy to pick an
    epoch (on 9 windows its epoch-to-epoch spread exceeds the differences it should detect): the run then
    trains all ``epochs`` without early stopping and best.pt is the last epoch (a warning says so).
    0 = always select on validation.
    min_epoch_steps: an epoch is at least this many optimiser steps: a train split smaller than
    ``min_epoch_steps`` x ``batch_size`` windows is passed over several times per epoch (each pass in a fresh
    order, :func:`epoch_passes`), so a small data set gets the optimiser steps the recipe was designed for
    while epochs, patience, the schedule and the weight average keep their meaning. 0 = one pass per epoch.
    epoch_steps: > 0: every epoch is exactly this many optimiser steps, whatever the size of the train
    split, so the run's budget is ``epochs x epoch_steps`` optimiser updates (a recipe stated in updates, as
    the baselines' are: their original code's number of updates, or what of it this machine affords, not
    its number of passes over a data set 10^3 times larger). The mini-batches are drawn from one seeded
    stream of shuffled passes over the split, cut into epochs (:func:`model.training.stream_order`; a
    mini-batch may span two passes), validation and checkpoint selection happen after each epoch, and a
    loss schedule in epochs (CS-LSTM's MSE pre-training) is in steps too. It overrides ``min_epoch_steps``;
    0 = epochs are passes over the split.
    init: the weights training starts from: ``"none"`` (random initialisation) or ``"pretrained"`` (the
    shipped simulation-trained model, ``pipeline/pretrained/``; only for the preset it was trained as).
    ``xtrack train --init`` overrides it with a run directory, a checkpoint or ``none``.
    """

    # help and bounds are the command line's too (``cli.options``); ``TrainConfig.validate`` checks the bounds
    epochs: int = setting(30, "training epochs", lo=1)
    batch_size: int = setting(32, "windows per optimiser step", lo=1)
    lr: float = setting(1e-3, "peak learning rate", lo=0.0, lo_open=True, hi=math.inf, hi_open=True)
    optimizer: str = setting("adam", "optimiser (adamw: decoupled weight decay)", choices=OPTIMIZERS)
    weight_decay: float = setting(0.0, "weight decay", lo=0.0)
    grad_clip: float = setting(0.0, "max gradient norm, 0 = off", lo=0.0)
    schedule: str = setting("constant", "learning-rate schedule", choices=SCHEDULES)
    warmup_frac: float = setting(0.0, "share of steps of linear warm-up", lo=0.0, hi=1.0, hi_open=True)
    min_lr_ratio: float = setting(0.0, "cosine: the last learning rate / lr", lo=0.0, hi=1.0)
    # The paper gives no early stopping. 30 (= epochs: train every epoch, keep the best on validation) was
    # chosen on the simulated highway's validation split (seeds 11/12, not the test seed): the paper's
    # X-TRACK's validation ADE moves by up to 0.3 m from epoch to epoch, so a patience of 5 stopped it at
    # epoch 9 (best 0.968 m, epoch 4) while it kept improving to 0.843 m at epoch 27.
    patience: int = setting(30, "early-stopping patience in epochs", lo=1)
    mirror_p: float = setting(0.0, "probability of mirroring a training window left<->right", lo=0.0, hi=1.0)
    sampling: str = setting("uniform", "training windows drawn uniformly or balanced (maneuver classes equally "
                            "likely)", choices=SAMPLINGS)
    ema_epochs: float = setting(0.0, "horizon of the weight average used for validation and best.pt, epochs; "
                                "0 = off", lo=0.0)
    min_val_windows: int = setting(0, "with fewer validation windows, train all epochs and keep the last", lo=0)
    min_epoch_steps: int = setting(0, "optimiser steps an epoch has at least: a small train split is passed over "
                                   "several times per epoch; 0 = one pass", lo=0)
    init: str = setting(NO_INIT, f"weights to start from: {NO_INIT!r} (random) or 'pretrained' (the shipped model)")
    epoch_steps: int = setting(0, "optimiser steps of every epoch, whatever the train split's size (the budget is "
                               "epochs x epoch-steps updates); 0 = an epoch is a pass", lo=0)
    lr_decay: float = setting(1.0, "learning-rate factor per epoch of the exponential schedule", lo=0.0,
                              lo_open=True, hi=1.0)

    def __post_init__(self) -> None:
        bad = choice_problem(self)
        if bad:
            raise ValueError(" ".join(bad))  # "optimizer 'sgd': expected one of adam, adamw"
        if not self.init:
            raise ValueError(f"init {self.init!r}: expected {NO_INIT!r}, 'pretrained' or a run")


def steps_per_epoch(n_windows: int, batch_size: int, min_epoch_steps: int, epoch_steps: int) -> int:
    """Optimiser steps of one epoch: ``epoch_steps`` when it is set (> 0), whatever ``n_windows``; else the
    mini-batches of :func:`epoch_passes` passes over ``n_windows`` windows (the last one of the epoch may be
    short)."""
    if epoch_steps > 0:
        return epoch_steps
    return -(-epoch_passes(n_windows, batch_size, min_epoch_steps) * n_windows // batch_size)


def epoch_passes(n_windows: int, batch_size: int, min_epoch_steps: int) -> int:
    """Passes over a train split of ``n_windows`` per epoch: the fewest that give at least
    ``min_epoch_steps`` mini-batches of ``batch_size`` (1 for an empty split or min_epoch_steps = 0)."""
    if n_windows <= 0 or min_epoch_steps <= 0:
        return 1
    return max(1, -(-min_epoch_steps * batch_size // n_windows))
