"""Tensor-level training pieces: seeding, seeded mini-batch order, optimiser and schedule, one epoch,
batched inference.

Nothing here sees files or the CLI (``pipeline.train`` drives it). Shapes follow ``model.batch``:
B scenarios, T_f future steps; positions in the local frame, metres.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import time
from collections.abc import Callable

import numpy as np
import torch

from xtrack.model import collective
from xtrack.model.augment import mirror
from xtrack.model.base import ModelOutput, Modes, TrajectoryModel
from xtrack.model.batch import WindowBatch
from xtrack.model.config_fields import check_choice
from xtrack.model.constants import INFERENCE_BATCH, MANEUVERS
from xtrack.model.metrics import ade, displacement_errors, fde
from xtrack.model.recipe import PRECISIONS, SCHEDULES


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch and ask torch for deterministic kernels where it has them."""
    # cuBLAS needs this before its first use to be deterministic
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    if hasattr(torch.backends, "cudnn"):
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    """(n,) int64 shuffled order for ``epoch``; a function of (seed, epoch) only, so a resumed run
    shuffles exactly like an uninterrupted one without carrying generator state."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(n, generator=g)


#: generator-seed offset between the passes of one epoch (``epoch_order``): far above any epoch count, so a
#: later pass never repeats another epoch's order
_PASS_SEED_STRIDE = 1_000_000_007


def epoch_order(maneuver: torch.Tensor, sampling: str, seed: int, epoch: int, passes: int = 1) -> torch.Tensor:
    """(passes * N,) int64 window indices of one epoch, a function of (seed, epoch, passes) only.

    "uniform": a permutation (every window once) per pass. "balanced": N draws with replacement per pass,
    each window with probability proportional to 1 / (count of its maneuver class), so the classes are
    equally likely (the balanced protocol the models are scored on, learned from a train split where
    keep-lane dominates). With ``passes`` > 1 (``model.recipe.epoch_passes``) the passes are concatenated,
    each drawn afresh; the first pass is the one-pass epoch's order.
    """
    if passes > 1:
        return torch.cat([epoch_order(maneuver, sampling, seed, epoch + j * _PASS_SEED_STRIDE)
                          for j in range(passes)])
    n = int(maneuver.numel())
    if sampling == "uniform":
        return epoch_permutation(n, seed, epoch)
    if sampling != "balanced":
        raise ValueError(f"sampling {sampling!r}: expected uniform or balanced")
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    counts = torch.bincount(maneuver.cpu(), minlength=len(MANEUVERS)).double()
    w = 1.0 / counts.clamp_min(1.0)[maneuver.cpu()]
    return torch.multinomial(w, n, replacement=True, generator=g)


def stream_order(maneuver: torch.Tensor, sampling: str, seed: int, epoch: int, epoch_steps: int,
                 batch_size: int) -> torch.Tensor:
    """(epoch_steps * batch_size,) int64 window indices of epoch ``epoch`` (1-based) of a run whose epochs
    are ``epoch_steps`` optimiser steps each (``TrainRecipe.epoch_steps``), a function of its arguments only.

    The run draws its mini-batches from one stream: pass p = 1, 2, ... over the N windows is
    ``epoch_order(maneuver, sampling, seed, p)``, the passes concatenated; epoch e is the stream's positions
    [(e - 1) * S * B, e * S * B) with S = epoch_steps, B = batch_size. So every epoch has S full mini-batches
    whatever N (a mini-batch may span two passes), the number of optimiser updates of a run is epochs x S,
    and a resumed run draws what an uninterrupted one would have.
    """
    n = int(maneuver.numel())
    if n == 0 or epoch_steps <= 0:
        raise ValueError(f"stream_order: {n} windows, epoch_steps {epoch_steps}: both must be > 0")
    lo = (epoch - 1) * epoch_steps * batch_size
    hi = lo + epoch_steps * batch_size
    first, last = lo // n, (hi - 1) // n  # 0-based passes the epoch touches
    order = torch.cat([epoch_order(maneuver, sampling, seed, p + 1) for p in range(first, last + 1)])
    return order[lo - first * n : hi - first * n]


def make_optimizer(model: torch.nn.Module, kind: str, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """Adam (L2 ``weight_decay``) or AdamW (decoupled); AdamW leaves biases and 1-d parameters (norm gains,
    embeddings' scales) undecayed, as is usual.

    The update runs as torch's fused kernel (one pass over all parameters; the same update as the
    per-parameter loop to float rounding, deterministic): x-track's 21 parameter tensors 1.13 -> 0.32 ms
    per step, x-track-ctx's 49 3.18 -> 0.71 ms (1 CPU thread, docs/benchmarks.md)."""
    params = [p for p in model.parameters() if p.requires_grad]
    fused = {"fused": True} if params and all(p.device.type in ("cpu", "cuda") and p.is_floating_point()
                                              for p in params) else {}
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, **fused)
    if kind == "adamw":
        decay = [p for p in params if p.ndim >= 2]
        rest = [p for p in params if p.ndim < 2]
        return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                                  {"params": rest, "weight_decay": 0.0}], lr=lr, **fused)
    raise ValueError(f"optimizer {kind!r}: expected adam or adamw")


def lr_lambda(schedule: str, total_steps: int, warmup_frac: float, min_ratio: float, decay: float = 1.0,
              epoch_steps: int = 1) -> Callable[[int], float]:
    """Multiplier of the peak lr at optimiser step ``k`` (for ``LambdaLR``): "constant" is 1 (after the
    linear warm-up over ``warmup_frac`` of the steps); "cosine" decays from 1 to ``min_ratio`` over the rest;
    "exponential" is ``decay`` ** (epochs completed), epochs of ``epoch_steps`` steps (torch's ExponentialLR
    stepped once per epoch)."""
    warm = int(round(warmup_frac * total_steps))

    def f(k: int) -> float:
        if k < warm:
            return (k + 1) / warm
        if schedule == "constant":
            return 1.0
        if schedule == "exponential":
            return decay ** (k // max(1, epoch_steps))
        t = min(1.0, (k - warm) / max(1, total_steps - warm))
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))

    check_choice("schedule", schedule, SCHEDULES)
    return f


def resolve_device(name: str, local_rank: int | None = None) -> torch.device:
    """'auto' -> cuda when available else cpu; 'cpu' / 'cuda' as given (ValueError if cuda is missing).
    ``local_rank`` (a data-parallel process on a node): CUDA device ``local_rank`` modulo the GPU count."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("CUDA is not available on this machine")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"unknown device {name!r}; expected auto, cpu or cuda")
    if name == "cuda" and local_rank is not None:
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device(name)


def autocast(precision: str, device: torch.device):
    """The context the forward pass runs in: nothing for "fp32", bfloat16 autocast for "bf16"."""
    if precision == "fp32":
        return contextlib.nullcontext()
    check_choice("precision", precision, PRECISIONS)  # "bf16" from here on
    return torch.autocast(device.type, dtype=torch.bfloat16)


def set_cuda_math(precision: str) -> None:
    """This process's CUDA float32 arithmetic for ``precision``: "fp32" is IEEE float32 throughout (no TF32 in
    cuBLAS matmuls or cuDNN, whose LSTMs would otherwise round their float32 matmuls to TF32's 10-bit
    mantissa), so GPU runs agree with CPU ones to float32 rounding; "bf16" lets what stays float32 use TF32.
    No effect on CPU computations."""
    tf32 = precision != "fp32"
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32


def _float32(out: ModelOutput) -> ModelOutput:
    """``out`` with bf16 / fp16 tensors promoted to float32, so that every loss is computed in float32."""
    def up(t):
        return t.float() if torch.is_tensor(t) and t.dtype in (torch.bfloat16, torch.float16) else t

    return ModelOutput(xy=up(out.xy), controls=up(out.controls), attention=out.attention,
                       extra={k: up(v) for k, v in out.extra.items()})


def model_loss(model: TrajectoryModel, mb: WindowBatch, precision: str = "fp32") -> torch.Tensor:
    """The training loss of ``model`` on ``mb`` (a scalar): the forward pass under ``autocast(precision)``,
    the loss itself in float32."""
    if precision == "fp32":
        out = model(mb)
    else:
        with autocast(precision, mb.fut_xy.device):
            out = _float32(model(mb))
    return model.loss(out, mb)[0]


class TrainingLoss(torch.nn.Module):
    """``model`` and its loss as one module, forward(mb) -> scalar loss: what ``DistributedDataParallel``
    wraps. DDP follows the autograd graph from the module's outputs to find parameters a step leaves out;
    from the loss that is exact (the model's other outputs, e.g. CS-LSTM's maneuver logits while it
    pre-trains on MSE, would otherwise count as used)."""

    def __init__(self, model: TrajectoryModel, precision: str = "fp32"):
        super().__init__()
        self.model = model
        self.precision = precision

    def forward(self, mb: WindowBatch) -> torch.Tensor:
        return model_loss(self.model, mb, self.precision)


def train_step(
    model: TrajectoryModel, optimizer: torch.optim.Optimizer, mb: WindowBatch, params: list[torch.Tensor],
    grad_clip: float = 0.0, scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    loss_fn: Callable[[WindowBatch], torch.Tensor] | None = None, weight: float = 1.0, precision: str = "fp32",
) -> torch.Tensor:
    """One optimiser step on ``mb``; returns the (unweighted) loss, detached, on the model's device.

    ``loss_fn``: mb -> loss (a ``DistributedDataParallel`` wrapper of ``TrainingLoss(model, precision)``;
    default :func:`model_loss`). ``weight``: factor on the loss before backward
    (``model.collective.shard_weight``).
    """
    optimizer.zero_grad(set_to_none=True)
    loss = model_loss(model, mb, precision) if loss_fn is None else loss_fn(mb)
    (loss if weight == 1.0 else loss * weight).backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    return loss.detach()


def mirror_rows(n: int, batch_size: int, mirror_p: float, aug_seed: tuple[int, int]) -> torch.Tensor:
    """(n,) bool on the CPU: which positions of an epoch's order of ``n`` windows are mirrored. Mini-batch k
    (positions k*batch_size ...) draws from its own generator seeded by (seed, epoch, k), so the draw is a
    function of the global mini-batch: resumed runs and every data-parallel split of it mirror alike."""
    parts = []
    for k, start in enumerate(range(0, n, batch_size)):
        g = torch.Generator().manual_seed((aug_seed[0] * 1_000_003 + aug_seed[1]) * 100_003 + k)
        parts.append(torch.rand(min(batch_size, n - start), generator=g) < mirror_p)
    return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.bool)


#: seconds between two progress callbacks (each one reads the loss back from the device)
PROGRESS_EVERY_S = 0.1


def train_epoch(
    model: TrajectoryModel,
    optimizer: torch.optim.Optimizer,
    batch: WindowBatch,
    batch_size: int,
    perm: torch.Tensor,
    deadline: float | None = None,
    on_step: Callable[[int, float], None] | None = None,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    grad_clip: float = 0.0,
    mirror_p: float = 0.0,
    aug_seed: tuple[int, int] = (0, 0),
    after_step: Callable[[torch.nn.Module], None] | None = None,
    loss_fn: Callable[[WindowBatch], torch.Tensor] | None = None,
    shard: tuple[int, int] = (0, 1),
    precision: str = "fp32",
) -> tuple[float, int, bool]:
    """One pass over ``batch`` (already on the model's device) in the order ``perm``.

    Per mini-batch: a seeded ``mirror_p`` share of its windows is mirrored (``model.augment``; the draw is
    a function of (seed, epoch) = ``aug_seed`` and the step, :func:`mirror_rows`, so a resumed run augments
    exactly like an uninterrupted one), the global gradient norm is clipped to ``grad_clip`` (0 = off) and
    ``scheduler`` (if any) steps after the optimiser, then ``after_step(model)`` (e.g. a weight average).

    Data parallel (``shard`` = (rank, world), world > 1; ``loss_fn`` the DDP wrapper, :func:`train_step`):
    ``perm`` is the global order, identical on every rank; each global mini-batch of ``batch_size`` is dealt out ``rank::world``
    (``model.collective.shard_rows``) and each rank's loss weighted by its share, so the averaged gradient
    is that of the single-process mini-batch. A rank whose share is empty (a last mini-batch smaller than
    ``world``) steps on one row with weight 0. The loss returned is the global one on every rank.

    Returns (mean training loss weighted by mini-batch size, number of mini-batches run, stopped early).
    ``deadline`` (time.monotonic() seconds) is checked before every mini-batch but the first (every rank
    stops together), so a run always makes progress; ``on_step(i, loss)`` (progress bar) is called at most
    every PROGRESS_EVERY_S seconds and after the last mini-batch, with the latest mini-batch's loss (this
    rank's share under data parallelism).
    """
    model.train()
    rank, world = shard
    dev = batch.hist_traj.device
    # float64 on the device, like a Python float: summing there avoids a device -> host sync per step
    total = torch.zeros((), dtype=torch.float64, device=dev)
    seen, steps = 0, 0
    rows_all = mirror_rows(perm.numel(), batch_size, mirror_p, aug_seed).to(dev) if mirror_p > 0 else None
    perm = perm.to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    t_shown = time.monotonic()
    stopped = False
    for start in range(0, perm.numel(), batch_size):
        if deadline is not None and steps > 0 and collective.any_rank(time.monotonic() > deadline, world):
            stopped = True
            break
        idx = perm[start : start + batch_size]
        rows = None if rows_all is None else rows_all[start : start + batch_size]
        weight, n_global = 1.0, idx.numel()
        if world > 1:
            sel = collective.shard_rows(n_global, rank, world)
            idx, rows = idx[sel], None if rows is None else rows[sel]
            weight = collective.shard_weight(idx.numel(), n_global, world)
            if idx.numel() == 0:  # DDP needs every rank's backward: one row that contributes nothing
                idx = perm[start : start + 1]
                rows = None if rows is None else rows_all[start : start + 1]
        mb = batch.index(idx)
        if rows is not None:
            mb = mirror(mb, rows)
        loss = train_step(model, optimizer, mb, params, grad_clip, scheduler, loss_fn, weight, precision)
        if after_step is not None:
            after_step(model)  # every rank alike: the weights are the same everywhere after the step
        n_rank = mb.batch_size if weight != 0.0 else 0
        total += loss.double() * n_rank
        seen += n_rank
        steps += 1
        if on_step is not None and (time.monotonic() - t_shown >= PROGRESS_EVERY_S
                                    or start + batch_size >= perm.numel()):
            on_step(steps, float(loss))
            t_shown = time.monotonic()
    total_f, seen_f = collective.all_sum([float(total), float(seen)], world)
    return total_f / max(seen_f, 1), steps, stopped


def predict_batched(
    model: torch.nn.Module, batch: WindowBatch, device: torch.device | str = "cpu",
    batch_size: int = INFERENCE_BATCH, details: bool = True,
) -> ModelOutput:
    """Run ``model`` once over ``batch`` in chunks under inference mode; everything returned is on the CPU.

    Returns xy (B, T_f, 2) float32 and controls (B, T_f, 2) float32 or None; with ``details`` also the
    attention (per layer (B, S, H) float32, or None when the model has none) and every ``extra`` tensor
    whose first dimension is the chunk's batch (e.g. X-TRACK's rollout ``states`` (B, T_f, 2)), each
    concatenated over the chunks, and a multi-modal model's ``modes`` (float32). ``details=False``
    (validation during training) keeps only xy and controls.
    """
    model.eval()
    xs, cs, atts, extras, modes = [], [], [], [], []
    with torch.inference_mode():
        for start in range(0, batch.batch_size, batch_size):
            mb = batch.index(slice(start, start + batch_size)).to(device)
            out = model(mb)
            xs.append(out.xy.float().cpu())
            cs.append(None if out.controls is None else out.controls.float().cpu())
            if details:
                atts.append([a.float().cpu() for a in out.attention] if out.attention else None)
                extras.append({k: v.cpu() for k, v in out.extra.items()
                               if torch.is_tensor(v) and v.shape[:1] == (mb.batch_size,)})
                modes.append(None if out.modes is None else out.modes.cpu())
    if not xs:
        return ModelOutput(xy=torch.zeros(0, batch.t_fut, 2), controls=None)
    controls = None if any(c is None for c in cs) else torch.cat(cs)
    attention = None
    if atts and all(a is not None for a in atts):
        attention = [torch.cat(layer) for layer in zip(*atts)]
    extra = {k: torch.cat([e[k] for e in extras]) for k in extras[0] if all(k in e for e in extras)} if extras else {}
    all_modes = Modes.cat(modes) if modes and all(m is not None for m in modes) else None
    return ModelOutput(xy=torch.cat(xs), controls=controls, attention=attention, extra=extra, modes=all_modes)


def evaluate_ade_fde(
    model: torch.nn.Module, batch: WindowBatch, device: torch.device | str = "cpu",
    batch_size: int = INFERENCE_BATCH, shard: tuple[int, int] = (0, 1),
) -> tuple[float, float]:
    """(ADE, FDE) in metres of ``model`` on ``batch`` (validation / early stopping).

    ``shard`` = (rank, world): each rank predicts its contiguous block of rows and the per-window errors
    are gathered in order, so every rank gets the same two numbers, computed as in one process.
    """
    rank, world = shard
    lo, hi = collective.block_rows(batch.batch_size, rank, world)
    part = batch if world == 1 else batch.index(slice(lo, hi))
    out = predict_batched(model, part, device, batch_size, details=False)
    err = displacement_errors(out.xy.double(), part.fut_xy.double().cpu())  # (n, T_f) m
    err = collective.gather_rows(err, batch.batch_size, world)
    # missing future steps (the literature's sample set) never count; every rank holds the whole mask
    mask = None if batch.fut_mask is None else batch.fut_mask.cpu()
    return ade(err, mask), fde(err, mask)
