"""Capacity check of every learned model preset: trained on synthetic highway windows (constant
acceleration, lane changes; ``model.synthetic.highway_batch``), it ends below constant velocity's error.

A model that cannot get below CV on data whose future follows from its history (constant accelerations,
lane changes already under way at t0) has a bug in its inputs, output parameterisation or loss, whatever
its recipe. The check trains each preset the same way, so the presets are comparable: one batch of 32
windows, full-batch Adam (lr 3e-3, gradient norm clipped at 10), a fixed seed and a fixed number of steps
per preset (a model with a loss schedule - CS-LSTM's MSE then NLL - gets its two phases), through the real
training loop (``model.training.train_epoch``). It then scores ADE and FDE on the same windows (capacity,
not generalisation) against CV's.
"""

from __future__ import annotations

import time

import pytest
import torch

from xtrack.model.metrics import ade, displacement_errors, fde
from xtrack.model.physics import predict_baseline
from xtrack.model.registry import build_model, preset, preset_names
from xtrack.model.synthetic import highway_batch
from xtrack.model.training import make_optimizer, seed_everything, train_epoch

N_WINDOWS = 16
LR = 3e-3
#: optimiser steps per preset: the baselines that start from the mean motion (not from CV) need more
STEPS = {"cs-lstm": 150, "two-channel": 250, "mha-lstm": 150, "cs-lstm-cv": 100, "two-channel-cv": 100,
         "mha-lstm-cv": 100, "wsip": 150, "wsip-cv": 100}
DEFAULT_STEPS = 50
#: every learned preset but the ``-ref`` ones: they keep a reference code's own output (the displacement in
#: feet from a linear layer, an untrained model stands still), which needs thousands of updates to reach
#: highway displacements; they exist to check an implementation against its public code (docs/results.md)
LEARNED = [n for n in preset_names() if not n.endswith("-ref")]

pytestmark = pytest.mark.usefixtures("one_thread")


def _steps(name: str) -> int:
    return STEPS.get(name, DEFAULT_STEPS)


@pytest.fixture(scope="module")
def batch():
    return highway_batch(N_WINDOWS, seed=0)


def _errors(xy, batch) -> tuple[float, float]:
    e = displacement_errors(xy.double(), batch.fut_xy.double())
    return ade(e), fde(e)


def test_fixture_is_hard_for_cv(batch):
    """CV is far from the truth here (braking, accelerations, lane changes), so beating it means learning."""
    cv_ade, cv_fde = _errors(predict_baseline("cv", batch).xy, batch)
    assert cv_ade > 3.0 and cv_fde > 8.0


@pytest.mark.parametrize("name", LEARNED)
def test_learned_preset_fits_below_constant_velocity(name, batch):
    seed_everything(0)
    model = build_model(preset(name))
    model.fit_normalization(batch)
    opt = make_optimizer(model, "adam", LR, 0.0)
    steps = _steps(name)
    pretrain = getattr(model.cfg, "pretrain_epochs", None)
    t = time.perf_counter()
    for k in range(steps):
        if pretrain is not None:  # CS-LSTM: two thirds of the steps MSE, then NLL + maneuver CE
            model.set_epoch(0 if k < 2 * steps // 3 else pretrain)
        train_epoch(model, opt, batch, N_WINDOWS, torch.arange(N_WINDOWS), grad_clip=10.0)
    wall = time.perf_counter() - t
    model.eval()
    with torch.no_grad():
        m_ade, m_fde = _errors(model(batch).xy, batch)
    cv_ade, cv_fde = _errors(predict_baseline("cv", batch).xy, batch)
    print(f"{name}: {steps} steps in {wall:.1f} s, ADE {m_ade:.2f} / FDE {m_fde:.2f} m "
          f"(cv {cv_ade:.2f} / {cv_fde:.2f})")
    assert m_ade < cv_ade and m_fde < cv_fde
    # (the "under 60 s" is met with a wide margin, 1-5 s each; it is printed, not asserted: a timed
    # assertion fails on a loaded machine for reasons that are not the model's)
