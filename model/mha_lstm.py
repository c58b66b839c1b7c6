"""MHA-LSTM baseline: LSTM encoders + multi-head attention of the target over its social grid.

Messaoud, Yahiaoui, Verroust-Blondet, Nashashibi, "Attention Based Vehicle Trajectory Prediction",
IEEE T-IV 6(1), 2021 (hal-02543967). No code was published with the paper; what follows is taken from the
paper's description (as summarised by the X-TRACK paper and by a public re-implementation found with the
search tool, ``Model_MultiHeadAttention_LSTM``), and where neither says, from CS-LSTM's code that the
paper builds on and compares with on the same NGSIM pipeline.

Shapes: B windows, S = 9 slots (0 = target), G = 39 social-grid cells, T_h history steps, T_f future steps,
H attention heads, d width per head.

Follows the paper:
  * inputs: (x, y) histories relative to the target's position at t0 (the "+f" variant adds motion
    features: ``inputs="xyva"``);
  * one LSTM encoder (input embedding 32 + LeakyReLU(0.1), hidden 64) shared by all vehicles;
  * the surrounding vehicles are those of CS-LSTM's 13 x 3 social grid (every vehicle within 90 ft in the
    target's and the adjacent lanes: ``grid_hist`` / ``grid_mask`` of the window stage);
  * multi-head attention (4 heads): the target's encoding is the query, the grid vehicles' encodings are
    the keys and values (separate linear projections per head, scaled dot product, softmax over the
    occupied cells);
  * multi-modal output: each head's attention output, concatenated with the target's encoding, is decoded
    by an LSTM (hidden 128; the context repeated at every step, as in CS-LSTM's code) into one trajectory,
    and a small network (Linear(H d, 64) + LeakyReLU + Linear(64, H)) on all heads' outputs gives the
    probability of each; training: the squared error of the trajectory closest to the ground truth plus the
    cross-entropy of picking it (winner takes all); the point prediction is the most probable trajectory.

Choices made here:
  * the output parameterisation (``model.baseline_parts``): the decoder's linear output is read as a
    standardised mean velocity (``output="displacement"``, default) or as a residual on constant velocity
    (``output="cv"``, preset ``mha-lstm-cv``); positions divided by a fixed 25 m / 4 m;
  * the target itself is also a key (like a GAT self loop), so a target with an empty grid still gets a
    defined attention output (a softmax over an all-masked set would be NaN);
  * d = 32 per head (the re-implementation's); ``multimodal=False`` decodes one trajectory from all heads;
  * the recipe: the paper gives none in code; this uses CS-LSTM's reference one (Adam lr 1e-3, batch 128,
    gradient norm clipped at 10) for 30 epochs of 67 optimiser steps with early stopping (patience 5) on
    validation ADE;
  * ``ModelOutput.attention`` reports the weights per slot (slot 0 = the target's key, slot s = the cell
    holding slot s's vehicle, 0 for a slot outside the grid), so they sum to at most 1: grid vehicles in
    no slot hold the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelOutput
from xtrack.model.baseline_parts import BaselineConfig, BaselineModel, encode_grid, repeat_decode
from xtrack.model.batch import WindowBatch
from xtrack.model.cs_lstm import LSTMEncoder
from xtrack.model.masking import masked_mean
from xtrack.model.recipe import TrainRecipe

ARCH = "mha-lstm"


@dataclass(frozen=True)
class MHALSTMConfig(BaselineConfig):
    """inputs / output / input_embedding / encoder_hidden / position_scale_m: see
    ``model.baseline_parts.BaselineConfig``; heads x head_dim: attention; multimodal: one trajectory per head
    (the paper) or a single one."""

    arch: str = ARCH
    heads: int = 4
    head_dim: int = 32
    decoder_hidden: int = 128
    multimodal: bool = True


_REF = MHALSTMConfig()
PRESETS: dict[str, MHALSTMConfig] = {ARCH: _REF, "mha-lstm-cv": replace(_REF, output="cv")}
#: CS-LSTM's reference recipe (the paper publishes no code), 30 epochs with early stopping, each epoch 67
#: optimiser steps (``TrainRecipe.epoch_steps``): the 2,000 updates every learned baseline gets here
#: (docs/results.md)
_RECIPE = TrainRecipe(epochs=30, batch_size=128, lr=1e-3, optimizer="adam", grad_clip=10.0,
                      schedule="constant", patience=5, epoch_steps=67)
RECIPES: dict[str, TrainRecipe] = dict.fromkeys(PRESETS, _RECIPE)


class MHALSTM(BaselineModel):
    """forward(batch) -> ModelOutput(xy (B, T_f, 2) m, attention [(B, S, heads)], extra: ``traj_modes``
    (B, M, T_f, 2), ``mode_prob`` (B, M), ``mode_logit`` (B, M); M = heads (multimodal) or 1)."""

    def __init__(self, cfg: MHALSTMConfig) -> None:
        super().__init__(cfg)
        self.cfg = cfg
        H, d, C = cfg.heads, cfg.head_dim, cfg.encoder_hidden
        self.enc = LSTMEncoder(self.n_inputs, cfg.input_embedding, C)
        self.q = nn.Linear(C, H * d)
        self.k = nn.Linear(C, H * d)
        self.v = nn.Linear(C, H * d)
        self.n_modes = H if cfg.multimodal else 1
        dec_in = C + (d if cfg.multimodal else H * d)
        self.dec = nn.LSTM(dec_in, cfg.decoder_hidden, batch_first=True)
        self.op = nn.Linear(cfg.decoder_hidden, 2)
        self.prob = nn.Sequential(nn.Linear(H * d, 64), nn.LeakyReLU(0.1), nn.Linear(64, self.n_modes))

    def forward(self, batch: WindowBatch) -> ModelOutput:
        cfg = self.cfg
        B, S = batch.batch_size, batch.hist_traj.shape[1]
        H, d = cfg.heads, cfg.head_dim
        tgt = self.enc(self.features(batch.hist_traj[:, :1], batch.hist_mask[:, :1], batch)[:, 0])  # (B, C)
        occupied = batch.grid_occupied
        cells = encode_grid(self.enc, self.features(batch.grid_hist, batch.grid_mask, batch), occupied,
                            cfg.encoder_hidden)  # (B, G, C)
        keys = torch.cat([tgt[:, None], cells], 1)  # (B, 1 + G, C): key 0 = the target itself
        kmask = torch.cat([torch.ones_like(occupied[:, :1]), occupied], 1)
        q = self.q(tgt).view(B, H, 1, d)
        k = self.k(keys).view(B, -1, H, d).transpose(1, 2)  # (B, H, 1 + G, d)
        v = self.v(keys).view(B, -1, H, d).transpose(1, 2)
        logits = (q @ k.transpose(2, 3)).squeeze(2) / math.sqrt(d)  # (B, H, 1 + G)
        alpha = logits.masked_fill(~kmask[:, None], float("-inf")).softmax(-1)
        heads = (alpha[..., None] * v).sum(2)  # (B, H, d)
        if cfg.multimodal:
            ctx = torch.cat([tgt[:, None].expand(-1, H, -1), heads], -1)  # (B, H, C + d)
        else:
            ctx = torch.cat([tgt, heads.flatten(1)], -1)[:, None]  # (B, 1, C + H d)
        M = self.n_modes
        raw = repeat_decode(self.dec, self.op, ctx.reshape(B * M, -1), batch.t_fut).view(B, M, batch.t_fut, 2)
        modes = self.positions(raw, batch)
        mode_logit = self.prob(heads.flatten(1))  # (B, M)
        mode_p = mode_logit.softmax(1)
        xy = modes[torch.arange(B, device=modes.device), mode_p.argmax(1)]
        # per-slot view of the attention: slot 0 = the target's key, slot s = the key of the cell holding it
        cell = batch.grid_cell
        key = torch.where(cell >= 0, cell + 1, torch.zeros_like(cell))  # (B, S)
        per_slot = alpha.gather(2, key[:, None, :].expand(-1, H, -1))  # (B, H, S)
        keep = (cell >= 0) | (torch.arange(S, device=cell.device) == 0)
        att = (per_slot * keep[:, None].to(per_slot.dtype)).transpose(1, 2)  # (B, S, H)
        extra = {"traj_modes": modes, "mode_prob": mode_p, "mode_logit": mode_logit}
        return ModelOutput(xy=xy, attention=[att], extra=extra)

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Winner takes all: squared Euclidean error (m^2, mean over steps) of the closest mode, plus the
        cross-entropy of the mode probabilities against that mode (no CE with a single mode)."""
        err = masked_mean(((out.extra["traj_modes"] - batch.fut_xy[:, None]) ** 2).sum(-1), batch.fut_mask,
                          -1, step_dim=-1)  # (B, M)
        best = err.detach().argmin(1)
        mse = err.gather(1, best[:, None]).mean()
        parts = {"mse": float(mse.detach())}
        if self.n_modes == 1:
            return mse, parts
        ce = F.cross_entropy(out.extra["mode_logit"], best)
        parts["ce_mode"] = float(ce.detach())
        return mse + ce, parts


def build(cfg: MHALSTMConfig) -> MHALSTM:
    if cfg.arch != ARCH:
        raise ValueError(f"mha_lstm.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return MHALSTM(cfg)
