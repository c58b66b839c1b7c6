"""WSiP: wave-superposition-inspired pooling of the social grid, on CS-LSTM's encoder-decoder.

Wang, Ren, Deng, Wang, Yang, Zhou, Wang, Wang, "WSiP: Wave Superposition Inspired Pooling for Dynamic
Interactions-Aware Trajectory Prediction", AAAI 2023 (public code: Chopin0123/WSiP, ``model.py`` /
``train.py`` / ``evaluate.py`` / ``utils.py``; built on CS-LSTM's code and data layout). Read, not copied;
this module is written from that description.

Shapes: B windows, G = 39 social-grid cells (13 rows x 3 lanes), T_h history steps, T_f future steps,
C = 64 encoder width.

Why this one of the four the issue offers (HLTP, BAT, WSiP, PiP): its ``model.py`` is self-contained and
runs on exactly what xtrack's windows hold, CS-LSTM's 13 x 3 grid of (x, y) histories at 5 Hz; HLTP's
teacher needs 30-step histories, a GATv2 over per-cell velocity / acceleration / maneuver matrices and a
transformer sized for a fixed batch of 128, and its student is distilled from that teacher; BAT needs the
graph centralities (degree, closeness, eigenvector, adjacency means) of its own loader and polar
coordinates; PiP conditions on the planned future trajectory of a controlled ego vehicle, which highway
windows of recorded traffic do not have.

What the public code does, and this module follows (``use_planning`` False, ``use_maneuvers`` True):
  * CS-LSTM's encoder: Linear(2, 32) + LeakyReLU(0.1) -> LSTM(32, 64) shared by the target and every grid
    vehicle, (x, y) relative to the target's position at t0, 3 s at 5 Hz; the target's dynamics
    Linear(64, 32) + LeakyReLU;
  * the social tensor (B, 64, 13, 3): the grid vehicles' encodings scattered into their cells, zeros
    elsewhere, and the target's own encoding in the centre cell (row 6, own lane);
  * one WaveBlock (Wave-MLP, Tang et al. 2022) over it: x + PATM(BN(x)), then x + MLP(BN(x)) (1x1 convs
    64 -> 256 -> 64, GELU). PATM represents each token as a wave: amplitude from a 1x1 conv, phase
    theta = ReLU(BN(1x1 conv)), the token as [amp cos theta, amp sin theta]; two token-mixing grouped
    convolutions, (1, 7) across the lanes and (7, 1) along the road (padding 3), and a channel 1x1 conv,
    reweighted per channel by a softmax over the three branches from an MLP on their global average pool,
    then a 1x1 projection;
  * the interaction feature is the block's output at the centre cell, concatenated with the dynamics
    (96); CS-LSTM's lateral / longitudinal softmax heads and its maneuver-conditioned decoder on it
    (LSTM(96 + 5, 128), the context repeated at every future step, Linear(128, 5), exp() / tanh());
  * training (``train.py``): Adam (lr 1e-3, torch's default), batch 128, gradient norm clipped at 10, 4
    epochs of MSE on the true maneuver's mean, then 4 of NLL + lateral / longitudinal cross-entropy;
    evaluation: the mean of the most likely maneuver (argmax of p_lat and of p_lon).

Where this module departs from the public code, and why:
  * the 13 x 3 grid and no planning input: the published ``train.py`` / ``evaluate.py`` import a
    ``model3`` / ``utils3`` that were not published and read a 13 x 5 grid with the planned trajectories of
    PiP's data set; ``model.py`` supports ``use_planning`` False, and its target cell [6, 2] is the centre
    of its 13 x 5 grid: on 13 x 3 the centre is [6, 1];
  * what CS-LSTM's module here departs in too (``model.cs_lstm``): the output parameterisation
    (``output="displacement"`` / ``"cv"``, preset ``wsip-cv``), positions in metres / 25 m / 4 m, the
    textbook NLL, cross-entropy on logits, a grid cell holding its nearest vehicle, partial neighbour
    histories kept (masked);
  * the budget in optimiser steps (``RECIPES``), the kept checkpoint chosen by validation ADE (the code
    keeps its last epoch).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.baseline_parts import encode_grid, grid_image
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import GRID_COLS, GRID_ROWS
from xtrack.model.cs_lstm import LSTMEncoder
from xtrack.model.maneuver_parts import ManeuverConfig, ManeuverLSTMBaseline
from xtrack.model.recipe import TrainRecipe

ARCH = "wsip"
#: the target's own cell of the 13 x 3 grid: the middle row (alongside), the own-lane column
CENTRE = (GRID_ROWS // 2, GRID_COLS // 2)


@dataclass(frozen=True)
class WSiPConfig(ManeuverConfig):
    """Sizes follow the public ``train.py``. inputs / output / input_embedding / encoder_hidden /
    position_scale_m, pretrain_epochs (the public code's 4) / pretrain_steps / brake_ratio: see
    ``model.maneuver_parts.ManeuverConfig``. mlp_ratio: the WaveBlock MLP's hidden width / C."""

    arch: str = ARCH
    dyn_embedding: int = 32
    decoder_hidden: int = 128
    mlp_ratio: float = 4.0
    pretrain_epochs: int = 4


class ChannelMLP(nn.Module):
    """1x1 conv (C -> hidden) -> GELU -> 1x1 conv (-> out) on (B, C, H, W)."""

    def __init__(self, n_in: int, hidden: int, n_out: int) -> None:
        super().__init__()
        self.fc1 = nn.Conv2d(n_in, hidden, 1)
        self.fc2 = nn.Conv2d(hidden, n_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class PATM(nn.Module):
    """Phase-aware token mixing on (B, C, H, W) -> (B, C, H, W) (see the module docstring)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc_h = nn.Conv2d(dim, dim, 1, bias=False)
        self.fc_w = nn.Conv2d(dim, dim, 1, bias=False)
        self.fc_c = nn.Conv2d(dim, dim, 1, bias=False)
        self.tfc_h = nn.Conv2d(2 * dim, dim, (1, 7), padding=(0, 3), groups=dim, bias=False)
        self.tfc_w = nn.Conv2d(2 * dim, dim, (7, 1), padding=(3, 0), groups=dim, bias=False)
        self.reweight = ChannelMLP(dim, dim // 4, dim * 3)
        self.proj = nn.Conv2d(dim, dim, 1)
        self.theta_h = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.BatchNorm2d(dim), nn.ReLU())
        self.theta_w = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.BatchNorm2d(dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, _, _ = x.shape
        th, tw = self.theta_h(x), self.theta_w(x)
        xh, xw = self.fc_h(x), self.fc_w(x)
        h = self.tfc_h(torch.cat([xh * torch.cos(th), xh * torch.sin(th)], 1))
        w = self.tfc_w(torch.cat([xw * torch.cos(tw), xw * torch.sin(tw)], 1))
        c = self.fc_c(x)
        a = self.reweight(F.adaptive_avg_pool2d(h + w + c, 1)).reshape(B, C, 3).permute(2, 0, 1).softmax(0)
        return self.proj(h * a[0, :, :, None, None] + w * a[1, :, :, None, None] + c * a[2, :, :, None, None])


class WaveBlock(nn.Module):
    """x + PATM(BN(x)), then x + MLP(BN(x)); (B, C, H, W) -> (B, C, H, W)."""

    def __init__(self, dim: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.BatchNorm2d(dim)
        self.attn = PATM(dim)
        self.norm2 = nn.BatchNorm2d(dim)
        self.mlp = ChannelMLP(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class WSiP(ManeuverLSTMBaseline):
    """CS-LSTM with its convolutional social pooling replaced by a WaveBlock read at the target's cell;
    forward / loss / modes as CS-LSTM's (:class:`model.maneuver_parts.ManeuverLSTMBaseline`)."""

    def __init__(self, cfg: WSiPConfig) -> None:
        super().__init__(cfg)
        self.cfg = cfg
        self.enc = LSTMEncoder(self.n_inputs, cfg.input_embedding, cfg.encoder_hidden)
        self.dyn_emb = nn.Linear(cfg.encoder_hidden, cfg.dyn_embedding)
        self.soc_emb = WaveBlock(cfg.encoder_hidden, cfg.mlp_ratio)
        self.build_decoder(cfg.encoder_hidden + cfg.dyn_embedding, cfg.decoder_hidden)

    def encode(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (context (B, 96), social tensor (B, 64, 13, 3) before the WaveBlock)."""
        tgt = self.features(batch.hist_traj[:, :1], batch.hist_mask[:, :1], batch)[:, 0]  # (B, T_h, F)
        grid_x = self.features(batch.grid_hist, batch.grid_mask, batch)  # (B, G, T_h, F)
        cells = encode_grid(self.enc, grid_x, batch.grid_occupied, self.cfg.encoder_hidden)  # (B, G, 64)
        h_tgt = self.enc(tgt)  # (B, 64)
        grid = grid_image(cells).clone()
        grid[:, :, CENTRE[0], CENTRE[1]] = h_tgt
        soc = self.soc_emb(grid)[:, :, CENTRE[0], CENTRE[1]]  # (B, 64)
        dyn = self.act(self.dyn_emb(h_tgt))  # (B, 32)
        return torch.cat([soc, dyn], 1), grid


_REF = WSiPConfig()
PRESETS: dict[str, WSiPConfig] = {ARCH: _REF, "wsip-cv": replace(_REF, output="cv")}
#: the public ``train.py`` (Adam lr 1e-3, batch 128, clip 10, 4 MSE + 4 NLL epochs) with each epoch a fixed
#: number of optimiser steps: the original's are ~46,000 each on NGSIM (~370,000 in all), unaffordable here;
#: 250 per epoch is the 2,000 updates every learned baseline gets here (docs/results.md)
_REF_RECIPE = TrainRecipe(epochs=8, batch_size=128, lr=1e-3, optimizer="adam", grad_clip=10.0,
                          schedule="constant", patience=8, epoch_steps=250)
RECIPES: dict[str, TrainRecipe] = dict.fromkeys(PRESETS, _REF_RECIPE)


def build(cfg: WSiPConfig) -> WSiP:
    if cfg.arch != ARCH:
        raise ValueError(f"wsip.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return WSiP(cfg)
