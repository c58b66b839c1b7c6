"""What the learned baselines (CS-LSTM, Two-Channel, MHA-LSTM) share: their inputs, their output
parameterisation, the repeated-context decoder and the social-grid encoding.

Shapes: B windows, K vehicles (slots or social-grid cells), T_h history steps, T_f future steps, F input
features. Positions are metres in the window's local frame (``model.batch``).

Inputs (``inputs``): every vehicle's history relative to the **target's position at t0**, as the reference
codes feed it (nachiket92/conv-social-pooling ``utils.py`` ``getHistory``: ``vehTrack - refPos``; the same
in Xiaoyu006/SATP-with-GNN ``stp_data_pre.py``):

    "xy"    [x - x_target(t0), y - y_target(t0)] / position_scale_m          (the references: x, y only)
    "xyva"  the same plus speed and a_lon, standardised with the model's fitted ``traj_mean`` / ``traj_std``
            (MHA-LSTM's "+f" variant adds such motion features)
    "xy-ft" [x - x_target(t0), y - y_target(t0)] in feet, unscaled: exactly the references' input

The references feed raw feet (hundreds at the far end of the grid); a fixed division (the config's
``position_scale_m``, by default 25 m along the road, 4 m across) keeps the first layer out of saturation
without fitting anything. Samples outside the mask are
zero.

Output (``output``): the references decode the future position relative to the target's t0 position with
a linear layer, from nothing: an untrained network predicts standing still, and with 20-2000 windows
(US-101's folds) it never trains long enough to reach highway displacements. Here the linear layer's
output ``raw`` (B, ..., T_f, 2) is read as a standardised mean velocity over [t0, t0 + t_k]:

    "displacement"  xy_k = p0 + t_k * (mean + std * raw_k)       (the references' quantity: displacement
                    from the current position; mean / std per axis of (fut_xy_k - p0) / t_k, fitted on the
                    train split, so an untrained model starts at the data's mean motion)
    "cv"            xy_k = p0 + t_k * v0 (cos h0, sin h0) + t_k * (mean + std * raw_k)   (a residual on
                    constant velocity from the observed state at t0; mean / std of the residual / t_k, so an
                    untrained model starts near constant velocity - not in the references)

with p0, v0, h0 = ``init_state``'s position, speed and heading and t_k = k * dt. Both are an affine map of
the references' linear output, so the model class is theirs; what changes is where training starts.
"feet" is the references' own reading, kept to check an implementation against its public code on the
same samples (presets ``*-ref``): xy_k = p0 + FT_M * raw_k, the displacement in feet straight from the
linear layer (sigmas in feet too), so an untrained model stands still.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from xtrack.model.base import ModelConfig, TrajectoryModel, run_rnn
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import FT_M, GRID_CELLS, GRID_COLS, GRID_ROWS

INPUTS = {"xy": 2, "xyva": 4, "xy-ft": 2}
OUTPUTS = ("displacement", "cv", "feet")


@dataclass(frozen=True)
class BaselineConfig(ModelConfig):
    """The fields every learned baseline's config shares (CS-LSTM, Two-Channel, MHA-LSTM, STDAN, WSiP inherit
    them; ``arch`` (``model.base.ModelConfig``) and any other default are redeclared there, a redeclared field
    keeps its place).

    inputs / output: see the module docstring. input_embedding / encoder_hidden: widths of the input
    embedding and of the recurrent history encoder. position_scale_m: metres per unit of relative position
    input (along the road, across it; not used by inputs "xy-ft", which are feet)."""

    inputs: str = "xy"
    output: str = "displacement"
    input_embedding: int = 32
    encoder_hidden: int = 64
    position_scale_m: tuple[float, float] = (25.0, 4.0)

    CHOICES = {"inputs": tuple(INPUTS), "output": OUTPUTS}


def step_times(batch: WindowBatch) -> torch.Tensor:
    """(T_f,) seconds after t0 of the future steps."""
    return batch.dt_s * torch.arange(1, batch.t_fut + 1, device=batch.fut_xy.device, dtype=batch.fut_xy.dtype)


def anchor(batch: WindowBatch, output: str) -> torch.Tensor:
    """(B, T_f, 2) the trajectory the output is relative to: p0 ("displacement") or constant velocity ("cv")."""
    p0 = batch.init_state[:, None, :2]
    if output in ("displacement", "feet"):
        return p0.expand(-1, batch.t_fut, -1)
    v, h = batch.init_state[:, 2], batch.init_state[:, 3]
    vel = torch.stack((v * torch.cos(h), v * torch.sin(h)), -1)  # (B, 2) m/s
    return p0 + step_times(batch)[None, :, None] * vel[:, None, :]


def repeat_decode(lstm: nn.LSTM, head: nn.Module, context: torch.Tensor, t_fut: int) -> torch.Tensor:
    """Decode as the reference codes do: the same context is the LSTM input at every step.

    context: (N, D) -> (N, t_fut, head.out_features).
    """
    h, _ = run_rnn(lstm, context[:, None, :].expand(-1, t_fut, -1))  # (N, T_f, H); batch_first LSTM
    return head(h)


class BaselineModel(TrajectoryModel):
    """Base of the baselines, built from a :class:`BaselineConfig`: relative inputs and the fitted output
    parameterisation (buffers ``out_mean`` / ``out_std`` (2,) m/s, saved in the state dict)."""

    def __init__(self, cfg: BaselineConfig) -> None:
        super().__init__()
        inputs, output = cfg.inputs, cfg.output  # (checked by the config)
        self.inputs, self.output = inputs, output
        scale = (FT_M, FT_M) if inputs == "xy-ft" else cfg.position_scale_m
        self.register_buffer("pos_scale", torch.tensor(scale), persistent=False)
        self.register_buffer("out_mean", torch.zeros(2))
        self.register_buffer("out_std", torch.ones(2))

    @property
    def n_inputs(self) -> int:
        return INPUTS[self.inputs]

    @torch.no_grad()
    def fit_normalization(self, batch: WindowBatch) -> None:
        super().fit_normalization(batch)
        if batch.batch_size > 1 and self.output != "feet":  # the references' output fits nothing
            r = (batch.fut_xy - anchor(batch, self.output)) / step_times(batch)[None, :, None]  # (B, T_f, 2)
            r = r.reshape(-1, 2) if batch.fut_mask is None else r[batch.fut_mask]  # existing steps only
            self.out_mean.copy_(r.mean(0))
            self.out_std.copy_(r.std(0).clamp_min(1e-3))

    def features(self, hist: torch.Tensor, mask: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
        """hist (B, K, T_h, 4) hist_traj-layout features, mask (B, K, T_h) -> (B, K, T_h, F) inputs."""
        rel = (hist[..., :2] - batch.init_state[:, None, None, :2]) / self.pos_scale
        if self.inputs == "xyva":
            rel = torch.cat((rel, self.norm_traj(hist)[..., 2:]), -1)
        return rel * mask[..., None].to(rel.dtype)

    def scale(self, batch: WindowBatch) -> torch.Tensor:
        """(T_f, 2) metres per unit of raw output at each step (t_k * std; FT_M for "feet")."""
        if self.output == "feet":
            return self.out_std.new_full((batch.t_fut, 2), FT_M)
        return step_times(batch)[:, None] * self.out_std

    def positions(self, raw: torch.Tensor, batch: WindowBatch) -> torch.Tensor:
        """raw (B, [M,] T_f, 2) linear output -> positions (B, [M,] T_f, 2) m (see the module docstring)."""
        base = anchor(batch, self.output)
        if self.output != "feet":
            base = base + step_times(batch)[None, :, None] * self.out_mean
        if raw.dim() == 4:
            base = base[:, None]
        return base + raw * self.scale(batch)


def encode_grid(encode: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, occupied: torch.Tensor,
                width: int) -> torch.Tensor:
    """Encode only the occupied social-grid cells and place them in the grid.

    encode: (N, T_h, F) -> (N, width); x: (B, G, T_h, F) inputs; occupied: (B, G) bool.
    Returns (B, G, width), zeros in empty cells (the reference's ``masked_scatter_`` into zeros).
    """
    B, G, T_h, F = x.shape
    rows = occupied.reshape(B * G).nonzero().squeeze(1)
    out = x.new_zeros(B * G, width)
    if rows.numel():
        out = out.index_copy(0, rows, encode(x.reshape(B * G, T_h, F).index_select(0, rows)))
    return out.view(B, G, width)


def grid_image(cells: torch.Tensor) -> torch.Tensor:
    """(B, G, C) per-cell features -> (B, C, 13, 3) image (rows along the road, columns left/own/right)."""
    B, G, C = cells.shape
    assert G == GRID_CELLS
    return cells.view(B, GRID_ROWS, GRID_COLS, C).permute(0, 3, 1, 2)
