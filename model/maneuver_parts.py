"""What the maneuver-conditioned baselines share (CS-LSTM, STDAN, WSiP): the six maneuver modes, their
bivariate-Gaussian output, the MSE-then-NLL schedule and the loss.

All three follow CS-LSTM's public code (nachiket92/conv-social-pooling), which STDAN (xbchen82/stdan) and
WSiP (Chopin0123/WSiP) are built on: a lateral (keep / left / right) and a longitudinal (normal / braking)
maneuver head, a decoder conditioned on the one-hot maneuver, per step a bivariate Gaussian
(mu_x, mu_y, sigma_x, sigma_y, rho), MSE pre-training on the means, then Gaussian NLL + maneuver
cross-entropy. In training mode only the true maneuver's trajectory is decoded (the references'
``train_flag``); in evaluation all six are, and the model returns them as ``ModelOutput.modes`` with
probability p(lat) x p(lon) (the predictions contract: ``mode_prob``, ``mode_maneuver``, ``mode_braking``);
``ModelOutput.xy`` is the most likely one's mean, as the references' RMSE evaluation picks it.

Shapes: B windows, M decoded modes (6, or 1), T_f future steps. Positions in metres, local frame.
Per-step errors are reduced over windows and steps in one place, :func:`mean_over_steps` (where a mask of
missing future steps applies).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelOutput, Modes
from xtrack.model.baseline_parts import BaselineConfig, BaselineModel, repeat_decode
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import BRAKE_RATIO
from xtrack.model.masking import masked_mean

N_LAT = 3  # index order = model.constants.MANEUVERS: keep, left, right
N_LON = 2  # 0 = normal, 1 = braking
N_MODES = N_LAT * N_LON
LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class ManeuverConfig(BaselineConfig):
    """The fields the maneuver-conditioned baselines' configs share (CS-LSTM, STDAN, WSiP inherit them; a
    redeclared default keeps the field's place).

    pretrain_epochs: epochs trained with MSE before switching to NLL + maneuver CE (CS-LSTM's reference: 5).
    pretrain_steps: fallback switch, in training ``loss`` calls, used only if ``set_epoch`` is never called
    (2000 ~ a few epochs of highD at batch 128; 0 = NLL from the start). brake_ratio: braking when the mean
    future speed < brake_ratio x the speed at t0 (:func:`lon_maneuver`; CS-LSTM's reference: ``constants.BRAKE_RATIO``).
    """

    pretrain_epochs: int = 5
    pretrain_steps: int = 2000
    brake_ratio: float = BRAKE_RATIO


def lon_maneuver(batch: WindowBatch, brake_ratio: float = ManeuverConfig.brake_ratio) -> torch.Tensor:
    """(B,) int64: 1 (braking) where mean future speed < brake_ratio x speed at t0, else 0 (normal).

    A target standing still at t0 (speed <= 0.1 m/s) is "normal": the ratio is undefined there.
    """
    v0 = batch.init_state[:, 2]
    v_fut = masked_mean(batch.fut_state[:, :, 0], batch.fut_mask, 1)
    return ((v0 > 0.1) & (v_fut < brake_ratio * v0)).long()


def bivariate_nll(params: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Per-step negative log-likelihood (nats) of ``xy`` under a bivariate Gaussian.

    params: (..., 5) mu_x, mu_y (m), sigma_x, sigma_y (m, > 0), rho in (-1, 1); xy: (..., 2) m.
    """
    mx, my, sx, sy, rho = params.unbind(-1)
    rho = rho.clamp(-0.999, 0.999)  # keep 1 - rho^2 away from 0
    zx = (xy[..., 0] - mx) / sx
    zy = (xy[..., 1] - my) / sy
    one_m = 1.0 - rho**2
    quad = (zx**2 + zy**2 - 2.0 * rho * zx * zy) / one_m
    return 0.5 * quad + torch.log(sx) + torch.log(sy) + 0.5 * torch.log(one_m) + LOG_2PI


def mean_over_steps(per_step: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
    """Mean of per-step values (B, T_f) over windows and the future steps that exist (``batch.fut_mask``):
    the one place the baselines' losses reduce their step errors."""
    return masked_mean(per_step, batch.fut_mask)


def maneuver_onehots() -> torch.Tensor:
    """(6, 5) the six [lat one-hot | lon one-hot] rows, lon-major like the references' evaluation loops:
    mode = lon * 3 + lat."""
    lat = torch.eye(N_LAT).repeat(N_LON, 1)
    lon = torch.eye(N_LON).repeat_interleave(N_LAT, 0)
    return torch.cat([lat, lon], 1)


class ManeuverBaseline(BaselineModel):
    """Base of the maneuver-conditioned baselines. A subclass decodes ``raw`` (B, M, T_f, 5) for the
    maneuver one-hots it is given and calls :meth:`maneuver_output`; the loss and the schedule are here.

    From the :class:`ManeuverConfig`: pretrain_epochs: epochs of MSE before NLL (the driver calls
    :meth:`set_epoch`); pretrain_steps: the switch in training ``loss`` calls if it never does (a buffer,
    saved in checkpoints); brake_ratio (:func:`lon_maneuver`). ce_in_pretrain:
    the maneuver cross-entropy is also trained during the MSE phase (STDAN) or only with the NLL (CS-LSTM).
    """

    def __init__(self, cfg: ManeuverConfig, ce_in_pretrain: bool = False) -> None:
        super().__init__(cfg)
        self.pretrain_epochs, self.pretrain_steps = cfg.pretrain_epochs, cfg.pretrain_steps
        self.brake_ratio, self.ce_in_pretrain = cfg.brake_ratio, ce_in_pretrain
        self._epoch: int | None = None

    def _register_schedule(self) -> None:
        # registered after the subclass's layers, where CS-LSTM always had them (same state-dict order)
        self.register_buffer("train_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("mode_onehot", maneuver_onehots(), persistent=False)  # (6, 5)

    # -- training schedule -------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        """Called by the training driver at the start of each epoch (0-based)."""
        self._epoch = int(epoch)

    @property
    def use_nll(self) -> bool:
        if self._epoch is not None:
            return self._epoch >= self.pretrain_epochs
        return int(self.train_steps) >= self.pretrain_steps

    def true_mode(self, batch: WindowBatch) -> torch.Tensor:
        """(B,) int64 mode index lon * 3 + lat of the observed maneuver."""
        return lon_maneuver(batch, self.brake_ratio) * N_LAT + batch.maneuver

    def decoded_onehots(self, batch: WindowBatch) -> torch.Tensor:
        """(B, M, 5) the maneuver one-hots to decode: the true one while training (M = 1), all six else."""
        if self.training and torch.is_grad_enabled():
            return self.mode_onehot[self.true_mode(batch)][:, None]
        return self.mode_onehot[None].expand(batch.batch_size, -1, -1)

    # -- output ------------------------------------------------------------------------------------
    def gaussian(self, raw: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
        """raw (B, M, T_f, 5) linear output -> (B, M, T_f, 5) mu_x, mu_y, sigma_x, sigma_y (m), rho: the means
        through the output parameterisation (``baseline_parts``), exp() / tanh() as in the references'
        ``outputActivation``, the sigmas scaled like the means."""
        mu = self.positions(raw[..., :2], batch)
        sig = torch.exp(raw[..., 2:4].clamp(-10.0, 10.0)) * self.scale(batch)
        return torch.cat([mu, sig, torch.tanh(raw[..., 4:5])], -1)

    def maneuver_output(self, modes: torch.Tensor, lat_logit: torch.Tensor, lon_logit: torch.Tensor,
               **extra: torch.Tensor) -> ModelOutput:
        """ModelOutput of the decoded ``modes`` (B, M, T_f, 5): with M = 6 (all maneuvers) xy is the most
        likely mode's mean and ``modes`` holds all six with p(lat) x p(lon); with M = 1 xy is that mode's
        mean. extra: ``traj_modes`` (the Gaussians), ``lat_prob`` (B, 3), ``lon_prob`` (B, 2), ``mode_prob``
        (B, 6), the logits, and the subclass's own ``extra`` tensors."""
        B = modes.shape[0]
        lat_p, lon_p = lat_logit.softmax(1), lon_logit.softmax(1)
        mode_p = (lon_p[:, :, None] * lat_p[:, None, :]).reshape(B, N_MODES)
        mu = modes[..., :2]
        all_modes = None
        if modes.shape[1] == N_MODES:
            xy = mu[torch.arange(B, device=mu.device), mode_p.argmax(1)]
            idx = torch.arange(N_MODES, device=mu.device)
            all_modes = Modes(xy=mu, prob=mode_p, lateral=(idx % N_LAT).expand(B, -1),
                              braking=(idx // N_LAT == 1).expand(B, -1))
        else:
            xy = mu[:, 0]
        extra = {"traj_modes": modes, "lat_prob": lat_p, "lon_prob": lon_p, "mode_prob": mode_p,
                 "lat_logit": lat_logit, "lon_logit": lon_logit, **extra}
        return ModelOutput(xy=xy, extra=extra, modes=all_modes)

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """MSE (m^2) of the true maneuver's mean while pre-training; afterwards the mean per-step NLL; plus
        lateral + longitudinal cross-entropy after pre-training (or throughout, ``ce_in_pretrain``). With
        a single decoded mode (training, or a single-mode model) that mode is scored."""
        lat = batch.maneuver
        lon = lon_maneuver(batch, self.brake_ratio)
        modes = out.extra["traj_modes"]
        B = batch.batch_size
        pick = lon * N_LAT + lat if modes.shape[1] == N_MODES else torch.zeros_like(lat)
        pred = modes[torch.arange(B, device=lat.device), pick]  # (B, T_f, 5)
        mse = mean_over_steps(((pred[..., :2] - batch.fut_xy) ** 2).sum(-1), batch)
        nll_phase = self.use_nll
        if self.training and torch.is_grad_enabled():
            self.train_steps += 1
        parts = {"mse": float(mse.detach()), "phase_nll": float(nll_phase)}
        if not nll_phase and not self.ce_in_pretrain:
            return mse, parts
        ce_lat = F.cross_entropy(out.extra["lat_logit"], lat)
        ce_lon = F.cross_entropy(out.extra["lon_logit"], lon)
        parts.update(ce_lat=float(ce_lat.detach()), ce_lon=float(ce_lon.detach()))
        if not nll_phase:
            return mse + ce_lat + ce_lon, parts
        nll = mean_over_steps(bivariate_nll(pred, batch.fut_xy), batch)
        parts["nll"] = float(nll.detach())
        return nll + ce_lat + ce_lon, parts


class ManeuverLSTMBaseline(ManeuverBaseline):
    """CS-LSTM's maneuver heads and decoder (shared by CS-LSTM and WSiP): a subclass builds its encoder,
    defines ``encode(batch) -> (context (B, ctx), anything)`` and calls :meth:`build_decoder`."""

    def build_decoder(self, ctx: int, hidden: int) -> None:
        """The maneuver heads and the decoder on a context of ``ctx`` features: Linear(ctx, 3) / (ctx, 2)
        and LSTM(ctx + 5, hidden) -> Linear(hidden, 5), the context with the maneuver one-hot repeated at
        every future step."""
        self.op_lat = nn.Linear(ctx, N_LAT)
        self.op_lon = nn.Linear(ctx, N_LON)
        self.dec_lstm = nn.LSTM(ctx + N_LAT + N_LON, hidden, batch_first=True)
        self.op = nn.Linear(hidden, 5)
        self.act = nn.LeakyReLU(0.1)
        self._register_schedule()

    def forward(self, batch: WindowBatch) -> ModelOutput:
        """xy (B, T_f, 2) m: mean of the most likely maneuver; ``modes``: the six maneuvers with
        p(lat) x p(lon); extra ``traj_modes`` (B, 6, T_f, 5) mu_x, mu_y, sigma_x, sigma_y (m), rho per
        maneuver mode (mode = lon * 3 + lat), ``lat_prob`` (B, 3), ``lon_prob`` (B, 2), ``mode_prob`` (B, 6).

        While training (``self.training`` and grad enabled) only the true maneuver's trajectory is decoded,
        as in the references (``train_flag``): ``traj_modes`` is then (B, 1, T_f, 5), ``xy`` its mean and
        ``modes`` None.
        """
        B, T_f = batch.batch_size, batch.t_fut
        ctx, _ = self.encode(batch)
        lat_logit, lon_logit = self.op_lat(ctx), self.op_lon(ctx)
        onehot = self.decoded_onehots(batch)  # (B, M, 5)
        n_modes = onehot.shape[1]
        dec_in = torch.cat([ctx[:, None].expand(-1, n_modes, -1), onehot], 2)  # (B, M, ctx + 5)
        raw = repeat_decode(self.dec_lstm, self.op, dec_in.reshape(B * n_modes, -1), T_f)
        return self.maneuver_output(self.gaussian(raw.view(B, n_modes, T_f, 5), batch), lat_logit, lon_logit)
