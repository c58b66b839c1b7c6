"""Multi-modal prediction for the kinematic models: K control sequences with their probabilities, each
rolled out through the kinematic layer, so every mode is physically feasible by construction.

Shapes: B windows, K modes, T_f future steps, C context size, D decoder width.

How a model with ``modes = K > 1`` decodes (``ModeHead``; MTP-style, Cui et al. 2019: one network, K
outputs): its own encoder, interaction and decoder run once per window; its control head is K times wider,
    decoder states (B, T_f, D) -> control head -> raw controls (B, T_f, K, 2) -> (B*K, T_f, 2)
    -> KinematicLayer (bounded, rolled out from the observed state at t0) -> xy (B, K, T_f, 2)
    decoder states -> per-step Laplace scale of each mode's position (B, K, T_f, 2)
    context (B, C) -> mode probabilities (B, K)
so a multi-modal model costs about what its single-mode preset costs (a decoder per mode measured 3-4x
slower per training step on 2 CPU cores). With ``modes = 1`` no ``ModeHead`` exists and the model is
exactly its single-mode preset.

Two kinds of modes (``MODE_KINDS``):
* ``"free"``: K learned modes. Objective: winner-takes-all regression plus mode classification (MTP /
  MultiPath-style): the mode closest to the truth under the model's own per-window loss is the winner; it
  takes weight 1 - ``mode_wta_eps`` of the model's loss, the other modes share ``mode_wta_eps`` (the relaxed
  WTA of Rupprecht et al. 2017: a mode that never wins still moves with the data instead of dying); the
  probabilities are trained by cross-entropy towards the winner, so mode k's probability estimates "mode k
  is the closest". The most likely mode (argmax of the detached probabilities) also takes a share
  ``mode_top_weight`` of the regression weight (the winner-takes-all weights are scaled by 1 - that share):
  with winner-takes-all alone every mode specialises and the most likely one, the prediction a single-mode
  reader uses, was 10-14 % worse in FDE than the single-mode model on the simulated validation and test
  windows; this pulls the mode the model would report first towards the truth on every window. Chosen
  over a mixture likelihood because the regression term stays the single-mode model's own loss (the
  ADE/FDE it is scored on), so the best mode is trained exactly like the single-mode model; a mixture NLL
  would trade the mean's accuracy against the scales.
* ``"maneuver"``: 6 modes, one per (lateral keep / left / right) x (longitudinal hold / brake), in the order
  ``MANEUVER_MODES``. The mode of the window's true maneuver (``WindowBatch.maneuver`` from the balance
  stage; braking = ``braking_label``) takes the model's loss (teacher forcing, as CS-LSTM); the
  probabilities are p(lateral) x p(longitudinal) from two softmax heads trained by cross-entropy on those
  labels, so the lateral marginal is the model's maneuver probability.

Scales: a per-step, per-axis Laplace scale b (m, local frame) of every mode, trained by the Laplace
negative log-likelihood of the truth under the winning (free) or true (maneuver) mode, with the mode's
mean and the decoder states detached: the scales describe the means, they never move them.
Total loss = regression + ``mode_nll_weight`` x Laplace NLL + ``mode_cls_weight`` x cross-entropy. Every
hyper-parameter named here is a field of :class:`ModeConfig`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelConfig, ModelOutput, Modes
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import MANEUVERS, MODE_KINDS
from xtrack.model.maneuver_parts import ManeuverConfig, lon_maneuver
from xtrack.model.masking import masked_mean

#: maneuver-conditioned modes in order: (lateral class index into MANEUVERS, braking)
MANEUVER_MODES: tuple[tuple[int, bool], ...] = tuple((lat, brake) for lat in range(len(MANEUVERS))
                                                     for brake in (False, True))


@dataclass(frozen=True)
class ModeConfig(ModelConfig):
    """The multi-modal fields of a kinematic model's config: ``xnet.XNetConfig`` and ``xtrack_ctx.CtxConfig``
    inherit them, so each default is stated here once and every checkpoint carries the values it was
    trained with (a checkpoint written before a field existed loads with its default: today's behaviour).
    ``arch`` is the subclass's (``model.base.ModelConfig``).

    modes / mode_kind: 1 = single-mode (no ``ModeHead``: the fields below change nothing); K > 1 = K modes
    of kind "free" | "maneuver". brake_ratio: braking (CS-LSTM's longitudinal label) when the mean future
    speed is below this share of the speed at t0. mode_wta_eps: relaxed winner-takes-all, the share of the
    regression weight the non-winning modes get together. mode_top_weight: the share of the regression
    weight the most likely free mode takes on every window (module docstring; chosen on the simulated
    validation split, seeds 11+12, 654 windows, from {0, 0.25, 0.5}: 0.25 and 0.5 both brought the most
    likely mode's FDE to the single-mode model's; 0.25 kept minFDE_6 lower, 0.94 vs 1.18 m).
    mode_nll_weight / mode_cls_weight: weights of the Laplace NLL and the cross-entropy in the total loss.
    mode_head_init_std: std of the initial weights of a K-mode control head (a head of zeros would give K
    identical modes that receive identical gradients forever, so no winner-takes-all split could ever
    start; this small spread breaks the tie while every mode still starts within centimetres of constant
    velocity). mode_min_scale_m: floor of the Laplace scale, m (an exact fit must not send the NLL to -inf).
    """

    modes: int = 1
    mode_kind: str = MODE_KINDS[0]  # "free"
    brake_ratio: float = ManeuverConfig.brake_ratio  # the maneuver baselines' label, one definition
    mode_wta_eps: float = 0.05
    mode_top_weight: float = 0.25
    mode_nll_weight: float = 0.1
    mode_cls_weight: float = 0.5
    mode_head_init_std: float = 1e-3
    mode_min_scale_m: float = 0.02

    def __post_init__(self) -> None:
        super().__post_init__()
        check_modes(self.modes, self.mode_kind)


def check_modes(modes: int, kind: str) -> None:
    """ValueError unless (modes, kind) is a valid multi-modal setting (modes = 1 is single-mode)."""
    if modes < 1:
        raise ValueError(f"modes {modes}: expected >= 1")
    if kind not in MODE_KINDS:
        raise ValueError(f"mode_kind {kind!r}: expected one of {MODE_KINDS}")
    if kind == "maneuver" and modes != len(MANEUVER_MODES):
        raise ValueError(f"mode_kind 'maneuver' has {len(MANEUVER_MODES)} modes (lateral keep/left/right x "
                         f"brake/hold), not {modes}")


def braking_label(batch: WindowBatch, ratio: float = ModeConfig.brake_ratio) -> torch.Tensor:
    """(B,) bool: the target brakes (mean future speed < ratio x speed at t0; CS-LSTM's longitudinal label,
    ``maneuver_parts.lon_maneuver``). A target standing still at t0 (speed <= 0.1 m/s) does not."""
    return lon_maneuver(batch, ratio).bool()


class ModeHead(nn.Module):
    """The multi-modal parts a kinematic model adds for K > 1 modes (module docstring); the model's own
    control head is K times wider (``nn.Linear(decoder_size, 2 * modes)``: (a_lon, yaw rate) per mode).

    forward(ctx (B, C), batch, decode, kinematic, attention) -> ModelOutput with ``modes``: decode(ctx) ->
    (decoder states (B, T_f, D), raw controls (B, T_f, 2K)) is the model's own decoder and control head,
    kinematic its ``KinematicLayer``; xy / controls / extra["states"] are the most likely mode's, extra
    holds the logits. loss(out, batch, window_loss): the objective (:func:`mode_loss`).

    logits(ctx (B, C)) -> dict of logits ("mode_logits" (B, K) for free modes; "lateral_logits" (B, 3),
    "braking_logits" (B, 2) for maneuver modes; the model returns them in ``ModelOutput.extra``);
    log_prob(logits) -> (B, K); scale(dec (B, T_f, D)) -> (B, K, T_f, 2) m."""

    def __init__(self, ctx_size: int, decoder_size: int, cfg: ModeConfig):
        super().__init__()
        modes, kind = cfg.modes, cfg.mode_kind
        check_modes(modes, kind)
        self.cfg, self.modes, self.kind = cfg, modes, kind
        self.scale_head = nn.Sequential(nn.Linear(decoder_size, 64), nn.GELU(), nn.Linear(64, 2 * modes))
        nn.init.zeros_(self.scale_head[2].weight)
        nn.init.constant_(self.scale_head[2].bias, math.log(math.e - 1.0))  # softplus -> 1 m at the start

        def mlp(n_out: int) -> nn.Module:
            return nn.Sequential(nn.Linear(ctx_size, ctx_size), nn.GELU(), nn.Linear(ctx_size, n_out))

        if kind == "free":
            self.mode_logits = mlp(modes)
        else:
            self.lat_logits = mlp(len(MANEUVERS))
            self.brake_logits = mlp(2)
            lat, brake = zip(*MANEUVER_MODES)
            self.register_buffer("mode_lateral", torch.tensor(lat, dtype=torch.int64), persistent=False)
            self.register_buffer("mode_braking", torch.tensor(brake, dtype=torch.bool), persistent=False)

    def init_control_head(self, head: nn.Linear) -> None:
        """Initialise a K-mode control head (``mode_head_init_std``, zero bias)."""
        nn.init.normal_(head.weight, std=self.cfg.mode_head_init_std)
        nn.init.zeros_(head.bias)

    def forward(self, ctx: torch.Tensor, batch: WindowBatch,
                decode: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]], kinematic: nn.Module,
                attention: list[torch.Tensor] | None) -> ModelOutput:
        B, K, T = ctx.shape[0], self.modes, batch.t_fut
        dec, u = decode(ctx)  # (B, T_f, D), (B, T_f, 2K)
        u = u.view(B, T, K, 2).transpose(1, 2).reshape(B * K, T, 2)
        init = batch.init_state.repeat_interleave(K, 0)
        xy, states, controls = kinematic(u, init, batch.dt_s)
        logits = self.logits(ctx)
        shp = (B, K, T, 2)
        lateral = braking = None
        if self.kind == "maneuver":
            lateral, braking = self.mode_lateral[None].expand(B, K), self.mode_braking[None].expand(B, K)
        modes = Modes(xy=xy.view(shp), prob=self.log_prob(logits).exp(), controls=controls.view(shp),
                      states=states.view(shp), scale=self.scale(dec), lateral=lateral, braking=braking)
        b = torch.arange(B, device=ctx.device)
        k = modes.prob.argmax(1)
        return ModelOutput(xy=modes.xy[b, k], controls=modes.controls[b, k], attention=attention,
                           extra={"states": modes.states[b, k], **logits}, modes=modes)

    def loss(self, out: ModelOutput, batch: WindowBatch,
             window_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> tuple[torch.Tensor, dict]:
        return mode_loss(out.modes, out.extra, batch, self.kind, window_loss, self.cfg)

    def logits(self, ctx: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.kind == "free":
            return {"mode_logits": self.mode_logits(ctx)}
        return {"lateral_logits": self.lat_logits(ctx), "braking_logits": self.brake_logits(ctx)}

    def log_prob(self, logits: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.kind == "free":
            return F.log_softmax(logits["mode_logits"], -1)
        lat = F.log_softmax(logits["lateral_logits"], -1)[:, self.mode_lateral]  # (B, K)
        brake = F.log_softmax(logits["braking_logits"], -1)[:, self.mode_braking.long()]
        return lat + brake

    def scale(self, dec: torch.Tensor) -> torch.Tensor:
        """(B, T_f, D) decoder states (detached: the NLL trains the scales only) -> (B, K, T_f, 2) m."""
        B, T = dec.shape[:2]
        raw = self.scale_head(dec.detach()).view(B, T, self.modes, 2).transpose(1, 2)
        return F.softplus(raw) + self.cfg.mode_min_scale_m


def mode_loss(modes: Modes, logits: dict[str, torch.Tensor], batch: WindowBatch, kind: str,
              window_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
              cfg: ModeConfig = ModeConfig()) -> tuple[torch.Tensor, dict[str, float]]:
    """The multi-modal objective (module docstring). logits: ``ModeHead.logits``. window_loss(xy (B, K, T_f, 2), controls (B, K, T_f, 2))
    -> (B, K): the model's own single-mode loss per window and mode. cfg: the model's config (its loss
    weights and ``brake_ratio``; the mode kind is ``kind``)."""
    B, K = modes.prob.shape
    b = torch.arange(B, device=modes.xy.device)
    dist = window_loss(modes.xy, modes.controls)  # (B, K)
    if kind == "free":
        win = dist.detach().argmin(1)
        eps, top_w = cfg.mode_wta_eps, cfg.mode_top_weight
        w = torch.full_like(dist, eps / max(K - 1, 1))
        w[b, win] = 1.0 - eps if K > 1 else 1.0
        top = logits["mode_logits"].detach().argmax(1)
        w = (1.0 - top_w) * w
        w[b, top] += top_w
        reg = (w * dist).sum(1).mean()
        cls = F.cross_entropy(logits["mode_logits"], win)
    else:
        brake = braking_label(batch, cfg.brake_ratio)
        win = batch.maneuver * 2 + brake.long()  # index into MANEUVER_MODES
        reg = dist[b, win].mean()
        cls = (F.cross_entropy(logits["lateral_logits"], batch.maneuver)
               + F.cross_entropy(logits["braking_logits"], brake.long()))
    scale = modes.scale[b, win]  # (B, T_f, 2)
    err = (batch.fut_xy - modes.xy[b, win].detach()).abs()
    nll = masked_mean(torch.log(2.0 * scale) + err / scale, batch.fut_mask)
    total = reg + cfg.mode_nll_weight * nll + cfg.mode_cls_weight * cls
    parts = {"reg": float(reg.detach()), "nll": float(nll.detach()), "cls": float(cls.detach()),
             "loss": float(total.detach())}
    return total, parts
