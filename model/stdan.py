"""STDAN: spatial-temporal dynamic attention with an intention-conditioned decoder.

Chen, Zhang, Gao, Wu, Chen, Wang, "Intention-Aware Vehicle Trajectory Prediction Based on Spatial-Temporal
Dynamic Attention Network for Internet of Vehicles", IEEE T-ITS 23(10), 2022 (public code: xbchen82/stdan,
``model5f_mult.py`` / ``train5f.py`` / ``config.py`` / ``loader2.py`` / ``evaluate5f.py``; built on
CS-LSTM's code and ``.mat`` data layout). Read, not copied; this module is written from that description.

Shapes: B windows, G = 39 social-grid cells, T_h history steps, T_f future steps, H heads of width d,
C = encoder width.

What the public code does (its released ``config.py``), and this module follows:
  * inputs: every vehicle's history relative to the target's position at t0 with its speed and
    acceleration (``f_length`` 5: x, y, class, v, a; here x, y, v, a: ``inputs="xyva"``, see below),
    3 s at 5 Hz; one encoder for the target and the social-grid vehicles: Linear(F, 32) + ELU ->
    LSTM(32, 64), keeping the hidden state of **every** history step (not only the last);
  * the social grid is CS-LSTM's 13 x 3 (``grid_hist`` / ``grid_mask``): the cells' hidden-state sequences
    are scattered into the grid, zeros in empty cells;
  * spatial attention at each history step t: the target's state h_t is the query (4 heads of 48), the 39
    cells' states at t the keys and values (empty cells take part with zero states, as in the code);
    scaled by sqrt(C) (the code's ``/ sqrt(lstm_encoder_size)``); the heads' output through a gated linear
    unit (GLU: Linear * sigmoid(Linear), to C) and added to h_t, then LayerNorm;
  * temporal attention: multi-head self-attention over the T_h steps of that sequence (queries, keys and
    values projected to 4 x 48, scaled by sqrt(C)), a second GLU, added to h and normalised by the same
    LayerNorm (``use_spatial`` False in the released config: the spatial output enters only through the
    temporal attention's input; ``use_spatial=True`` adds it to the sum as well);
  * intention: from the last step's fused state, Linear(C, 4 x 48) + ELU -> Linear(4 x 48, C) ->
    LayerNorm -> ELU, then lateral (3) and longitudinal (2) softmax heads;
  * the decoder's input at each future step k is a softmax-weighted sum over the T_h fused states, with
    weights ``mapping`` (T_h, T_f, 5) . [lat one-hot | lon one-hot] (a learned, intention-dependent
    attention over history steps, Glorot-initialised), concatenated with the intention, through Linear(C +
    5, C) -> LSTM(C, C) -> Linear(C, 5): (mu_x, mu_y, sigma_x, sigma_y, rho) per step, exp() on the sigmas
    and tanh() on rho;
  * released config (``intention="predicted"``, the paper's single-mode figures): the mapping uses the
    one-hot of the predicted maneuvers (argmax, no gradient) and the decoder is fed the predicted
    probabilities, in training and evaluation alike: one trajectory per window;
  * ``intention="maneuver"`` (the code's ``use_maneuvers``, multi-modal): trained on the true maneuver,
    in evaluation all six maneuvers are decoded (``ModelOutput.modes``, probability p(lat) x p(lon));
  * loss (``train5f.py``): MSE for ``pre_epoch`` = 6 epochs, then the bivariate Gaussian NLL; the lateral and
    longitudinal cross-entropy are added throughout;
  * training: Adam lr 5e-4, ExponentialLR gamma 0.6 per epoch, batch 128, each module's gradient norm
    clipped at 10, 20 epochs, dropout 0 (``RECIPES``).

Where this module departs from the public code, and why:
  * no vehicle class input (xtrack's windows carry sizes, not NGSIM's class): F = 4 (x, y, speed, a_lon);
  * the output parameterisation (``model.baseline_parts``, as for CS-LSTM): the linear output is a
    standardised mean velocity from the t0 position (``output="displacement"``) or a residual on constant
    velocity (``output="cv"``, preset ``stdan-cv``); positions in metres divided by 25 m / 4 m, speed and
    acceleration standardised (the code feeds raw feet and ft/s);
  * 2 longitudinal classes (normal / braking, the CS-LSTM layout's; the released config reads a data set
    with 3);
  * the textbook Gaussian NLL (the code's ``maskedNLL`` treats "sigma" as an inverse std); categorical
    cross-entropy on logits;
  * one gradient-norm clip over the whole model (the code clips the encoder and the generator
    separately, each at 10);
  * a neighbour with a partial history keeps it, masked (the code drops it);
  * the budget in optimiser steps (``RECIPES``), the kept checkpoint chosen by validation ADE (the code
    saves every epoch and evaluates one by hand).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelOutput, run_rnn
from xtrack.model.baseline_parts import encode_grid
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import T_FUT, T_HIST
from xtrack.model.maneuver_parts import N_LAT, N_LON, ManeuverBaseline, ManeuverConfig
from xtrack.model.recipe import TrainRecipe

ARCH = "stdan"
INTENTIONS = ("predicted", "maneuver")


@dataclass(frozen=True)
class STDANConfig(ManeuverConfig):
    """Sizes follow the released ``config.py``. inputs / output / input_embedding / encoder_hidden /
    position_scale_m, pretrain_epochs / pretrain_steps / brake_ratio: see
    ``model.maneuver_parts.ManeuverConfig`` (pretrain_epochs: the released ``pre_epoch``, 6). heads x
    head_dim: both attentions. use_spatial: also add the spatial attention's output to the fused sum
    (released: False). intention: "predicted" (one trajectory decoded with the predicted maneuver; released)
    | "maneuver" (the six maneuvers; trained on the true one). t_hist / t_fut: the window's history / future
    steps (``in_length`` / ``out_length``: the intention mapping is learned per (history step, future
    step))."""

    arch: str = ARCH
    inputs: str = "xyva"
    heads: int = 4
    head_dim: int = 48
    use_spatial: bool = False
    intention: str = "predicted"
    pretrain_epochs: int = 6
    t_hist: int = T_HIST
    t_fut: int = T_FUT

    CHOICES = {**ManeuverConfig.CHOICES, "intention": INTENTIONS}


class GLU(nn.Module):
    """Gated linear unit: Linear(x) * sigmoid(Linear(x)); (..., n_in) -> (..., n_out)."""

    def __init__(self, n_in: int, n_out: int) -> None:
        super().__init__()
        self.value = nn.Linear(n_in, n_out)
        self.gate = nn.Linear(n_in, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.value(x) * torch.sigmoid(self.gate(x))


def heads_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, scale: float) -> torch.Tensor:
    """Multi-head scaled dot-product attention over the second-to-last axis of k / v.

    q (..., Q, H d), k / v (..., K, H d) -> (..., Q, H d): per head softmax((q k^T) / scale) v."""
    *lead, n_q, hd = q.shape
    d = hd // heads
    qh = q.reshape(*lead, n_q, heads, d).transpose(-2, -3)  # (..., H, Q, d)
    kh = k.reshape(*lead, k.shape[-2], heads, d).transpose(-2, -3)
    vh = v.reshape(*lead, v.shape[-2], heads, d).transpose(-2, -3)
    alpha = (qh @ kh.transpose(-1, -2) / scale).softmax(-1)  # (..., H, Q, K)
    return (alpha @ vh).transpose(-2, -3).reshape(*lead, n_q, hd)


class STDAN(ManeuverBaseline):
    """forward(batch) -> ModelOutput(xy (B, T_f, 2) m, modes: the six maneuvers in evaluation for
    ``intention="maneuver"``, extra: ``model.maneuver_parts.ManeuverBaseline.maneuver_output``)."""

    def __init__(self, cfg: STDANConfig) -> None:
        super().__init__(cfg, ce_in_pretrain=True)
        self.cfg = cfg
        C, HD = cfg.encoder_hidden, cfg.heads * cfg.head_dim
        self.ip_emb = nn.Linear(self.n_inputs, cfg.input_embedding)
        self.lstm = nn.LSTM(cfg.input_embedding, C, batch_first=True)
        self.act = nn.ELU()
        self.q_s, self.k_s, self.v_s = nn.Linear(C, HD), nn.Linear(C, HD), nn.Linear(C, HD)
        self.glu_s = GLU(HD, C)
        self.q_t, self.k_t, self.v_t = nn.Linear(C, HD), nn.Linear(C, HD), nn.Linear(C, HD)
        self.glu_t = GLU(HD, C)
        self.norm = nn.LayerNorm(C)
        self.man_fc1 = nn.Linear(C, HD)
        self.man_fc2 = nn.Linear(HD, C)
        self.man_norm = nn.LayerNorm(C)
        self.op_lat = nn.Linear(C, N_LAT)
        self.op_lon = nn.Linear(C, N_LON)
        self.mapping = nn.Parameter(torch.empty(cfg.t_hist, cfg.t_fut, N_LAT + N_LON))  # (T_h, T_f, 5)
        nn.init.xavier_uniform_(self.mapping, gain=1.414)
        self.dec_in = nn.Linear(C + N_LAT + N_LON, C)
        self.dec_lstm = nn.LSTM(C, C, batch_first=True)
        self.op = nn.Linear(C, 5)
        self._register_schedule()
        self.scale_att = math.sqrt(C)

    # -- model -------------------------------------------------------------------------------------
    def _states(self, x: torch.Tensor) -> torch.Tensor:
        """(N, T_h, F) inputs -> (N, T_h, C) the LSTM's hidden state at every step."""
        h, _ = run_rnn(self.lstm, self.act(self.ip_emb(x)))
        return h

    def spatial_attention(self, h: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Each step's target state attending over the grid cells' states at that step.

        h (B, T_h, C), cells (B, T_h, G, C) -> (B, T_h, H d). The same function as projecting every cell to
        keys and values (``k_s(cells)``, ``v_s(cells)``), computed in the state space instead:
        q . (W_k s + b_k) = (W_k^T q) . s + q . b_k, and sum_g alpha_g (W_v s_g + b_v) = W_v (sum_g alpha_g
        s_g) + b_v since the weights sum to 1; this keeps the cost of 39 cells x 16 steps at C, not H d,
        per cell (3-4x faster on a CPU)."""
        H, d, C = self.cfg.heads, self.cfg.head_dim, self.cfg.encoder_hidden
        q = self.q_s(h).unflatten(-1, (H, d))  # (B, T_h, H, d)
        wk, bk = self.k_s.weight.view(H, d, C), self.k_s.bias.view(H, d)
        wv, bv = self.v_s.weight.view(H, d, C), self.v_s.bias.view(H, d)
        logits = torch.einsum("bthc,btgc->bthg", torch.einsum("bthd,hdc->bthc", q, wk), cells)
        alpha = ((logits + torch.einsum("bthd,hd->bth", q, bk)[..., None]) / self.scale_att).softmax(-1)
        mixed = torch.einsum("bthg,btgc->bthc", alpha, cells)  # (B, T_h, H, C)
        return (torch.einsum("bthc,hdc->bthd", mixed, wv) + bv).flatten(-2)

    def encode(self, batch: WindowBatch) -> torch.Tensor:
        """(B, T_h, C) the fused spatial-temporal state of every history step."""
        B, T_h = batch.batch_size, batch.t_hist
        C, H = self.cfg.encoder_hidden, self.cfg.heads
        h = self._states(self.features(batch.hist_traj[:, :1], batch.hist_mask[:, :1], batch)[:, 0])  # (B, T_h, C)
        grid_x = self.features(batch.grid_hist, batch.grid_mask, batch)  # (B, G, T_h, F)
        G = grid_x.shape[1]
        cells = encode_grid(lambda x: self._states(x).reshape(x.shape[0], -1), grid_x, batch.grid_occupied,
                            T_h * C).view(B, G, T_h, C).transpose(1, 2)  # (B, T_h, G, C), zeros where empty
        spa = self.glu_s(self.spatial_attention(h, cells))  # (B, T_h, C)
        fused = self.norm(h + spa)
        tem = self.glu_t(heads_attention(self.q_t(fused), self.k_t(fused), self.v_t(fused), H, self.scale_att))
        return self.norm(h + spa + tem) if self.cfg.use_spatial else self.norm(h + tem)

    def forward(self, batch: WindowBatch) -> ModelOutput:
        """xy (B, T_f, 2) m; extra ``traj_modes`` (B, M, T_f, 5) mu_x, mu_y, sigma_x, sigma_y (m), rho, with
        M = 1 ("predicted"; "maneuver" while training) or 6 ("maneuver" in evaluation, mode = lon * 3 +
        lat, also as ``modes``); ``lat_prob`` / ``lon_prob`` / ``mode_prob``; ``intention`` (B, T_f, T_h)
        the decoder's weights over history steps (of the most likely mode for "maneuver")."""
        B, T_f = batch.batch_size, batch.t_fut
        if (batch.t_hist, T_f) != (self.cfg.t_hist, self.cfg.t_fut):
            raise ValueError(f"stdan: windows of {batch.t_hist} history / {T_f} future steps; the model has "
                             f"{self.cfg.t_hist} / {self.cfg.t_fut}")
        values = self.encode(batch)  # (B, T_h, C)
        state = self.act(self.man_fc1(values[:, -1]))
        state = self.act(self.man_norm(self.man_fc2(state)))
        lat_logit, lon_logit = self.op_lat(state), self.op_lon(state)
        if self.cfg.intention == "predicted":
            hard = torch.cat([F.one_hot(lat_logit.argmax(1), N_LAT), F.one_hot(lon_logit.argmax(1), N_LON)], 1)
            index = hard.to(values.dtype)[:, None]  # (B, 1, 5): what the mapping is chosen by
            fed = torch.cat([lat_logit.softmax(1), lon_logit.softmax(1)], 1)[:, None]  # what the decoder is fed
        else:
            index = fed = self.decoded_onehots(batch).to(values.dtype)  # (B, M, 5)
        M = index.shape[1]
        weights = torch.einsum("htc,bmc->bmth", self.mapping, index).softmax(-1)  # (B, M, T_f, T_h)
        dec = weights @ values[:, None]  # (B, M, T_f, C)
        dec = self.dec_in(torch.cat([dec, fed[:, :, None].expand(-1, -1, T_f, -1)], -1))
        h, _ = run_rnn(self.dec_lstm, dec.reshape(B * M, T_f, -1))
        raw = self.op(h).view(B, M, T_f, 5)
        out = self.maneuver_output(self.gaussian(raw, batch), lat_logit, lon_logit)
        top = out.extra["mode_prob"].argmax(1) if M > 1 else torch.zeros(B, dtype=torch.long, device=raw.device)
        out.extra["intention"] = weights[torch.arange(B, device=raw.device), top]
        return out


_REF = STDANConfig()
PRESETS: dict[str, STDANConfig] = {ARCH: _REF, "stdan-cv": replace(_REF, output="cv"),
                                   "stdan-man": replace(_REF, intention="maneuver")}
#: the released ``train5f.py`` / ``config.py`` (Adam lr 5e-4, ExponentialLR 0.6 per epoch, batch 128, clip
#: 10, 20 epochs of which 6 MSE) with each epoch a fixed number of optimiser steps: the original's epochs
#: are ~46,000 steps each on NGSIM's ~5.9 M training samples (~920,000 in all), unaffordable here; 100 per
#: epoch is the 2,000 updates every learned baseline gets here (docs/results.md)
_REF_RECIPE = TrainRecipe(epochs=20, batch_size=128, lr=5e-4, optimizer="adam", grad_clip=10.0,
                          schedule="exponential", lr_decay=0.6, patience=20, epoch_steps=100)
RECIPES: dict[str, TrainRecipe] = dict.fromkeys(PRESETS, _REF_RECIPE)


def build(cfg: STDANConfig) -> STDAN:
    if cfg.arch != ARCH:
        raise ValueError(f"stdan.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return STDAN(cfg)
