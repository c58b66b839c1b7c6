"""X-TRACK-ctx: the context-aware X-TRACK this project recommends (preset ``x-track-ctx``).

Same skeleton as the paper's X-TRACK (a recurrent encoder per vehicle, attention of the target over its
neighbours, an LSTM decoder, the kinematic layer), but every vehicle is described by its geometry and
motion relative to the target, missing neighbours are masked out (never cloned) and the controls are a
residual on constant velocity.

Shapes: B windows, S = 9 slots (0 = target), T_h history steps, T_f future steps, F input features,
H encoder width, K attention heads.

Per slot and history step, in the window's local frame (x along the road, y to the right of travel),
each feature divided by a fixed scale (``CtxConfig.feature_scales``, by default the divisors below; fixed,
not fitted, so a model pretrained on one data set reads another one's inputs on the same scale):

    0  x - x_target(t0)            longitudinal position relative to the target at t0       / 25 m
    1  y - y_target(t0)            lateral position relative to the target at t0             / 4 m
    2  x - x_target(t)             longitudinal gap to the target at the same step          / 25 m
    3  y - y_target(t)             lateral offset to the target at the same step            / 4 m
    4  vx, 5 vy                    velocity (speed * (cos, sin) heading)                     / 10, 1 m/s
    6  vx - vx_target(t)           closing speed along the road                              / 5 m/s
    7  vy - vy_target(t)           lateral relative speed                                    / 1 m/s
    8  a_lon                                                                                 / 2 m/s^2
    9  yaw rate                                                                              / 0.1 rad/s
    10 lane offset                 from the lane centre line, + right (0 where unknown)      / 1 m
    11 lane offset known           0 / 1
    12 length, 13 width            of the slot's vehicle                                     / 5, 2 m
    14 sample valid                0 / 1

Invalid samples (``hist_mask`` False) are zero. The slot's role (preceding, left alongside, ...) is a
learned embedding added to the projected input, so the encoder knows whose history it reads.

Interaction: ``interaction_layers`` layers of multi-head attention of the target (query) over the slots
that hold a real vehicle (keys / values; the target itself is always one, like a GAT self loop, so the
softmax is defined when no neighbour exists). Ghost and absent slots are masked out: they get exactly zero
attention. Each key / value also sees the edge geometry at t0 (features 2, 3, 6, 7 of that slot), the
``GATConv(edge_dim=...)`` idea. ``interaction="gat"`` (preset ``x-track-ctx-gat``) uses torch-geometric's
``GATConv(edge_dim=4)`` instead, two layers over the star graph of the real vehicles (the paper's GAT with
the edge geometry); ``interaction="none"`` drops the interaction (an ablation).

Decoder: an LSTM fed the context [target encoding; interaction] at every future step, a linear head to
(a_lon, yaw rate) in units of ``control_scales`` (1 m/s^2, 0.05 rad/s: the two channels are ~20x apart).
The head starts at zero weights and bias, so an untrained model outputs zero controls: exactly constant
velocity from the observed state at t0 (residual controls). The kinematic layer bounds them to the
physical limits and rolls them out (in float64, so the CV start holds to float32 rounding).

Loss: mean Euclidean distance over the horizon (the ADE the model is scored on; smooth at 0) plus
``fde_weight`` times the final-step distance, plus ``alpha_dyn`` times the MSE of the controls against
the observed future a_lon / yaw rate (in control-scale units).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelOutput, TrajectoryModel, lstm_repeated, run_rnn
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import N_SLOTS
from xtrack.model.kinematic import KinematicLayer
from xtrack.model.masking import last_step, masked_mean
from xtrack.model.modes import ModeConfig, ModeHead
from xtrack.model.recipe import TrainRecipe
from xtrack.model.slstm import SLSTM

ARCH = "x-track-ctx"
N_FEATURES = 15
EDGE_FEATURES = (2, 3, 6, 7)
INTERACTIONS = ("attention", "gat", "none")
ENCODERS = ("lstm", "slstm")


@dataclass(frozen=True)
class CtxConfig(ModeConfig):
    """Every hyper-parameter of X-TRACK-ctx. encoder: "lstm" | "slstm" (slstm_heads: its block-diagonal
    heads); embed / encoder / decoder sizes; heads: attention heads; interaction_layers: stacked target-query
    attention layers; dropout on the context; control_scales: (a_lon m/s^2, yaw rate rad/s) per unit of head
    output; fde_weight, alpha_dyn: loss weights (module docstring); smooth_m: the distance loss is
    sqrt(d^2 + smooth^2) - smooth. feature_scales: the fixed divisors of the 15 input features (module
    docstring). modes / mode_kind and the multi-modal objective's fields (inherited,
    ``model.modes.ModeConfig``): 1 = single-mode; K > 1 = K modes of kind "free" | "maneuver"."""

    arch: str = ARCH
    encoder: str = "lstm"
    slstm_heads: int = 4
    embed_size: int = 64
    encoder_size: int = 64
    decoder_size: int = 128
    heads: int = 4
    interaction: str = "attention"
    interaction_layers: int = 2
    dropout: float = 0.1
    control_scales: tuple[float, float] = (1.0, 0.05)
    fde_weight: float = 0.5
    alpha_dyn: float = 0.0
    smooth_m: float = 0.1
    feature_scales: tuple[float, ...] = (25.0, 4.0, 25.0, 4.0, 10.0, 1.0, 5.0, 1.0, 2.0, 0.1, 1.0, 1.0, 5.0, 2.0,
                                         1.0)

    CHOICES = {"encoder": ENCODERS, "interaction": INTERACTIONS}

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoder_size % self.heads:
            raise ValueError(f"encoder_size {self.encoder_size} not divisible by heads {self.heads}")
        if len(self.feature_scales) != N_FEATURES:
            raise ValueError(f"feature_scales: {len(self.feature_scales)} values for {N_FEATURES} features")


_CTX = CtxConfig()
PRESETS: dict[str, CtxConfig] = {
    "x-track-ctx": _CTX,
    "x-track-ctx-noint": replace(_CTX, interaction="none"),  # ablation: no neighbour interaction
    "x-track-ctx-slstm": replace(_CTX, encoder="slstm"),  # ablation: the paper's sLSTM encoder
    "x-track-ctx-gat": replace(_CTX, interaction="gat"),  # PyG GATConv with edge features instead
    # multi-modal (model.modes): 6 free modes; 6 maneuver-conditioned modes (keep/left/right x hold/brake)
    "x-track-ctx-mm": replace(_CTX, modes=6),
    "x-track-ctx-man": replace(_CTX, modes=6, mode_kind="maneuver"),
}
# min_epoch_steps = 50 (40 epochs >= 2,000 steps; the simulated train split, 4,341 windows, is 68 steps per
# pass and unaffected): chosen on the simulated validation split with a 313-window train subsample (the
# size of US-101's map-22 fold) from 200 / 800 / 2,000 total steps (one pass per epoch with 40 / 160 / 400
# epochs), validation ADE 1.19 / 1.08 / 1.02 m, FDE 3.14 / 2.97 / 2.83 m: a small split underfits on 200 steps.
# This recipe on that subsample (11 passes per epoch, 2,160 steps): 1.09 / 3.03 m (one seed each)
_RECIPE = TrainRecipe(epochs=40, batch_size=64, lr=2e-3, optimizer="adamw", weight_decay=1e-4, grad_clip=1.0,
                      schedule="cosine", warmup_frac=0.05, min_lr_ratio=0.02, patience=12, min_val_windows=100,
                      min_epoch_steps=50)
RECIPES: dict[str, TrainRecipe] = dict.fromkeys(PRESETS, _RECIPE)
# The recommended preset starts from the shipped simulation-trained weights (its own architecture; the
# other presets have none). Chosen on US-101 *validation* folds (each fold's model scored on its validation
# fold, 273 windows, every run trained all 40 epochs so that no training decision saw the scored windows;
# seeds 0, 1; `xtrack crossval --val-report --min-val-windows 100000`): from these weights ADE 1.816 / FDE
# 4.833 m vs 2.167 / 5.587 m from a random start (paired difference -0.351 [-0.495, -0.219] / -0.754
# [-1.161, -0.365] m). From a random start the validation error rose after epoch ~5 on small real splits
# (fold 4: FDE 4.67 m at epoch 4, 6.24 m at epoch 40); from these weights it stayed within 4.67-5.44 m.
# On the simulated highway's validation split (654 windows, seed 0): 0.534 / 1.368 m vs 0.616 / 1.613 m.
RECIPES["x-track-ctx"] = replace(_RECIPE, init="pretrained")
# The multi-modal presets start from the same weights: the shipped single-mode network's encoder,
# interaction and decoder, with their own (new) mode heads (``pipeline.finetune.shared_init``).
RECIPES["x-track-ctx-mm"] = RECIPES["x-track-ctx-man"] = RECIPES["x-track-ctx"]


def context_features(batch: WindowBatch, scales: tuple[float, ...] = CtxConfig.feature_scales) -> torch.Tensor:
    """(B, S, T_h, 15) input features (module docstring) divided by ``scales`` (15,), zero where
    ``hist_mask`` is False."""
    traj = batch.hist_traj  # (B, S, T_h, 4): x, y, v, a_lon
    m = batch.hist_mask[..., None].to(traj.dtype)  # (B, S, T_h, 1)
    xy = traj[..., :2]
    vxy = torch.view_as_real(torch.polar(traj[..., 2], batch.hist_heading))  # v (cos h, sin h)
    known = batch.hist_lane_known[..., None].to(traj.dtype)
    # feature pairs computed together (one op per pair: a batch-1 forward pays per op, not per element)
    feats = torch.cat([
        xy - batch.init_state[:, None, None, :2], xy - xy[:, :1], vxy, vxy - vxy[:, :1], traj[..., 3:],
        batch.hist_kin[..., 1:], batch.hist_lane_offset[..., None] * known, known,
        batch.slot_size[:, :, None, :].expand(-1, -1, traj.shape[2], -1), m,
    ], -1)
    return feats / feats.new_tensor(scales) * m


class _TargetAttention(nn.Module):
    """One layer: the target's state attends over the slots (keys/values = slot encodings + edge geometry).

    forward(q (B, H), kv (B, S, H), edge (B, S, E), keep (B, S) bool) -> (q' (B, H), alpha (B, S, K))."""

    def __init__(self, size: int, heads: int, edge_dim: int, dropout: float):
        super().__init__()
        self.heads, self.dk = heads, size // heads
        self.q = nn.Linear(size, size)
        self.k = nn.Linear(size, size)
        self.v = nn.Linear(size, size)
        self.edge_k = nn.Linear(edge_dim, size, bias=False)
        self.edge_v = nn.Linear(edge_dim, size, bias=False)
        self.out = nn.Linear(size, size)
        self.norm = nn.LayerNorm(size)
        self.ff = nn.Sequential(nn.Linear(size, 2 * size), nn.GELU(), nn.Linear(2 * size, size))
        self.norm2 = nn.LayerNorm(size)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, edge: torch.Tensor, keep: torch.Tensor):
        B, S, Hs = kv.shape
        K, dk = self.heads, self.dk
        qh = self.q(q).view(B, K, dk)
        # keys and values, each = slot encoding + edge geometry, in one matmul over [kv ; edge]
        w = torch.cat((torch.cat((self.k.weight, self.edge_k.weight), 1),
                       torch.cat((self.v.weight, self.edge_v.weight), 1)))  # (2 Hs, Hs + E)
        kvh = F.linear(torch.cat((kv, edge), -1), w, torch.cat((self.k.bias, self.v.bias))).view(B, S, 2, K, dk)
        kh, vh = kvh.unbind(2)
        logits = (kh * qh[:, None]).sum(-1) / dk**0.5  # (B, S, K)
        logits = logits.masked_fill(~keep[:, :, None], float("-inf"))
        alpha = torch.softmax(logits, dim=1)  # over slots; slot 0 is always kept
        att = (alpha[..., None] * vh).sum(1).reshape(B, Hs)
        q = self.norm(q + self.drop(self.out(att)))
        q = self.norm2(q + self.drop(self.ff(q)))
        return q, alpha


class _StarGATEdges(nn.Module):
    """Two ``GATConv(edge_dim=...)`` layers over one star graph per window: edges from every kept slot
    (slot 0 = the target's self loop) into the target, with the slot's edge geometry as edge features.

    forward(h (B, S, H), edge (B, S, E), keep (B, S)) -> (target feature (B, H), [alpha (B, S, K)] x 2)."""

    def __init__(self, size: int, heads: int, edge_dim: int):
        super().__init__()
        from torch_geometric.nn import GATConv

        self.heads = heads
        self.conv1 = GATConv(size, size // heads, heads=heads, edge_dim=edge_dim, add_self_loops=False)
        self.conv2 = GATConv(size, size // heads, heads=heads, edge_dim=edge_dim, add_self_loops=False)
        self.norm = nn.LayerNorm(size)

    def forward(self, h: torch.Tensor, edge: torch.Tensor, keep: torch.Tensor):
        B, S, Hs = h.shape
        node = torch.arange(B * S, device=h.device).view(B, S)
        src = node[keep]  # (E,) kept slots, slot 0 included, in (b, s) order
        dst = node[:, :1].expand(B, S)[keep]
        ei = torch.stack((src, dst))
        ea = edge[keep]
        x = h.reshape(B * S, Hs)
        att = []
        for conv in (self.conv1, self.conv2):
            y, (_, a) = conv(x, ei, edge_attr=ea, return_attention_weights=True)
            full = a.new_zeros(B, S, self.heads)
            full[keep] = a
            att.append(full)
            # only the targets receive messages; neighbours keep their encodings for layer 2
            x = x.clone()
            x[node[:, 0]] = F.gelu(y[node[:, 0]]) + x[node[:, 0]]
        return self.norm(x[node[:, 0]]), att


class XTrackCtx(TrajectoryModel):
    """forward(batch) -> ModelOutput(xy (B, T_f, 2) m, controls (B, T_f, 2) bounded (a_lon m/s^2, yaw rate
    rad/s), attention [interaction_layers x (B, S, heads)], extra {"states": (B, T_f, 2) speed m/s,
    heading rad})."""

    def __init__(self, cfg: CtxConfig):
        super().__init__()
        self.cfg = cfg
        E, H = cfg.embed_size, cfg.encoder_size
        self.inp = nn.Linear(N_FEATURES, E)
        self.role = nn.Embedding(N_SLOTS, E)
        if cfg.encoder == "lstm":
            # time-major (T_h, N, E): batch_first would make nn.LSTM transpose its input and output again
            self.encoder = nn.LSTM(E, H)
        else:
            self.encoder = SLSTM(E, H, num_heads=cfg.slstm_heads)
        n_layers = cfg.interaction_layers if cfg.interaction == "attention" else 0
        self.interaction = nn.ModuleList(
            _TargetAttention(H, cfg.heads, len(EDGE_FEATURES), cfg.dropout) for _ in range(n_layers))
        self.gat = _StarGATEdges(H, cfg.heads, len(EDGE_FEATURES)) if cfg.interaction == "gat" else None
        self.drop = nn.Dropout(cfg.dropout)
        ctx = H + (H if n_layers or self.gat is not None else 0)
        self.mode_head = ModeHead(ctx, cfg.decoder_size, cfg) if cfg.modes > 1 else None
        self.decoder = nn.LSTM(ctx, cfg.decoder_size, batch_first=True)
        self.head = nn.Linear(cfg.decoder_size, 2 * cfg.modes)  # (a_lon, yaw rate) per mode
        nn.init.zeros_(self.head.weight)  # residual controls: untrained = zero controls = constant velocity
        nn.init.zeros_(self.head.bias)
        if self.mode_head is not None:
            self.mode_head.init_control_head(self.head)
        self.register_buffer("control_scale", torch.tensor(cfg.control_scales, dtype=torch.float32))
        self.kinematic = KinematicLayer(float64=True)

    def encode(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """(slot encodings (B, S, H), features (B, S, T_h, F)); slots without data encode to 0."""
        B, S, T_h = batch.hist_mask.shape
        feats = context_features(batch, self.cfg.feature_scales)
        present = batch.hist_mask.any(-1)  # (B, S)
        rows = present.reshape(B * S).nonzero().squeeze(1)
        # time-major from the narrow features on (N_FEATURES columns are cheap to transpose); the slot's
        # role embedding joins the projection's bias, so the (T_h, N, E) input is written once before GELU
        xt = feats.reshape(B * S, T_h, feats.shape[-1]).index_select(0, rows).transpose(0, 1)  # (T_h, N, F)
        bias = (self.inp.bias + self.role.weight.index_select(0, rows % S))[None]  # (1, N, E)
        x = F.gelu(torch.baddbmm(bias, xt, self.inp.weight.t().expand(T_h, -1, -1)))  # (T_h, N, E)
        if isinstance(self.encoder, nn.LSTM):
            _, (h, _) = run_rnn(self.encoder, x)
            h = h[0]
        else:
            _, h = self.encoder(x.transpose(0, 1), sequence=False)
        enc = h.new_zeros(B * S, h.shape[1]).index_copy(0, rows, h).view(B, S, -1)
        return enc, feats

    def forward(self, batch: WindowBatch) -> ModelOutput:
        enc, feats = self.encode(batch)
        T_f = batch.t_fut
        # real vehicles only: ghosts are copies of the target (the paper's padding), not neighbours
        keep = batch.slot_valid & ~batch.slot_ghost & batch.hist_mask.any(-1)
        keep[:, 0] = True
        att = []
        q = enc[:, 0]
        edge = feats[:, :, -1, list(EDGE_FEATURES)]  # (B, S, 4) geometry at t0
        if len(self.interaction):
            for layer in self.interaction:
                q, a = layer(q, enc, edge, keep)
                att.append(a)
            ctx = torch.cat((enc[:, 0], q), -1)
        elif self.gat is not None:
            q, att = self.gat(enc, edge, keep)
            ctx = torch.cat((enc[:, 0], q), -1)
        else:
            ctx = enc[:, 0]
        ctx = self.drop(ctx)
        if self.mode_head is not None:
            return self.mode_head(ctx, batch, lambda c: self._decode(c, T_f), self.kinematic, att or None)
        _, u = self._decode(ctx, T_f)  # (B, T_f, 2) raw controls, physical units
        xy, states, controls = self.kinematic(u, batch.init_state, batch.dt_s)
        return ModelOutput(xy=xy, controls=controls, attention=att or None, extra={"states": states})

    def _decode(self, ctx: torch.Tensor, t_fut: int) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx (B, C) -> (decoder states (B, T_f, D), raw controls (B, T_f, 2 * modes) in physical units)."""
        dec = lstm_repeated(self.decoder, ctx, t_fut)
        scale = self.control_scale if self.cfg.modes == 1 else self.control_scale.repeat(self.cfg.modes)
        return dec, self.head(dec) * scale

    def window_loss(self, xy: torch.Tensor, controls: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
        """The single-mode loss of every window and mode: xy / controls (B, K, T_f, 2) -> (B, K)."""
        cfg = self.cfg
        s = cfg.smooth_m
        m = batch.fut_mask
        d = torch.sqrt((xy - batch.fut_xy[:, None]).square().sum(-1) + s * s) - s  # (B, K, T_f)
        total = masked_mean(d, m, -1, step_dim=2) + cfg.fde_weight * last_step(d, m, step_dim=2)
        if cfg.alpha_dyn:
            total = total + cfg.alpha_dyn * masked_mean(
                ((controls - batch.fut_kin[:, None]) / self.control_scale).square(), m, (-1, -2), step_dim=2)
        return total

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        if out.modes is not None:
            return self.mode_head.loss(out, batch, lambda xy, c: self.window_loss(xy, c, batch))
        s = cfg.smooth_m
        m = batch.fut_mask
        d = torch.sqrt((out.xy - batch.fut_xy).square().sum(-1) + s * s) - s  # (B, T_f) m
        ade, fde = masked_mean(d, m), last_step(d, m).mean()
        total = ade + cfg.fde_weight * fde
        parts = {"ade": float(ade.detach()), "fde": float(fde.detach())}
        if cfg.alpha_dyn and out.controls is not None:
            dyn = masked_mean(((out.controls - batch.fut_kin) / self.control_scale).square(), m)
            total = total + cfg.alpha_dyn * dyn
            parts["dyn"] = float(dyn.detach())
        parts["loss"] = float(total.detach())
        return total, parts


def build(cfg: CtxConfig) -> XTrackCtx:
    if cfg.arch != ARCH:
        raise ValueError(f"xtrack_ctx.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return XTrackCtx(cfg)
