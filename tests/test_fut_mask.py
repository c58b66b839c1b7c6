"""fut_mask: missing future steps never count, and without a mask every loss and metric is the old code path.

"The old code path" is checked literally: the pre-mask formulas are written out below, training with them
and training with the models' own losses give bit-identical weights, and the metrics equal them exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from xtrack.model.masking import last_step, masked_mean
from xtrack.model.metric_registry import EvalInputs, per_window_values
from xtrack.model.metrics import ade, fde
from xtrack.model.registry import build_model, preset, preset_names
from xtrack.model.xnet import synthetic_batch
from xtrack.pipeline.evaluate import model_metrics

pytestmark = pytest.mark.usefixtures("one_thread")


def test_masked_reductions_by_hand():
    x = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    m = torch.tensor([[True, True, False], [True, False, False]])
    assert masked_mean(x, None) is not None and float(masked_mean(x, None)) == 3.5
    assert float(masked_mean(x, m)) == pytest.approx((1 + 2 + 4) / 3)
    torch.testing.assert_close(masked_mean(x, m, 1), torch.tensor([1.5, 4.0]))
    torch.testing.assert_close(last_step(x, m), torch.tensor([2.0, 4.0]))
    torch.testing.assert_close(last_step(x, None), torch.tensor([3.0, 6.0]))
    # (B, K, T, 2) with the steps in dim 2: the mask broadcasts over modes and channels
    y = torch.arange(2 * 2 * 3 * 2, dtype=torch.float32).reshape(2, 2, 3, 2)
    r = masked_mean(y, m, -2, step_dim=2)
    torch.testing.assert_close(r[0, 1], y[0, 1, :2].mean(0))
    torch.testing.assert_close(r[1, 0], y[1, 0, 0])


def test_rmse_over_the_samples_whose_step_exists():
    """3 windows, 25 steps of 0.2 s; window 2's track ends after 0.6 s, window 1's after 2 s."""
    n, t = 3, 25
    truth = torch.zeros(n, t, 2, dtype=torch.float64)
    pred = truth.clone()
    pred[0, :, 0] = 1.0
    pred[1, :, 0] = 2.0
    pred[2, :, 0] = 4.0
    mask = torch.ones(n, t, dtype=torch.bool)
    mask[1, 10:] = False
    mask[2, 3:] = False
    m, values = model_metrics(pred, truth, torch.zeros(n, 4, dtype=torch.float64), np.zeros(n, np.int64), 0.2,
                              fut_mask=mask)
    assert m["rmse"]["1s"] == pytest.approx(math.sqrt((1 + 4) / 2))  # step 5 exists in windows 0 and 1
    assert m["rmse"]["2s"] == pytest.approx(math.sqrt((1 + 4) / 2))  # step 10: window 1 still has it
    assert m["rmse"]["3s"] == pytest.approx(1.0) and m["fde"] == pytest.approx(1.0)
    assert m["ade"] == pytest.approx((1 + 2 + 4) / 3)  # each window over its own steps
    assert m["n_at"] == {"1s": 2, "2s": 2, "3s": 1, "4s": 1, "5s": 1}
    assert torch.isnan(values["rmse_3s"][1:]).all()
    assert ade(pred[:, :, 0].abs(), mask) == pytest.approx(7 / 3) and fde(pred[:, :, 0].abs(), mask) == 1.0


def _old_metrics(pred, truth, dt):
    """The metrics' formulas before the mask (model/metrics.py at d9c6c66)."""
    err = torch.linalg.vector_norm(pred - truth, dim=-1)
    out = {"ade": float(err.mean(1).double().mean()), "fde": float(err[:, -1].double().mean())}
    for h in (1, 2, 3, 4, 5):
        k = int(round(h / dt)) - 1
        out[f"rmse_{h}s"] = float(err[:, k].double().square().mean().sqrt())
    return out


def test_without_a_mask_the_metrics_are_the_old_formulas_exactly():
    g = torch.Generator().manual_seed(3)
    pred, truth = torch.randn(40, 25, 2, generator=g, dtype=torch.float64), torch.randn(40, 25, 2, generator=g,
                                                                                       dtype=torch.float64)
    m, _ = model_metrics(pred, truth, torch.zeros(40, 4, dtype=torch.float64), np.zeros(40, np.int64), 0.2)
    old = _old_metrics(pred, truth, 0.2)
    assert m["ade"] == old["ade"] and m["fde"] == old["fde"]
    assert all(m["rmse"][f"{h}s"] == old[f"rmse_{h}s"] for h in (1, 2, 3, 4, 5))
    # an all-True mask gives the same numbers (to rounding) by the masked path
    mm, _ = model_metrics(pred, truth, torch.zeros(40, 4, dtype=torch.float64), np.zeros(40, np.int64), 0.2,
                          fut_mask=torch.ones(40, 25, dtype=torch.bool))
    assert mm["ade"] == pytest.approx(old["ade"], rel=1e-12) and mm["rmse"]["5s"] == pytest.approx(old["rmse_5s"])
    modes = torch.stack([pred, pred + 1], 1)
    e = EvalInputs(pred, truth, torch.zeros(40, 4, dtype=torch.float64), torch.zeros(40, dtype=torch.int64), 0.2,
                   modes_xy=modes, mode_prob=torch.full((40, 2), 0.5, dtype=torch.float64),
                   modes_scale=torch.ones_like(modes))
    v = per_window_values(e)
    err_k = torch.linalg.vector_norm(modes - truth[:, None], dim=-1)
    assert torch.equal(v["min_ade"], err_k.mean(2).amin(1)) and torch.equal(v["min_fde"], err_k[:, :, -1].amin(1))


# ---- training: the models' losses with fut_mask None against the pre-mask formulas, weights compared bitwise
def _old_ctx_loss(self, out, batch):
    cfg = self.cfg
    s = cfg.smooth_m
    d = torch.sqrt((out.xy - batch.fut_xy).square().sum(-1) + s * s) - s
    ade_, fde_ = d.mean(), d[:, -1].mean()
    total = ade_ + cfg.fde_weight * fde_
    if cfg.alpha_dyn and out.controls is not None:
        total = total + cfg.alpha_dyn * ((out.controls - batch.fut_kin) / self.control_scale).square().mean()
    return total, {}


def _old_xnet_loss(self, out, batch):
    cfg = self.cfg
    err = (out.xy - batch.fut_xy).square().mean((0, 1))
    total = cfg.beta_x * err[0] + cfg.beta_y * err[1]
    if out.controls is not None and cfg.alpha_dyn:
        total = total + cfg.alpha_dyn * (out.controls - batch.fut_kin).square().mean((0, 1)).sum()
    return total, {}


def _train(name: str, loss_fn=None, steps: int = 4) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    model = build_model(preset(name))
    batch = synthetic_batch(16, seed=1)
    model.fit_normalization(batch)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    for _ in range(steps):
        out = model(batch)
        loss, _ = (loss_fn or type(model).loss)(model, out, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("name, old", [("x-track-ctx", _old_ctx_loss), ("x-track", _old_xnet_loss)])
def test_training_without_a_mask_is_bit_identical_to_the_pre_mask_loss(name, old):
    new, ref = _train(name), _train(name, old)
    assert new.keys() == ref.keys()
    assert all(torch.equal(new[k], ref[k]) for k in new)


@pytest.mark.parametrize("name", preset_names())  # every learned preset: a new model gets the check too
def test_a_masked_step_does_not_move_the_loss(name):
    """Whatever the truth holds at a missing step, the loss is the same; with every step present it is the
    unmasked loss (to rounding)."""
    torch.manual_seed(0)
    model = build_model(preset(name))
    batch = synthetic_batch(8, seed=2)
    model.fit_normalization(batch)
    model.eval()
    with torch.no_grad():
        out = model(batch)
        full, _ = model.loss(out, batch)
        batch.fut_mask = torch.ones(8, batch.t_fut, dtype=torch.bool)
        same, _ = model.loss(out, batch)
        batch.fut_mask[:, 15:] = False
        a, _ = model.loss(out, batch)
        batch.fut_xy[:, 15:] += 100.0
        batch.fut_kin[:, 15:] += 5.0
        b, _ = model.loss(out, batch)
    assert float(same) == pytest.approx(float(full), rel=1e-5)
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    assert float(a) != pytest.approx(float(full), rel=1e-3)


def test_nll_at_a_horizon_is_the_mixture_density_of_that_position():
    """Two Laplace modes (p 0.75 / 0.25, scales 1 and 2 m); at 1 s (step 5) the truth is 1 m from mode 0 in x,
    3 m from mode 1 in y; window 1's track ends before 1 s."""
    n, t = 2, 25
    truth = torch.zeros(n, t, 2, dtype=torch.float64)
    modes = torch.zeros(n, 2, t, 2, dtype=torch.float64)
    modes[:, 0, 4, 0] = 1.0
    modes[:, 1, 4, 1] = 3.0
    scale = torch.ones_like(modes)
    scale[:, 1] = 2.0
    prob = torch.tensor([[0.75, 0.25]] * n, dtype=torch.float64)
    mask = torch.ones(n, t, dtype=torch.bool)
    mask[1, 3:] = False
    e = EvalInputs(modes[:, 0], truth, torch.zeros(n, 4, dtype=torch.float64), torch.zeros(n, dtype=torch.int64), 0.2,
                   modes_xy=modes, mode_prob=prob, modes_scale=scale, fut_mask=mask)
    lap = lambda d, b: math.exp(-abs(d) / b) / (2 * b)  # noqa: E731
    expect = -math.log(0.75 * lap(1, 1) * lap(0, 1) + 0.25 * lap(0, 2) * lap(3, 2))
    v = e.nll_at(1)
    assert float(v[0]) == pytest.approx(expect) and torch.isnan(v[1])
    m, _ = model_metrics(modes[:, 0], truth, torch.zeros(n, 4, dtype=torch.float64), np.zeros(n, np.int64), 0.2,
                         modes_xy=modes, mode_prob=prob, modes_scale=scale, fut_mask=mask)
    assert m["nll_at"]["1s"] == pytest.approx(expect)  # the window without that step is left out
