"""CS-LSTM baseline: convolutional social pooling with a maneuver-conditioned LSTM decoder.

Deo & Trivedi, "Convolutional Social Pooling for Vehicle Trajectory Prediction", CVPR-W 2018
(public code: nachiket92/conv-social-pooling, ``model.py`` / ``train.py`` / ``utils.py`` /
``preprocess_data.m``).

Shapes: B windows, S = 9 slots (0 = target), G = 39 social-grid cells, T_h history steps, T_f future steps.

What the reference code does, and this module follows:
  * inputs: every vehicle's (x, y) history relative to the target's position at t0 (``getHistory``:
    ``vehTrack - refPos``), 3 s at 5 Hz;
  * one LSTM encoder (input embedding 32 + LeakyReLU(0.1), hidden 64) shared by the target and neighbours;
  * the social grid (``preprocess_data.m``): 13 rows of 15 ft along the road x 3 lanes (left / own /
    right, by lane id), holding **every** vehicle within 90 ft - filled by the window stage
    (``grid_hist`` / ``grid_mask``, see ``pipeline.window``), not only the 8 slot neighbours; the
    neighbours' encodings are scattered into it (zeros elsewhere), then 3x3 conv (64) -> LeakyReLU ->
    3x1 conv (16) -> LeakyReLU -> max pool (2, 1), padding (1, 0) -> 5 x 1 x 16 = 80 social features;
  * the target's dynamics encoding: linear 64 -> 32 + LeakyReLU, concatenated with the social features;
  * lateral (keep / left / right) and longitudinal (normal / braking) maneuver heads (softmax);
  * decoder LSTM (hidden 128) fed, at every future step, the context concatenated with the one-hot lateral
    and longitudinal maneuver; a linear layer gives (mu_x, mu_y, sigma_x, sigma_y, rho) per step with
    exp() on the sigmas and tanh() on rho (``outputActivation``);
  * longitudinal label "braking" when the mean future speed < 0.8 x the speed at t0 (the reference compares
    the mean speed over the next 5 s with that over the last 3 s; the ratio is the same);
  * training (``train.py``): Adam lr 1e-3, batch 128, gradient norm clipped at 10, 5 epochs of MSE on the
    means decoded with the true maneuver (``maskedMSE``), then 3 epochs of bivariate-Gaussian NLL + lateral
    + longitudinal cross-entropy, then the last weights are kept (``RECIPES["cs-lstm"]``);
  * point prediction (``evaluate.py``): the mean trajectory of the most likely maneuver (argmax of p_lat
    and of p_lon).

Where this code departs from the reference, and why:
  * the output parameterisation (``model.baseline_parts``): the reference's mu is the displacement from
    the t0 position in feet straight from a linear layer (an untrained model stands still); here the same
    linear output is read as a standardised mean velocity, so training starts at the data's mean motion
    (``output="displacement"``, the default) or at constant velocity (``output="cv"``, preset
    ``cs-lstm-cv``); sigmas are scaled the same way (metres);
  * positions in metres divided by a fixed 25 m / 4 m (the reference feeds raw feet);
  * a grid cell holds one vehicle, the one nearest its centre (the reference: whichever it met last); a
    neighbour with a partial history keeps it, masked (the reference drops such neighbours);
  * the Gaussian NLL is the textbook one with sigma as a standard deviation (the reference ``maskedNLL``
    treats its "sigma" as an inverse std; the same model reparametrised); maneuver losses are categorical
    cross-entropy on logits (the reference applies BCE to softmax outputs);
  * in training mode only the true maneuver's trajectory is decoded (the reference's ``train_flag``);
    in evaluation all 6 are, and ``out.xy`` (the most likely one) never depends on ground truth;
  * the kept checkpoint is the one with the best validation ADE (``xtrack train``; the reference keeps the
    last weights of its fixed schedule: with ``patience`` = ``epochs`` no epoch is skipped);
  * the MSE -> NLL switch: the training driver calls :meth:`CSLSTM.set_epoch` each epoch. If it never
    does, the model counts its own training ``loss`` calls (with grad enabled) and switches after
    ``pretrain_steps`` of them (default 2000; 0 = straight to NLL). The count is a buffer, so it is saved
    in checkpoints and a resumed run continues the schedule.

Presets: ``cs-lstm`` = the reference (output "displacement", its recipe); ``cs-lstm-cv`` = the output
anchored on constant velocity and 40 epochs instead of 8. The reference's 8 epochs are ~370 000 optimiser
steps on its 5.9 M NGSIM windows; on US-101's cross-validation folds (300-2300 training windows) they are
24-150 steps, too few to learn highway displacements from standing still or from the mean motion, and
still few for a residual on constant velocity (docs/results.md has both measured).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelOutput, run_rnn
from xtrack.model.baseline_parts import BaselineModel, encode_grid, grid_image, repeat_decode
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import GRID_ROWS
from xtrack.model.masking import masked_mean
from xtrack.model.recipe import TrainRecipe

ARCH = "cs-lstm"
N_LAT = 3  # index order = model.constants.MANEUVERS: keep, left, right
N_LON = 2  # 0 = normal, 1 = braking
LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class CSLSTMConfig:
    """Layer sizes follow the reference code's defaults.

    inputs / output: see ``model.baseline_parts`` ("xy" | "xyva"; "displacement" | "cv").
    pretrain_epochs: epochs trained with MSE before switching to NLL + maneuver CE (reference: 5).
    pretrain_steps: fallback switch, in training ``loss`` calls, used only if ``set_epoch`` is never called
        (2000 ~ a few epochs of highD at batch 128; 0 = NLL from the start).
    brake_ratio: braking when mean future speed < brake_ratio x speed at t0 (reference: 0.8).
    """

    arch: str = ARCH
    inputs: str = "xy"
    output: str = "displacement"
    input_embedding: int = 32
    encoder_hidden: int = 64
    dyn_embedding: int = 32
    soc_conv_depth: int = 64
    conv_3x1_depth: int = 16
    decoder_hidden: int = 128
    pretrain_epochs: int = 5
    pretrain_steps: int = 2000
    brake_ratio: float = 0.8


_REF = CSLSTMConfig()
PRESETS: dict[str, CSLSTMConfig] = {ARCH: _REF, "cs-lstm-cv": replace(_REF, output="cv")}
#: the reference ``train.py``: Adam (lr 1e-3), batch 128, clip 10, 5 + 3 epochs, the last weights kept
_REF_RECIPE = TrainRecipe(epochs=8, batch_size=128, lr=1e-3, optimizer="adam", grad_clip=10.0,
                          schedule="constant", patience=8)
#: cs-lstm-cv: the same with 40 epochs (5 MSE + 35 NLL), the best validation epoch kept. On the simulated
#: highway the reference's 8 epochs had their best validation ADE at epoch 2 of 8; over 40, at epoch 40.
_CV_RECIPE = replace(_REF_RECIPE, epochs=40, patience=40)
RECIPES: dict[str, TrainRecipe] = {ARCH: _REF_RECIPE, "cs-lstm-cv": _CV_RECIPE}


def lon_maneuver(batch: WindowBatch, brake_ratio: float = 0.8) -> torch.Tensor:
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


class LSTMEncoder(nn.Module):
    """The references' history encoder: Linear(F, E) + LeakyReLU(0.1) -> LSTM(E, H); (N, T_h, F) -> (N, H)
    last hidden state."""

    def __init__(self, n_in: int, embed: int, hidden: int) -> None:
        super().__init__()
        self.ip_emb = nn.Linear(n_in, embed)
        self.lstm = nn.LSTM(embed, hidden, batch_first=True)
        self.hidden = hidden

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, (h, _) = run_rnn(self.lstm, F.leaky_relu(self.ip_emb(x), 0.1))
        return h[-1]


# ----------------------------------------------------------------------------------------------------
class CSLSTM(BaselineModel):
    """forward(batch) -> ModelOutput(xy (B, T_f, 2) m, extra: see :meth:`forward`)."""

    def __init__(self, cfg: CSLSTMConfig) -> None:
        super().__init__(cfg.inputs, cfg.output)
        self.cfg = cfg
        self.enc = LSTMEncoder(self.n_inputs, cfg.input_embedding, cfg.encoder_hidden)
        self.dyn_emb = nn.Linear(cfg.encoder_hidden, cfg.dyn_embedding)
        self.soc_conv = nn.Conv2d(cfg.encoder_hidden, cfg.soc_conv_depth, 3)
        self.conv_3x1 = nn.Conv2d(cfg.soc_conv_depth, cfg.conv_3x1_depth, (3, 1))
        self.soc_maxpool = nn.MaxPool2d((2, 1), padding=(1, 0))
        # 13 rows -> 11 (3x3) -> 9 (3x1) -> 5 (pool 2 with padding 1); the 3 columns -> 1
        self.soc_embedding = ((GRID_ROWS - 4) + 1) // 2 * cfg.conv_3x1_depth
        ctx = self.soc_embedding + cfg.dyn_embedding
        self.op_lat = nn.Linear(ctx, N_LAT)
        self.op_lon = nn.Linear(ctx, N_LON)
        self.dec_lstm = nn.LSTM(ctx + N_LAT + N_LON, cfg.decoder_hidden, batch_first=True)
        self.op = nn.Linear(cfg.decoder_hidden, 5)
        self.act = nn.LeakyReLU(0.1)
        self._epoch: int | None = None
        self.register_buffer("train_steps", torch.zeros((), dtype=torch.long))
        # the 6 maneuver one-hots, lon-major like the reference's evaluation loop: mode = lon * 3 + lat
        lat = torch.eye(N_LAT).repeat(N_LON, 1)
        lon = torch.eye(N_LON).repeat_interleave(N_LAT, 0)
        self.register_buffer("mode_onehot", torch.cat([lat, lon], 1), persistent=False)  # (6, 5)

    # -- training schedule -------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        """Called by the training driver at the start of each epoch (0-based)."""
        self._epoch = int(epoch)

    @property
    def use_nll(self) -> bool:
        if self._epoch is not None:
            return self._epoch >= self.cfg.pretrain_epochs
        return int(self.train_steps) >= self.cfg.pretrain_steps

    # -- model -------------------------------------------------------------------------------------
    def encode(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (context (B, 112), social grid (B, 64, 13, 3) of the neighbours' encodings)."""
        tgt = self.features(batch.hist_traj[:, :1], batch.hist_mask[:, :1], batch)[:, 0]  # (B, T_h, F)
        grid_x = self.features(batch.grid_hist, batch.grid_mask, batch)  # (B, G, T_h, F)
        cells = encode_grid(self.enc, grid_x, batch.grid_occupied, self.cfg.encoder_hidden)  # (B, G, 64)
        grid = grid_image(cells)
        soc = self.soc_maxpool(self.act(self.conv_3x1(self.act(self.soc_conv(grid)))))  # (B, 16, 5, 1)
        dyn = self.act(self.dyn_emb(self.enc(tgt)))  # (B, 32)
        return torch.cat([soc.flatten(1), dyn], 1), grid

    def forward(self, batch: WindowBatch) -> ModelOutput:
        """xy (B, T_f, 2) m: mean of the most likely maneuver. extra:
        ``traj_modes`` (B, 6, T_f, 5) mu_x, mu_y, sigma_x, sigma_y (m), rho per maneuver mode
        (mode = lon * 3 + lat); ``lat_prob`` (B, 3); ``lon_prob`` (B, 2); ``mode_prob`` (B, 6).

        While training (``self.training`` and grad enabled) only the true maneuver's trajectory is decoded,
        as in the reference (``train_flag``): ``traj_modes`` is then (B, 1, T_f, 5) and ``xy`` its mean.
        """
        B, T_f = batch.batch_size, batch.t_fut
        ctx, _ = self.encode(batch)
        lat_logit, lon_logit = self.op_lat(ctx), self.op_lon(ctx)
        if self.training and torch.is_grad_enabled():
            onehot = self.mode_onehot[self.true_mode(batch)][:, None]  # (B, 1, 5)
        else:
            onehot = self.mode_onehot[None].expand(B, -1, -1)  # (B, 6, 5)
        n_modes = onehot.shape[1]
        dec_in = torch.cat([ctx[:, None].expand(-1, n_modes, -1), onehot], 2)  # (B, M, 117)
        raw = repeat_decode(self.dec_lstm, self.op, dec_in.reshape(B * n_modes, -1), T_f)
        raw = raw.view(B, n_modes, T_f, 5)
        mu = self.positions(raw[..., :2], batch)
        sig = torch.exp(raw[..., 2:4].clamp(-10.0, 10.0)) * self.scale(batch)
        modes = torch.cat([mu, sig, torch.tanh(raw[..., 4:5])], -1)
        lat_p, lon_p = lat_logit.softmax(1), lon_logit.softmax(1)
        mode_p = (lon_p[:, :, None] * lat_p[:, None, :]).reshape(B, N_LON * N_LAT)
        best = mode_p.argmax(1) if n_modes > 1 else torch.zeros_like(mode_p[:, 0], dtype=torch.long)
        xy = mu[torch.arange(B, device=mu.device), best]
        extra = {"traj_modes": modes, "lat_prob": lat_p, "lon_prob": lon_p, "mode_prob": mode_p,
                 "lat_logit": lat_logit, "lon_logit": lon_logit}
        return ModelOutput(xy=xy, extra=extra)

    def true_mode(self, batch: WindowBatch) -> torch.Tensor:
        """(B,) int64 mode index lon * 3 + lat of the observed maneuver."""
        return lon_maneuver(batch, self.cfg.brake_ratio) * N_LAT + batch.maneuver

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """MSE (m^2) of the true maneuver's mean while pre-training; afterwards mean per-step NLL
        + lateral CE + longitudinal CE."""
        lat = batch.maneuver
        lon = lon_maneuver(batch, self.cfg.brake_ratio)
        modes = out.extra["traj_modes"]
        B = batch.batch_size
        # all 6 modes (evaluation) or only the true one (training)
        true_mode = lon * N_LAT + lat if modes.shape[1] > 1 else torch.zeros_like(lat)
        pred = modes[torch.arange(B, device=lat.device), true_mode]  # (B, T_f, 5)
        mse = masked_mean(((pred[..., :2] - batch.fut_xy) ** 2).sum(-1), batch.fut_mask)
        nll_phase = self.use_nll
        if self.training and torch.is_grad_enabled():
            self.train_steps += 1
        parts = {"mse": float(mse.detach())}
        if not nll_phase:
            parts["phase_nll"] = 0.0
            return mse, parts
        nll = masked_mean(bivariate_nll(pred, batch.fut_xy), batch.fut_mask)
        ce_lat = F.cross_entropy(out.extra["lat_logit"], lat)
        ce_lon = F.cross_entropy(out.extra["lon_logit"], lon)
        parts.update(nll=float(nll.detach()), ce_lat=float(ce_lat.detach()), ce_lon=float(ce_lon.detach()),
                     phase_nll=1.0)
        return nll + ce_lat + ce_lon, parts


def build(cfg: CSLSTMConfig) -> CSLSTM:
    if cfg.arch != ARCH:
        raise ValueError(f"cs_lstm.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return CSLSTM(cfg)
