"""Tensor-level training pieces: seeding, seeded mini-batch order, optimiser and schedule, one epoch,
batched inference.

Nothing here sees files or the CLI (``pipeline.train`` drives it). Shapes follow ``model.batch``:
B scenarios, T_f future steps; positions in the local frame, metres.
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable

import numpy as np
import torch

from xtrack.model.augment import mirror
from xtrack.model.base import ModelOutput, Modes, TrajectoryModel
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import MANEUVERS
from xtrack.model.metrics import ade, displacement_errors, fde

INFERENCE_BATCH = 1024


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


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    """(n,) int64 shuffled order for ``epoch``; a function of (seed, epoch) only, so a resumed run
    shuffles exactly like an uninterrupted one without carrying generator state."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(n, generator=g)


def epoch_order(maneuver: torch.Tensor, sampling: str, seed: int, epoch: int) -> torch.Tensor:
    """(N,) int64 window indices of one epoch, a function of (seed, epoch) only.

    "uniform": a permutation (every window once). "balanced": N draws with replacement, each window with
    probability proportional to 1 / (count of its maneuver class), so the classes are equally likely (the
    balanced protocol the models are scored on, learned from a train split where keep-lane dominates).
    """
    n = int(maneuver.numel())
    if sampling == "uniform":
        return epoch_permutation(n, seed, epoch)
    if sampling != "balanced":
        raise ValueError(f"sampling {sampling!r}: expected uniform or balanced")
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    counts = torch.bincount(maneuver.cpu(), minlength=len(MANEUVERS)).double()
    w = 1.0 / counts.clamp_min(1.0)[maneuver.cpu()]
    return torch.multinomial(w, n, replacement=True, generator=g)


def make_optimizer(model: torch.nn.Module, kind: str, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """Adam (L2 ``weight_decay``) or AdamW (decoupled); AdamW leaves biases and 1-d parameters (norm gains,
    embeddings' scales) undecayed, as is usual."""
    params = [p for p in model.parameters() if p.requires_grad]
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    if kind == "adamw":
        decay = [p for p in params if p.ndim >= 2]
        rest = [p for p in params if p.ndim < 2]
        return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                                  {"params": rest, "weight_decay": 0.0}], lr=lr)
    raise ValueError(f"optimizer {kind!r}: expected adam or adamw")


def lr_lambda(schedule: str, total_steps: int, warmup_frac: float, min_ratio: float) -> Callable[[int], float]:
    """Multiplier of the peak lr at optimiser step ``k`` (for ``LambdaLR``): "constant" is 1 (after the
    linear warm-up over ``warmup_frac`` of the steps); "cosine" decays from 1 to ``min_ratio`` over the rest."""
    warm = int(round(warmup_frac * total_steps))

    def f(k: int) -> float:
        if k < warm:
            return (k + 1) / warm
        if schedule == "constant":
            return 1.0
        t = min(1.0, (k - warm) / max(1, total_steps - warm))
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))

    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule {schedule!r}: expected constant or cosine")
    return f


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available else cpu; 'cpu' / 'cuda' as given (ValueError if cuda is missing)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("CUDA is not available on this machine")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"unknown device {name!r}; expected auto, cpu or cuda")
    return torch.device(name)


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
) -> tuple[float, int, bool]:
    """One pass over ``batch`` (already on the model's device) in the order ``perm``.

    Per mini-batch: a seeded ``mirror_p`` share of its windows is mirrored (``model.augment``; the
    generator is a function of ``aug_seed`` = (seed, epoch) and the step, so a resumed run augments
    exactly like an uninterrupted one), the global gradient norm is clipped to ``grad_clip`` (0 = off) and
    ``scheduler`` (if any) steps after the optimiser, then ``after_step(model)`` (e.g. a weight average).
    Returns (mean training loss weighted by mini-batch size, number of mini-batches run, stopped early).
    ``deadline`` (time.monotonic() seconds) is checked before every mini-batch but the first, so a run
    always makes progress; ``on_step(i, loss)`` is called after each mini-batch (progress bar).
    """
    model.train()
    total, seen, steps = 0.0, 0, 0
    perm = perm.to(batch.hist_traj.device)
    params = [p for p in model.parameters() if p.requires_grad]
    for start in range(0, perm.numel(), batch_size):
        if deadline is not None and steps > 0 and time.monotonic() > deadline:
            return (total / max(seen, 1)), steps, True
        mb = batch.index(perm[start : start + batch_size])
        if mirror_p > 0:
            g = torch.Generator().manual_seed((aug_seed[0] * 1_000_003 + aug_seed[1]) * 100_003 + steps)
            rows = torch.rand(mb.batch_size, generator=g) < mirror_p
            mb = mirror(mb, rows.to(mb.fut_xy.device))
        optimizer.zero_grad(set_to_none=True)
        out = model(mb)
        loss, _ = model.loss(out, mb)
        loss.backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        if after_step is not None:
            after_step(model)
        lv = float(loss.detach())
        total += lv * mb.batch_size
        seen += mb.batch_size
        steps += 1
        if on_step is not None:
            on_step(steps, lv)
    return total / max(seen, 1), steps, False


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
    batch_size: int = INFERENCE_BATCH,
) -> tuple[float, float]:
    """(ADE, FDE) in metres of ``model`` on ``batch`` (validation / early stopping)."""
    out = predict_batched(model, batch, device, batch_size, details=False)
    err = displacement_errors(out.xy.double(), batch.fut_xy.double().cpu())
    return ade(err), fde(err)
