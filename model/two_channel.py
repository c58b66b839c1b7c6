"""Two-Channel baseline: GRU encoders + graph attention over the star graph + LSTM decoder.

Mo, Xing, Lv, "Graph and Recurrent Neural Network-based Vehicle Trajectory Prediction for Highway
Driving", ITSC 2021 (public code: Xiaoyu006/SATP-with-GNN, ``stp_base_model.py`` / ``stp_g_model.py`` /
``stp_gr_model.py`` / ``stp_data_pre.py`` / ``train.py`` / ``utils.py``, the single-target "GR" model).

Shapes: B windows, S = 9 slots (0 = target), T_h history steps, T_f future steps.

What the reference code does, and this module follows:
  * nodes: the target and up to 8 surrounding vehicles (same-lane preceding / following; in each adjacent
    lane the nearest one and its preceding / following) - the window stage's 8 slots; their (x, y)
    histories relative to the target's position at t0, 3 s at 5 Hz;
  * a recurrent channel: Linear(2, 16) + LeakyReLU(0.1) -> GRU(16, 32) -> LeakyReLU -> Linear(32, 32) +
    LeakyReLU, shared by every vehicle;
  * a graph channel: the star graph with edges both ways between the target and each neighbour
    (``turn_data_item_to_pyg``) plus GATConv's self loops; GATConv(32, 32, 3 heads, concat) ->
    GATConv(96, 32, 3 heads, concat), no activation between them, then the target's node through
    Linear(96, 32) + LeakyReLU;
  * the decoder: [target's recurrent encoding; its graph encoding] (64) repeated at every future step into
    a 2-layer LSTM (hidden 64) and a linear layer to (x, y);
  * the loss (``maskedMSE``): mean over steps of 20 x (lateral error)^2 + 0.5 x (longitudinal error)^2 (the
    reference's x is NGSIM's lateral ``Local_X``);
  * training (``train.py``, single target): Adam lr 1e-3 (constant), batch 16, gradient norm clipped at 10,
    50 epochs, the weights with the best validation error kept (``RECIPES["two-channel"]``: epochs of a
    fixed number of optimiser steps).

Where this code departs from the reference, and why:
  * the output parameterisation (``model.baseline_parts``): the reference's linear layer gives the
    position relative to the t0 position directly (an untrained model stands still); here the same output
    is read as a standardised mean velocity (``output="displacement"``, default) or as a residual on
    constant velocity (``output="cv"``, preset ``two-channel-cv``);
  * positions in metres divided by a fixed 25 m / 4 m (the reference feeds raw feet);
  * 25 future steps at 0.2 s (the reference predicts 10 at 0.5 s): the project's protocol;
  * a neighbour with a partial history keeps it, masked (the reference drops the whole sample); ghost and
    absent slots are not nodes (the reference has no ghosts; it just has fewer nodes);
  * the kept checkpoint is chosen by validation ADE (the reference: RMSE at the last step).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn
from torch_geometric.nn import GATConv

from xtrack.model.base import ModelOutput, run_rnn
from xtrack.model.baseline_parts import BaselineConfig, BaselineModel, repeat_decode
from xtrack.model.batch import WindowBatch
from xtrack.model.masking import masked_mean
from xtrack.model.recipe import TrainRecipe

ARCH = "two-channel"


@dataclass(frozen=True)
class TwoChannelConfig(BaselineConfig):
    """Sizes follow the reference's ``train.py`` (single target). inputs / output / input_embedding /
    encoder_hidden / position_scale_m: see ``model.baseline_parts.BaselineConfig``. loss_weight_lon / _lat:
    weights of the squared longitudinal / lateral error."""

    arch: str = ARCH
    input_embedding: int = 16
    encoder_hidden: int = 32
    dyn_embedding: int = 32
    gat_heads: int = 3
    decoder_hidden: int = 64
    decoder_layers: int = 2
    loss_weight_lon: float = 0.5
    loss_weight_lat: float = 20.0


_REF = TwoChannelConfig()
PRESETS: dict[str, TwoChannelConfig] = {ARCH: _REF, "two-channel-cv": replace(_REF, output="cv")}
#: the reference ``train.py`` (single target): Adam lr 1e-3 constant, batch 16, clip 10, 50 epochs, best val,
#: with each epoch a fixed number of optimiser steps (``TrainRecipe.epoch_steps``): the reference's epochs
#: pass over every frame within 13 s of a lane change of US-101's single-lane-change vehicles (its size is
#: not published; 10^4-10^5 steps per epoch at batch 16); 40 per epoch is the 2,000 updates every learned
#: baseline gets here (docs/results.md)
_REF_RECIPE = TrainRecipe(epochs=50, batch_size=16, lr=1e-3, optimizer="adam", grad_clip=10.0,
                          schedule="constant", patience=50, epoch_steps=40)
RECIPES: dict[str, TrainRecipe] = dict.fromkeys(PRESETS, _REF_RECIPE)


def star_edges(nodes: torch.Tensor) -> torch.Tensor:
    """(2, E) edge_index over the B*S flattened slots: target <-> every neighbour node, both ways.

    nodes: (B, S) bool, the slots that are graph nodes (slot 0 is the target). Node id = b * S + s.
    Rows: source, target (PyG convention); neighbour -> target edges first.
    """
    B, S = nodes.shape
    nb = nodes.clone()
    nb[:, 0] = False
    b, s = torch.nonzero(nb, as_tuple=True)
    src, dst = b * S + s, b * S
    return torch.stack([torch.cat([src, dst]), torch.cat([dst, src])])


def target_attention(edge_index: torch.Tensor, alpha: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """(B, S, H) attention of each target over its slots from GATConv's (edge_index, alpha)
    (self loops included: slot 0 is the target attending to itself)."""
    src, dst = edge_index
    into_target = dst % S == 0
    att = alpha.new_zeros(B * S, alpha.shape[1])
    att[src[into_target]] = alpha[into_target]  # src = b*S + s of the star of b
    return att.view(B, S, -1)


class TwoChannel(BaselineModel):
    """forward(batch) -> ModelOutput(xy (B, T_f, 2) m, attention [(B, S, 3)] * 2)."""

    def __init__(self, cfg: TwoChannelConfig) -> None:
        super().__init__(cfg)
        self.cfg = cfg
        self.ip_emb = nn.Linear(self.n_inputs, cfg.input_embedding)
        self.enc = nn.GRU(cfg.input_embedding, cfg.encoder_hidden, batch_first=True)
        self.dyn_emb = nn.Linear(cfg.encoder_hidden, cfg.dyn_embedding)
        width = cfg.encoder_hidden * cfg.gat_heads
        self.gat1 = GATConv(cfg.dyn_embedding, cfg.encoder_hidden, heads=cfg.gat_heads, concat=True)
        self.gat2 = GATConv(width, cfg.encoder_hidden, heads=cfg.gat_heads, concat=True)
        self.nbrs_fc = nn.Linear(width, cfg.encoder_hidden)
        self.dec = nn.LSTM(cfg.dyn_embedding + cfg.encoder_hidden, cfg.decoder_hidden,
                           num_layers=cfg.decoder_layers, batch_first=True)
        self.op = nn.Linear(cfg.decoder_hidden, 2)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, batch: WindowBatch) -> ModelOutput:
        B, S, T_h, _ = batch.hist_traj.shape
        x = self.act(self.ip_emb(self.features(batch.hist_traj, batch.hist_mask, batch)))  # (B, S, T_h, 16)
        _, h = run_rnn(self.enc, x.reshape(B * S, T_h, -1))
        enc = self.act(self.dyn_emb(self.act(h[-1])))  # (B*S, 32)
        ei = star_edges(batch.slot_valid & ~batch.slot_ghost)
        g1, (ei1, a1) = self.gat1(enc, ei, return_attention_weights=True)
        g2, (ei2, a2) = self.gat2(g1, ei, return_attention_weights=True)  # (B*S, 96)
        tgt = torch.arange(B, device=enc.device) * S
        ctx = torch.cat([enc[tgt], self.act(self.nbrs_fc(g2[tgt]))], 1)  # (B, 64)
        raw = repeat_decode(self.dec, self.op, ctx, batch.t_fut)  # (B, T_f, 2)
        att = [target_attention(ei1, a1, B, S), target_attention(ei2, a2, B, S)]
        return ModelOutput(xy=self.positions(raw, batch), attention=att)

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """The reference's weighted MSE (m^2): mean over windows and steps of w_lon e_x^2 + w_lat e_y^2."""
        e2 = (out.xy - batch.fut_xy) ** 2
        m = batch.fut_mask
        loss = masked_mean(self.cfg.loss_weight_lon * e2[..., 0] + self.cfg.loss_weight_lat * e2[..., 1], m)
        return loss, {"mse": float(masked_mean(e2.detach().sum(-1), m)), "weighted_mse": float(loss.detach())}


def build(cfg: TwoChannelConfig) -> TwoChannel:
    if cfg.arch != ARCH:
        raise ValueError(f"two_channel.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return TwoChannel(cfg)
