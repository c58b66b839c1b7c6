"""The interface every trajectory model implements (X-TRACK, X-TRAJ, ablations and learned baselines).

A model is an ``nn.Module`` built from one frozen config dataclass (a :class:`ModelConfig`). It consumes a
:class:`WindowBatch` (raw physical units; the model normalises its inputs itself with buffers fitted on the
train split, so the normalisation is saved inside the state dict) and returns a :class:`ModelOutput`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import ClassVar

import torch
from torch import nn

from xtrack.model.batch import WindowBatch


def check_choice(name: str, value: str, allowed) -> None:
    """ValueError unless ``value`` (of option ``name``) is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} {value!r}: expected one of {', '.join(allowed)}")


@dataclass(frozen=True)
class ModelConfig:
    """The base of every model config (frozen; round-trips through ``dataclasses.asdict`` and
    ``model.registry.config_from_dict``). What they all check on construction is here:

    * ``arch``, the catalogue key of the module that builds the config: each config redeclares it with its
      own value as the default (a redeclared field keeps its place: arch stays the first field) and
      refuses any other;
    * ``CHOICES`` (a class attribute, not a field): field name -> the values it may take;
    * tuple-of-float fields come back from JSON (a checkpoint's config) as lists: stored as tuples again, so
      the config stays hashable and equal to the preset it was saved from.
    """

    arch: str = ""
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {}

    def __post_init__(self) -> None:
        want = type(self).__dataclass_fields__["arch"].default
        if self.arch != want:
            raise ValueError(f"arch {self.arch!r}: {type(self).__name__} needs {want!r}")
        for f in fields(self):
            if isinstance(f.default, tuple) and all(isinstance(v, float) for v in f.default):
                object.__setattr__(self, f.name, tuple(float(v) for v in getattr(self, f.name)))
        for name, allowed in self.CHOICES.items():
            check_choice(name, getattr(self, name), allowed)


@dataclass
class Modes:
    """K modes of B windows. xy (B, K, T_f, 2) local m; prob (B, K) (sums to 1 per window); controls
    (B, K, T_f, 2) bounded (a_lon m/s^2, yaw rate rad/s) and states (B, K, T_f, 2) rollout speed m/s /
    heading rad, or None; scale (B, K, T_f, 2) Laplace scale of x / y, m, or None; lateral (B, K) int64
    index into MANEUVERS and braking (B, K) bool of maneuver-conditioned modes, or None."""

    xy: torch.Tensor
    prob: torch.Tensor
    controls: torch.Tensor | None = None
    states: torch.Tensor | None = None
    scale: torch.Tensor | None = None
    lateral: torch.Tensor | None = None
    braking: torch.Tensor | None = None

    @property
    def count(self) -> int:
        return self.xy.shape[1]

    def _map(self, f: Callable[[torch.Tensor], torch.Tensor]) -> Modes:
        return Modes(**{fl.name: None if getattr(self, fl.name) is None else f(getattr(self, fl.name))
                        for fl in fields(self)})

    def cpu(self) -> Modes:
        """Every tensor on the CPU, floats as float32 (what predict writes)."""
        return self._map(lambda t: (t.float() if t.is_floating_point() else t).cpu())

    def by_probability(self) -> Modes:
        """The same modes reordered per window, most likely first (ties keep the model's order)."""
        order = torch.sort(self.prob, dim=1, descending=True, stable=True).indices  # (B, K)

        def take(t: torch.Tensor) -> torch.Tensor:
            idx = order.view(*order.shape, *[1] * (t.ndim - 2)).expand(*order.shape, *t.shape[2:])
            return torch.gather(t, 1, idx)

        return self._map(take)

    @staticmethod
    def cat(parts: list[Modes]) -> Modes:
        """Concatenate the windows of several ``Modes`` (same K and fields)."""
        return Modes(**{fl.name: None if getattr(parts[0], fl.name) is None
                        else torch.cat([getattr(p, fl.name) for p in parts]) for fl in fields(Modes)})


@dataclass
class ModelOutput:
    """xy: (B, T_f, 2) predicted centre, local frame, m.
    controls: (B, T_f, 2) predicted (a_lon_mps2, yaw_rate_rps) or None (position-output models).
    attention: per GAT layer, (B, S, H) attention of the target over slots (0 = self loop), or None.
    extra: model-specific tensors (e.g. CS-LSTM maneuver probabilities).
    modes: a multi-modal model's K modes (:class:`Modes`, in the model's own mode order; ``model.modes``); then xy,
    controls and extra["states"] are those of the most likely mode.
    """

    xy: torch.Tensor
    controls: torch.Tensor | None = None
    attention: list[torch.Tensor] | None = None
    extra: dict[str, torch.Tensor] = field(default_factory=dict)
    modes: Modes | None = None


class TrajectoryModel(nn.Module):
    """Base class: holds input-normalisation buffers, fitted with :meth:`fit_normalization`."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("traj_mean", torch.zeros(4))
        self.register_buffer("traj_std", torch.ones(4))
        self.register_buffer("kin_mean", torch.zeros(2))
        self.register_buffer("kin_std", torch.ones(2))

    @torch.no_grad()
    def fit_normalization(self, batch: WindowBatch) -> None:
        """Fit per-feature mean/std over every valid, non-ghost history sample of ``batch`` (train split)."""
        m = batch.hist_mask & ~batch.slot_ghost[:, :, None]
        for feats, mean, std in ((batch.hist_traj, self.traj_mean, self.traj_std),
                                 (batch.hist_kin, self.kin_mean, self.kin_std)):
            v = feats[m]  # (N, F)
            if v.shape[0] > 1:
                mean.copy_(v.mean(0))
                std.copy_(v.std(0).clamp_min(1e-3))

    def norm_traj(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.traj_mean) / self.traj_std

    def norm_kin(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.kin_mean) / self.kin_std

    def forward(self, batch: WindowBatch) -> ModelOutput:  # pragma: no cover - interface
        raise NotImplementedError

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss and its named parts (floats, for logging)."""
        raise NotImplementedError


def run_rnn(rnn: nn.RNNBase, x: torch.Tensor):
    """``rnn(x)`` for a batch-first ``nn.LSTM`` / ``nn.GRU``; returns what the module returns.

    Under CPU autocast the recurrence runs in float32: oneDNN has no bfloat16 LSTM / GRU primitive on CPUs
    without AVX512-BF16 (it raises "could not create a primitive descriptor"), and a float32 recurrence is
    what the sLSTM and the kinematic rollout keep under autocast too. On CUDA, autocast decides as usual."""
    if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            return rnn(x.float())
    return rnn(x)


#: from this many sequences on, :func:`lstm_repeated` runs its own loop under no_grad (measured faster than
#: nn.LSTM, which recomputes the repeated input's projection at every step; below it nn.LSTM's oneDNN
#: kernel wins on per-call overhead)
REPEATED_LOOP_MIN_BATCH = 128


def lstm_repeated(rnn: nn.LSTM, ctx: torch.Tensor, steps: int) -> torch.Tensor:
    """``rnn`` (a one-layer batch-first ``nn.LSTM``) fed the same input ``ctx`` (B, C) at each of ``steps``
    steps from a zero state: its output (B, steps, H).

    Under no_grad with at least ``REPEATED_LOOP_MIN_BATCH`` rows (inputs of the weights' dtype, no autocast) the
    input projection is computed once instead of at every step, and each step is one matmul, one sigmoid
    over all four gates (the cell input's tanh as 2 sigmoid(2g) - 1, the factor 2 in a copy of the weights)
    and three element-wise updates; otherwise nn.LSTM on the expanded input (``run_rnn``). Same weights,
    same result to float rounding (tests/test_xnet.py)."""
    if (torch.is_grad_enabled() or ctx.shape[0] < REPEATED_LOOP_MIN_BATCH
            or ctx.dtype != rnn.weight_hh_l0.dtype or torch.is_autocast_enabled(ctx.device.type)):
        return run_rnn(rnn, ctx[:, None, :].expand(-1, steps, -1))[0]
    H = rnn.hidden_size
    # gate rows (i, f, g, o) -> (i, f, o, 2g): one sigmoid call covers them all
    order = torch.tensor((0, 1, 3, 2), device=ctx.device)
    scale = ctx.new_tensor((1.0, 1.0, 1.0, 2.0)).view(4, 1, 1)
    w_ih = (rnn.weight_ih_l0.view(4, H, -1).index_select(0, order) * scale).view(4 * H, -1)
    w_hh = (rnn.weight_hh_l0.view(4, H, -1).index_select(0, order) * scale).view(4 * H, H)
    bias = ((rnn.bias_ih_l0 + rnn.bias_hh_l0).view(4, H, 1).index_select(0, order) * scale).view(4 * H)
    gx = torch.addmm(bias, ctx, w_ih.t())  # (B, 4H), the same at every step
    w_hh_t = w_hh.t()
    out = ctx.new_empty(ctx.shape[0], steps, H)
    h = c = None
    for t in range(steps):
        s = torch.sigmoid(gx) if h is None else torch.addmm(gx, h, w_hh_t).sigmoid_()
        i, f, o, g = s.split(H, 1)
        g = g.mul_(2.0).sub_(1.0)  # tanh of the cell input
        c = i * g if c is None else torch.addcmul(f * c, i, g)
        h = torch.mul(o, torch.tanh(c), out=out[:, t])
    return out
