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
  * longitudinal label "braking" when the mean future speed < ``constants.BRAKE_RATIO`` x the speed at t0 (the reference compares
    the mean speed over the next 5 s with that over the last 3 s; the ratio is the same);
  * training (``train.py``): Adam lr 1e-3, batch 128, gradient norm clipped at 10, 5 epochs of MSE on the
    means decoded with the true maneuver (``maskedMSE``), then 3 epochs of bivariate-Gaussian NLL + lateral
    + longitudinal cross-entropy, then the last weights are kept (``RECIPES["cs-lstm"]``: the same in
    optimiser steps);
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
anchored on constant velocity, the same recipe; ``cs-lstm-ref`` = the reference's own input and output
(relative positions in feet, unscaled; the displacement in feet straight from the linear layer, so an
untrained model stands still), the same recipe: the implementation checked against the public code on the
same ``.mat`` samples (docs/results.md), not a model to use. The recipe is the reference's in optimiser steps
(``RECIPES``): with its 8 epochs as passes, US-101's cross-validation folds (300-2300 training windows) got
24-150 steps, too few to learn highway displacements from standing still or from the mean motion
(docs/results.md has the figures of that recipe).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from xtrack.model.base import run_rnn
from xtrack.model.baseline_parts import encode_grid, grid_image
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import GRID_ROWS
from xtrack.model.maneuver_parts import (  # noqa: F401 (re-exported: CS-LSTM's definitions)
    LOG_2PI,
    N_LAT,
    N_LON,
    ManeuverConfig,
    ManeuverLSTMBaseline,
    bivariate_nll,
    lon_maneuver,
)
from xtrack.model.recipe import TrainRecipe

ARCH = "cs-lstm"


@dataclass(frozen=True)
class CSLSTMConfig(ManeuverConfig):
    """Layer sizes follow the reference code's defaults.

    inputs / output / input_embedding / encoder_hidden / position_scale_m, pretrain_epochs / pretrain_steps /
    brake_ratio (the reference's 5 epochs and braking ratio): see ``model.maneuver_parts.ManeuverConfig``.
    """

    arch: str = ARCH
    dyn_embedding: int = 32
    soc_conv_depth: int = 64
    conv_3x1_depth: int = 16
    decoder_hidden: int = 128


_REF = CSLSTMConfig()
PRESETS: dict[str, CSLSTMConfig] = {ARCH: _REF, "cs-lstm-cv": replace(_REF, output="cv"),
                                    "cs-lstm-ref": replace(_REF, inputs="xy-ft", output="feet")}
#: the reference ``train.py`` (Adam lr 1e-3, batch 128, clip 10, 5 MSE + 3 NLL epochs) with each epoch a
#: fixed number of optimiser steps (``TrainRecipe.epoch_steps``), so a small data set gets updates, not
#: passes. The reference's epochs are ~46,000 steps each on NGSIM's ~5.9 M training samples (~370,000 in
#: all, days on 2 CPU cores); 250 per epoch (2,000 updates, 5 x 250 of them MSE) is what every learned
#: baseline gets here (docs/results.md: the budgets and what they cost). patience = epochs: every epoch is
#: trained and the best on validation kept (the reference keeps the last).
_REF_RECIPE = TrainRecipe(epochs=8, batch_size=128, lr=1e-3, optimizer="adam", grad_clip=10.0,
                          schedule="constant", patience=8, epoch_steps=250)
RECIPES: dict[str, TrainRecipe] = dict.fromkeys(PRESETS, _REF_RECIPE)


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
class CSLSTM(ManeuverLSTMBaseline):
    """forward(batch) -> ModelOutput(xy (B, T_f, 2) m, modes (the six maneuvers, evaluation only), extra:
    see :meth:`model.maneuver_parts.ManeuverLSTMBaseline.forward`)."""

    def __init__(self, cfg: CSLSTMConfig) -> None:
        super().__init__(cfg)
        self.cfg = cfg
        self.enc = LSTMEncoder(self.n_inputs, cfg.input_embedding, cfg.encoder_hidden)
        self.dyn_emb = nn.Linear(cfg.encoder_hidden, cfg.dyn_embedding)
        self.soc_conv = nn.Conv2d(cfg.encoder_hidden, cfg.soc_conv_depth, 3)
        self.conv_3x1 = nn.Conv2d(cfg.soc_conv_depth, cfg.conv_3x1_depth, (3, 1))
        self.soc_maxpool = nn.MaxPool2d((2, 1), padding=(1, 0))
        # 13 rows -> 11 (3x3) -> 9 (3x1) -> 5 (pool 2 with padding 1); the 3 columns -> 1
        self.soc_embedding = ((GRID_ROWS - 4) + 1) // 2 * cfg.conv_3x1_depth
        self.build_decoder(self.soc_embedding + cfg.dyn_embedding, cfg.decoder_hidden)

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


def build(cfg: CSLSTMConfig) -> CSLSTM:
    if cfg.arch != ARCH:
        raise ValueError(f"cs_lstm.build: arch {cfg.arch!r}, expected {ARCH!r}")
    return CSLSTM(cfg)
