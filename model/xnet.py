"""X-TRACK / X-TRAJ network (Chugh, Neumeier, Dorn: "X-TRACK: Physics-Aware xLSTM for Realistic Vehicle
Trajectory Prediction") and its encoder/decoder ablations.

Data flow (B scenarios, S = 9 slots, T_h history steps, T_f future steps):

    per-slot features (B, S, T_h, F)  --Linear(F, 32) + LeakyReLU(0.1)-->  (B*S, T_h, 32)
    encoder sLSTM | LSTM (hidden 64, weights shared across slots, all B*S sequences in one batch)
        -> last hidden state per slot (B, S, 64)
    StarGAT (2 x GATConv, 4 heads concat, target + its valid neighbours) -> interaction (B, 64)
    decoder LSTM | sLSTM (hidden 128) over T_f steps, input [target encoding ; interaction] repeated
    Linear(128, 2)
        X-TRACK (kinematic=True):  (a_lon m/s^2, yaw rate rad/s) -> KinematicLayer -> xy (B, T_f, 2)
        X-TRAJ  (kinematic=False): positions in the local frame, m, read as the per-step displacement (the
                                   paper: the position itself), xy_k = init xy + sum_{j<=k} out_j, which
                                   fits far faster.

Input features (``features``), all normalised with the base-class buffers fitted on the train split:
    "traj":    [x, y, v, a_lon] per slot (X-TRAJ, the paper's)           -> norm_traj
    "kin":     [a_lon, yaw rate] per slot (X-TRACK, the paper's)          -> norm_kin
    "kin+rel": kin plus the slot's position relative to the target at the same step, divided by the traj
               std of x / y (gives the GAT where the neighbour is; ablation ``x-track-rel``).
History samples without data (``hist_mask`` False) are zeroed after normalisation; invalid slots take no
part in the interaction (see ``model.interaction``).

Two departures from the paper's text, both measured on 64 synthetic constant-acceleration / constant-turn
windows (``synthetic_batch(64, seed=5)``, Adam lr 3e-3, seed 0, 1 CPU thread), loss relative to step 0
after 50 / 150 / 300 steps:
* no LeakyReLU after the output layer (the paper has one):
    X-TRACK  without 0.0060 / 0.0012 / 0.0004    with 0.1256 / 0.0017 / 0.0003
    X-TRAJ (delta) without 0.0063 / 0.0006 / 0.0003    with 0.0065 / 0.0007 / 0.0004
  it never helps and slows X-TRACK's start (it scales negative accelerations and right turns by 0.1 before
  the kinematic layer);
* X-TRAJ's output is the per-step displacement: read as the position itself (up to ~150 m) the same run
  only got to 0.17 after 300 steps.
No preset used either variant, so neither is an option any more (``model.registry.RETIRED_FIELDS``: a saved
config that carries the old flags at these values still loads).

Loss: L = beta_x MSE(x) + beta_y MSE(y) + alpha_dyn (MSE(a_lon) + MSE(yaw rate)), the dynamics term against
``fut_kin`` on the (bounded) predicted controls; alpha_dyn = 0.1 for X-TRACK, 0 for X-TRAJ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import ModelOutput, TrajectoryModel, lstm_repeated, run_rnn
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import DT_S, GRID_CELLS, N_SLOTS, T_FUT, T_HIST
from xtrack.model.interaction import StarGAT
from xtrack.model.kinematic import KinematicLayer, rollout
from xtrack.model.masking import masked_mean
from xtrack.model.modes import ModeConfig, ModeHead
from xtrack.model.slstm import FORGET_GATES, SLSTM

RNN_KINDS = ("slstm", "lstm")
FEATURES = {"traj": 4, "kin": 2, "kin+rel": 4}


@dataclass(frozen=True)
class XNetConfig(ModeConfig):
    """Every hyper-parameter of X-TRACK / X-TRAJ. Round-trips through ``dataclasses.asdict`` / ``XNetConfig(**d)``.

    encoder / decoder: "slstm" | "lstm".  kinematic: X-TRACK (controls + kinematic layer) vs X-TRAJ (xy).
    features: "traj" | "kin" | "kin+rel" (see module docstring).  Sizes: embedding, encoder hidden, decoder
    hidden, GAT heads and channels per head (concatenated: heads * channels), interaction feature size.
    slstm_heads / forget_gate: sLSTM block-diagonal heads and forget-gate kind ("sigmoid" | "exp").
    beta_x, beta_y, alpha_dyn: loss weights.  negative_slope: of the LeakyReLUs (embedding, GAT).
    modes / mode_kind and the multi-modal objective's fields (inherited, ``model.modes.ModeConfig``): 1 =
    single-mode (the paper); K > 1 = K modes of kind "free" | "maneuver" (X-TRACK only: every mode goes
    through the kinematic layer).
    """

    arch: str = "xnet"
    encoder: str = "slstm"
    decoder: str = "lstm"
    kinematic: bool = True
    features: str = "kin"
    embed_size: int = 32
    encoder_size: int = 64
    decoder_size: int = 128
    gat_heads: int = 4
    gat_channels: int = 16
    interaction_size: int = 64
    slstm_heads: int = 4
    forget_gate: str = "sigmoid"
    beta_x: float = 20.0
    beta_y: float = 0.5
    alpha_dyn: float = 0.1
    negative_slope: float = 0.1

    CHOICES = {"encoder": RNN_KINDS, "decoder": RNN_KINDS, "features": tuple(FEATURES),
               "forget_gate": FORGET_GATES}

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.modes > 1 and not self.kinematic:
            raise ValueError("modes > 1 needs kinematic=True (every mode goes through the kinematic layer)")


_X_TRACK = XNetConfig()
PRESETS: dict[str, XNetConfig] = {
    "x-track": _X_TRACK,
    "x-traj": replace(_X_TRACK, kinematic=False, features="traj", alpha_dyn=0.0),
    # The paper's encoder/decoder ablations of X-TRACK (name: x-track-<encoder>-<decoder>; its sLSTM-LSTM
    # cell is x-track itself, ``registry.ALIASES``).
    "x-track-lstm-lstm": replace(_X_TRACK, encoder="lstm", decoder="lstm"),
    "x-track-lstm-slstm": replace(_X_TRACK, encoder="lstm", decoder="slstm"),
    "x-track-slstm-slstm": replace(_X_TRACK, encoder="slstm", decoder="slstm"),
    "x-track-rel": replace(_X_TRACK, features="kin+rel"),
    # multi-modal X-TRACK (model.modes, not in the paper): 6 free / 6 maneuver-conditioned modes
    "x-track-mm": replace(_X_TRACK, modes=6),
    "x-track-man": replace(_X_TRACK, modes=6, mode_kind="maneuver"),
}


class _LSTM(nn.Module):
    """nn.LSTM with the SLSTM call signature: forward(x (B, T|1, F), steps) -> (h_seq (B, T, H), h_last (B, H))."""

    def __init__(self, input_size: int, hidden_size: int):
        super().__init__()
        self.rnn = nn.LSTM(input_size, hidden_size, batch_first=True)

    def forward(self, x: torch.Tensor, steps: int | None = None, sequence: bool = True):
        if steps is not None:  # the decoder's repeated context (its projection once, in no-grad batches)
            h_seq = lstm_repeated(self.rnn, x[:, 0], steps)
            return h_seq, h_seq[:, -1]
        h_seq, (h_n, _) = run_rnn(self.rnn, x)
        return h_seq, h_n[0]


def _rnn(kind: str, input_size: int, hidden_size: int, cfg: XNetConfig) -> nn.Module:
    if kind == "slstm":
        return SLSTM(input_size, hidden_size, num_heads=cfg.slstm_heads, forget_gate=cfg.forget_gate)
    return _LSTM(input_size, hidden_size)


class XNet(TrajectoryModel):
    """X-TRACK / X-TRAJ. forward(batch) -> ModelOutput(xy (B, T_f, 2), controls (B, T_f, 2) | None,
    attention [2 x (B, S, gat_heads)], extra {"states": (B, T_f, 2) speed/heading} for X-TRACK)."""

    def __init__(self, cfg: XNetConfig):
        super().__init__()
        self.cfg = cfg
        self.embed = nn.Linear(FEATURES[cfg.features], cfg.embed_size)
        self.encoder = _rnn(cfg.encoder, cfg.embed_size, cfg.encoder_size, cfg)
        self.interaction = StarGAT(cfg.encoder_size, cfg.gat_channels, cfg.gat_heads, cfg.interaction_size,
                                   cfg.negative_slope)
        ctx_size = cfg.encoder_size + cfg.interaction_size
        self.mode_head = ModeHead(ctx_size, cfg.decoder_size, cfg) if cfg.modes > 1 else None
        self.decoder = _rnn(cfg.decoder, ctx_size, cfg.decoder_size, cfg)
        self.head = nn.Linear(cfg.decoder_size, 2 * cfg.modes)  # 2 outputs per mode
        self.kinematic = KinematicLayer() if cfg.kinematic else None
        # X-TRAJ: the head's output is a standardised per-step displacement (target normalisation
        # fitted on the train split), so an untrained net starts at the data's mean motion instead of
        # standing still; without it, highway speeds (6 m per 0.2 s step) take many epochs to reach.
        self.register_buffer("delta_mean", torch.zeros(2))
        self.register_buffer("delta_std", torch.ones(2))

    @torch.no_grad()
    def fit_normalization(self, batch: WindowBatch) -> None:
        super().fit_normalization(batch)
        if batch.batch_size > 1:
            prev = torch.cat((batch.init_state[:, None, :2], batch.fut_xy[:, :-1]), 1)
            d = (batch.fut_xy - prev).reshape(-1, 2)  # (B * T_f, 2) per-step displacement, m
            if batch.fut_mask is not None:  # a step counts when it and the one before it exist
                m = batch.fut_mask
                d = d[(m & torch.cat((torch.ones_like(m[:, :1]), m[:, :-1]), 1)).reshape(-1)]
            self.delta_mean.copy_(d.mean(0))
            self.delta_std.copy_(d.std(0).clamp_min(1e-3))

    def features(self, batch: WindowBatch) -> torch.Tensor:
        """(B, S, T_h, F) normalised inputs, zero where ``hist_mask`` is False."""
        f = self.cfg.features
        if f == "traj":
            x = self.norm_traj(batch.hist_traj)
        else:
            x = self.norm_kin(batch.hist_kin)
            if f == "kin+rel":
                pos = batch.hist_traj[..., :2]
                rel = (pos - pos[:, :1]) / self.traj_std[:2]
                x = torch.cat((x, rel), -1)
        return x * batch.hist_mask[..., None]

    def forward(self, batch: WindowBatch) -> ModelOutput:
        cfg = self.cfg
        B, S, T_h, _ = batch.hist_traj.shape
        T_f = batch.fut_xy.shape[1]
        # Encode only the valid slots (the target always is): invalid ones take no part in the interaction,
        # so their encoding is never read; they stay 0.
        rows = batch.slot_valid.reshape(B * S).nonzero().squeeze(1)  # (N_valid,)
        feats = self.features(batch).reshape(B * S, T_h, -1).index_select(0, rows)
        x = F.leaky_relu(self.embed(feats), cfg.negative_slope)  # (N_valid, T_h, E)
        _, enc_rows = self.encoder(x, sequence=False)  # (N_valid, H_enc)
        enc = enc_rows.new_zeros(B * S, enc_rows.shape[1]).index_copy(0, rows, enc_rows).view(B, S, -1)
        inter, att = self.interaction(enc, batch.slot_valid)  # (B, H_int)
        ctx = torch.cat((enc[:, 0], inter), -1)[:, None]  # (B, 1, H_enc + H_int)
        if self.mode_head is not None:
            return self.mode_head(ctx[:, 0], batch, lambda c: self._decode(c[:, None], T_f), self.kinematic, att)
        _, out = self._decode(ctx, T_f)  # (B, T_f, 2)
        if self.kinematic is not None:
            xy, states, controls = self.kinematic(out, batch.init_state, batch.dt_s)
            return ModelOutput(xy=xy, controls=controls, attention=att, extra={"states": states})
        xy = batch.init_state[:, None, :2] + torch.cumsum(out * self.delta_std + self.delta_mean, 1)
        return ModelOutput(xy=xy, attention=att)

    def _decode(self, ctx: torch.Tensor, t_fut: int) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx (B, 1, C) -> (decoder states (B, T_f, H_dec), head output (B, T_f, 2 * modes))."""
        dec, _ = self.decoder(ctx, steps=t_fut)
        return dec, self.head(dec)

    def window_loss(self, xy: torch.Tensor, controls: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
        """The single-mode loss of every window and mode: xy / controls (B, K, T_f, 2) -> (B, K)."""
        cfg = self.cfg
        m = batch.fut_mask
        err = masked_mean((xy - batch.fut_xy[:, None]).square(), m, -2, step_dim=2)  # (B, K, 2) MSE of x, y
        total = cfg.beta_x * err[..., 0] + cfg.beta_y * err[..., 1]
        if cfg.alpha_dyn:
            total = total + cfg.alpha_dyn * masked_mean((controls - batch.fut_kin[:, None]).square(), m, -2,
                                                        step_dim=2).sum(-1)
        return total

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        if out.modes is not None:
            return self.mode_head.loss(out, batch, lambda xy, c: self.window_loss(xy, c, batch))
        err = masked_mean((out.xy - batch.fut_xy).square(), batch.fut_mask, (0, 1))  # (2,) MSE of x, y
        e = err.detach()
        total = cfg.beta_x * err[0] + cfg.beta_y * err[1]
        parts = {"mse_x": float(e[0]), "mse_y": float(e[1])}
        if out.controls is not None and cfg.alpha_dyn:
            dyn = masked_mean((out.controls - batch.fut_kin).square(), batch.fut_mask, (0, 1))
            total = total + cfg.alpha_dyn * dyn.sum()
            parts.update(mse_a_lon=float(dyn[0].detach()), mse_yaw_rate=float(dyn[1].detach()))
        parts["loss"] = float(total.detach())
        return total, parts


def build(cfg: XNetConfig) -> XNet:
    return XNet(cfg)


def synthetic_batch(batch_size: int, t_hist: int = T_HIST, t_fut: int = T_FUT, dt: float = DT_S, seed: int = 0,
                    p_valid: float = 0.7) -> WindowBatch:
    """Physically plausible synthetic windows (for tests and benchmarks; no files involved).

    Every vehicle drives with its own constant acceleration (U(-1, 1) m/s^2) and constant yaw rate
    (U(-0.03, 0.03) rad/s) plus small per-step control noise, integrated with the kinematic layer's own
    rollout, starting at 15..30 m/s. Neighbours start in their slot's lane (+-3.7 m lateral) ahead/alongside/
    behind the target. Local frame: origin at the target's first history sample, heading 0 there.
    """
    g = torch.Generator().manual_seed(seed)
    B, S, T = batch_size, N_SLOTS, t_hist + t_fut
    N = B * S

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    # slot order: target, preceding, following, left prec/along/foll, right prec/along/foll
    lane = torch.tensor([0, 0, 0, -1, -1, -1, 1, 1, 1], dtype=torch.float32) * 3.7
    lon_sign = torch.tensor([0, 1, -1, 1, 0, -1, 1, 0, -1], dtype=torch.float32)
    x0 = (lon_sign * u(12.0, 40.0, B, S)).reshape(N)
    x0 = x0 + (lon_sign == 0).float().repeat(B) * u(-2.0, 2.0, N) * (torch.arange(N) % S != 0)
    y0 = lane.repeat(B) + u(-0.3, 0.3, N) * (torch.arange(N) % S != 0)
    v0 = u(15.0, 30.0, N)
    psi0 = u(-0.02, 0.02, N) * (torch.arange(N) % S != 0)
    acc = u(-1.0, 1.0, N, 1) + 0.05 * torch.randn(N, T, generator=g)
    yaw = u(-0.03, 0.03, N, 1) + 0.002 * torch.randn(N, T, generator=g)
    controls = torch.stack((acc, yaw), -1)  # (N, T, 2): control over step k -> k+1
    start = torch.stack((x0, y0, v0, psi0), -1)
    xy, st = rollout(controls[:, : T - 1], start, dt)  # states at samples 1..T-1
    xy = torch.cat((start[:, None, :2], xy), 1).view(B, S, T, 2)
    st = torch.cat((start[:, None, 2:], st), 1).view(B, S, T, 2)
    controls = controls.view(B, S, T, 2)
    # Sample k's a_lon / yaw rate: the control applied from k-1 to k (what a differentiating derive sees).
    kin = torch.cat((controls[:, :, :1], controls[:, :, :-1]), 2)

    valid = torch.rand(B, S, generator=g) < p_valid
    valid[:, 0] = True
    h = slice(0, t_hist)
    f = slice(t_hist, T)
    hist_traj = torch.cat((xy[:, :, h], st[:, :, h, :1], kin[:, :, h, :1]), -1) * valid[:, :, None, None]
    hist_kin = kin[:, :, h] * valid[:, :, None, None]
    grid = torch.randint(0, GRID_CELLS, (B, S), generator=g).masked_fill(~valid, -1)
    return WindowBatch(
        hist_traj=hist_traj.contiguous(),
        hist_kin=hist_kin.contiguous(),
        hist_mask=valid[:, :, None].expand(B, S, t_hist).contiguous(),
        slot_valid=valid,
        slot_ghost=torch.zeros(B, S, dtype=torch.bool),
        grid_cell=grid,
        fut_xy=xy[:, 0, f].contiguous(),
        fut_kin=controls[:, 0, t_hist - 1 : T - 1].contiguous(),
        fut_state=st[:, 0, f].contiguous(),
        init_state=torch.cat((xy[:, 0, t_hist - 1], st[:, 0, t_hist - 1]), -1).contiguous(),
        maneuver=torch.zeros(B, dtype=torch.int64),
        dt_s=dt,
    ).validate()
