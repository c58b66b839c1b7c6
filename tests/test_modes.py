"""Multi-modal prediction (model.modes) and its metrics: every mode feasible by construction, probabilities,
the objective, and the registry's multi-modal metrics on hand-built predictions."""

from __future__ import annotations

import math

import pytest
import torch

from xtrack.model.base import Modes
from xtrack.model.constants import A_LON_MAX_MPS2, MANEUVERS, YAW_RATE_MAX_RPS
from xtrack.model.kinematic import rollout
from xtrack.model.metric_registry import EvalInputs, per_window_values, reliability
from xtrack.model.metrics import feasibility_flags
from xtrack.model.modes import MANEUVER_MODES, ModeConfig, braking_label, mode_loss
from xtrack.model.registry import build_model, preset
from xtrack.model.xnet import synthetic_batch

MULTI_MODAL = ("x-track-mm", "x-track-man", "x-track-ctx-mm", "x-track-ctx-man")
DT = 0.2


def _random_batch(seed: int, n: int = 12):
    """Synthetic windows with random speeds (0..40 m/s, some standing) and headings at t0."""
    b = synthetic_batch(n, seed=seed)
    g = torch.Generator().manual_seed(seed)
    b.init_state[:, 2] = 40.0 * torch.rand(n, generator=g) * (torch.rand(n, generator=g) > 0.1)
    b.init_state[:, 3] = 0.3 * (torch.rand(n, generator=g) - 0.5)
    return b


@pytest.mark.parametrize("name", MULTI_MODAL)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_every_mode_within_the_control_bounds_and_is_their_rollout(name, seed):
    """Property over random inputs and random (deliberately huge) control-head weights: every control of
    every mode lies within the physical bounds, and every mode's positions are the kinematic rollout of
    its own controls from the observed state at t0."""
    torch.manual_seed(seed)
    model = build_model(preset(name))
    batch = _random_batch(seed)
    model.fit_normalization(batch)
    with torch.no_grad():  # raw controls far beyond the bounds: the bounding must hold them
        model.head.weight.normal_(0.0, 3.0)
        model.head.bias.normal_(0.0, 100.0)
        out = model(batch)
    m = out.modes
    K = preset(name).modes
    assert m.xy.shape == (12, K, 25, 2) and m.controls.shape == (12, K, 25, 2) and m.prob.shape == (12, K)
    a, w = m.controls[..., 0], m.controls[..., 1]
    assert (a.abs() <= A_LON_MAX_MPS2).all() and (w.abs() <= YAW_RATE_MAX_RPS).all()
    assert (a.abs() > 0.9 * A_LON_MAX_MPS2).any() and (w.abs() > 0.9 * YAW_RATE_MAX_RPS).any()  # bounds reached
    xy, states = rollout(m.controls.reshape(-1, 25, 2).double(), batch.init_state.repeat_interleave(K, 0).double(),
                         batch.dt_s)
    assert torch.allclose(m.xy.reshape(-1, 25, 2).double(), xy, atol=1e-3)
    assert torch.allclose(m.states.reshape(-1, 25, 2).double(), states, atol=1e-4)
    assert torch.allclose(m.prob.sum(1), torch.ones(12), atol=1e-6) and (m.prob >= 0).all()
    assert (m.scale > 0).all()
    # the point forecast is the most likely mode
    best = m.prob.argmax(1)
    assert torch.equal(out.xy, m.xy[torch.arange(12), best])
    assert torch.equal(out.controls, m.controls[torch.arange(12), best])


@pytest.mark.parametrize("name", MULTI_MODAL)
def test_untrained_modes_are_feasible_in_the_evaluated_sense(name):
    """With the initial weights every mode passes evaluate's feasibility check (implied from positions)."""
    torch.manual_seed(0)
    model = build_model(preset(name))
    batch = synthetic_batch(16, seed=7)
    model.fit_normalization(batch)
    with torch.no_grad():
        m = model(batch).modes
    K = m.xy.shape[1]
    flags = feasibility_flags(m.xy.reshape(-1, 25, 2).double(), batch.init_state.repeat_interleave(K, 0).double(), DT)
    assert not flags["infeasible"].any()


def test_maneuver_modes_carry_their_maneuver_and_probabilities_factorise():
    torch.manual_seed(0)
    model = build_model(preset("x-track-ctx-man"))
    batch = synthetic_batch(8, seed=2)
    with torch.no_grad():
        out = model(batch)
    m = out.modes
    assert [(int(lat), bool(br)) for lat, br in zip(m.lateral[0], m.braking[0])] == list(MANEUVER_MODES)
    p_lat = out.extra["lateral_logits"].softmax(-1)
    p_brake = out.extra["braking_logits"].softmax(-1)
    for k, (lat, brake) in enumerate(MANEUVER_MODES):
        assert torch.allclose(m.prob[:, k], p_lat[:, lat] * p_brake[:, int(brake)], atol=1e-6)
    # the lateral marginal of the mode probabilities is the lateral head's softmax
    marg = torch.stack([m.prob[:, m.lateral[0] == c].sum(1) for c in range(len(MANEUVERS))], 1)
    assert torch.allclose(marg, p_lat, atol=1e-6)


def test_braking_label_by_hand():
    b = synthetic_batch(3, seed=0)
    b.init_state[:, 2] = torch.tensor([20.0, 20.0, 0.05])
    b.fut_state[:, :, 0] = torch.tensor([15.0, 17.0, 0.0])[:, None]  # 0.75 / 0.85 of v0; the last stands
    assert braking_label(b).tolist() == [True, False, False]


def test_by_probability_sorts_every_field_most_likely_first():
    xy = torch.arange(2 * 3 * 1 * 2, dtype=torch.float32).view(2, 3, 1, 2)
    m = Modes(xy=xy, prob=torch.tensor([[0.2, 0.5, 0.3], [0.6, 0.1, 0.3]]), controls=xy + 100,
              lateral=torch.tensor([[0, 1, 2], [0, 1, 2]]))
    s = m.by_probability()
    assert torch.allclose(s.prob, torch.tensor([[0.5, 0.3, 0.2], [0.6, 0.3, 0.1]]))
    assert s.lateral.tolist() == [[1, 2, 0], [0, 2, 1]]
    assert torch.equal(s.xy[0, 0], xy[0, 1]) and torch.equal(s.controls[1, 1], xy[1, 2] + 100)
    assert s.states is None and s.scale is None


def test_winner_takes_all_trains_the_closest_mode():
    """One optimiser step on the free-mode loss moves (mostly) the winning mode: the mode closest to the
    truth before the step gets closer, and it is the one the mode classifier learns towards."""
    torch.manual_seed(0)
    model = build_model(preset("x-track-ctx-mm"))
    batch = synthetic_batch(1, seed=3)
    out = model(batch)
    d0 = (out.modes.xy - batch.fut_xy[:, None]).norm(dim=-1).mean(-1)[0]  # (K,)
    win = int(d0.argmin())
    loss, parts = model.loss(out, batch)
    assert set(parts) == {"reg", "nll", "cls", "loss"}
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    loss.backward()
    opt.step()
    with torch.no_grad():
        out2 = model(batch)
    d1 = (out2.modes.xy - batch.fut_xy[:, None]).norm(dim=-1).mean(-1)[0]
    assert d1[win] < d0[win]
    assert int(out2.extra["mode_logits"].argmax()) == win or out2.modes.prob[0, win] > out.modes.prob[0, win]


def test_free_mode_regression_weights_by_hand():
    """The free-mode regression weight of each mode, read back as d reg / d (per-mode loss): the winner
    (smallest loss) gets (1 - TOP) (1 - eps), every other mode (1 - TOP) eps / (K - 1), and the most likely
    mode TOP on top of that; winner and most likely mode the same window takes both shares."""
    K = 3
    batch = synthetic_batch(2, seed=1)
    dist = torch.tensor([[1.0, 2.0, 3.0], [4.0, 0.5, 6.0]], requires_grad=True)  # winners: mode 0, mode 1
    logits = {"mode_logits": torch.tensor([[0.0, 0.0, 5.0], [0.0, 5.0, 0.0]])}  # most likely: 2, then 1
    xy = batch.fut_xy[:, None].expand(-1, K, -1, -1)
    modes = Modes(xy=xy, prob=logits["mode_logits"].softmax(-1), controls=torch.zeros_like(xy),
                  scale=torch.ones_like(xy))
    total, _ = mode_loss(modes, logits, batch, "free", lambda xy, u: dist)
    # dist enters the loss only through the regression term, reg = mean over windows of sum_k w_k dist_k
    w = torch.autograd.grad(total, dist)[0] * dist.shape[0]
    top, eps, other = ModeConfig.mode_top_weight, ModeConfig.mode_wta_eps, ModeConfig.mode_wta_eps / (K - 1)
    expect = torch.tensor([[(1 - top) * (1 - eps), (1 - top) * other, (1 - top) * other + top],
                           [(1 - top) * other, (1 - top) * (1 - eps) + top, (1 - top) * other]])
    assert torch.allclose(w, expect)
    assert torch.allclose(w.sum(1), torch.ones(2))


# ----------------------------------------------------------------------------------------------------
# The registry's multi-modal metrics on hand-built predictions.
def _straight(n_windows: int, T: int = 5) -> torch.Tensor:
    t = torch.arange(1, T + 1, dtype=torch.float64)
    return torch.stack([20.0 * t * DT, torch.zeros(T, dtype=torch.float64)], -1).expand(n_windows, T, 2).clone()


def _inputs(modes_xy, prob, maneuver, **kw) -> EvalInputs:
    truth = _straight(modes_xy.shape[0], modes_xy.shape[2])
    init = torch.tensor([[0.0, 0.0, 20.0, 0.0]], dtype=torch.float64).expand(modes_xy.shape[0], 4)
    return EvalInputs(modes_xy[:, 0], truth, init, torch.tensor(maneuver), DT, None, modes_xy, prob, **kw)


def test_min_ade_fde_and_miss_rate_by_hand():
    truth = _straight(2)
    lateral = torch.tensor([0.0, 1.0])
    w0 = torch.stack([truth[0] + lateral * 3.0, truth[0], truth[0] - lateral * 1.0])  # mode 1 is the truth
    ramp = torch.linspace(0.2, 1.0, 5, dtype=torch.float64)[:, None] * lateral  # 0.2 .. 1 m lateral
    w1 = torch.stack([truth[1] + 2.5 * ramp, truth[1] + 3.0, truth[1] - 4.0 * ramp])
    e = _inputs(torch.stack([w0, w1]), torch.tensor([[0.5, 0.3, 0.2], [0.6, 0.3, 0.1]]), [0, 1])
    v = per_window_values(e)
    assert v["min_ade"].tolist() == pytest.approx([0.0, 2.5 * 0.6])  # mean lateral of the 2.5-ramp
    assert v["min_fde"].tolist() == pytest.approx([0.0, 2.5])
    assert v["miss_rate"].tolist() == [False, True]  # 2.5 m > 2 m
    assert v["modes"].tolist() == [3.0, 3.0]
    # the point metrics score mode 0 only
    assert v["fde"].tolist() == pytest.approx([3.0, 2.5])
    assert "nll" not in v and "maneuver_brier" not in v  # no scales, no maneuver probability


def test_single_mode_min_metrics_are_the_point_metrics():
    truth = _straight(3)
    pred = truth + torch.tensor([0.0, 1.0], dtype=torch.float64)
    e = EvalInputs(pred, truth, torch.zeros(3, 4, dtype=torch.float64), torch.zeros(3, dtype=torch.long), DT)
    v = per_window_values(e)
    assert torch.equal(v["min_ade"], v["ade"]) and torch.equal(v["min_fde"], v["fde"])
    assert v["modes"].tolist() == [1.0] * 3


def test_mixture_laplace_nll_by_hand():
    truth = _straight(1, T=2)
    modes = torch.stack([truth[0] + 0.5, truth[0] - 1.0])[None]  # errors 0.5 / 1.0 on both axes, every step
    scale = torch.stack([torch.full((2, 2), 0.5), torch.full((2, 2), 2.0)])[None].double()
    p = torch.tensor([[0.7, 0.3]], dtype=torch.float64)
    e = _inputs(modes, p, [0], modes_scale=scale)
    # per mode: log density of the 2 steps x 2 axes = 4 * (-log(2b) - |err| / b)
    l0 = 4 * (-math.log(1.0) - 1.0)
    l1 = 4 * (-math.log(4.0) - 0.5)
    want = -math.log(0.7 * math.exp(l0) + 0.3 * math.exp(l1)) / 2
    assert float(per_window_values(e)["nll"][0]) == pytest.approx(want, rel=1e-12)


def test_brier_score_and_its_class_frequency_reference_by_hand():
    truth = _straight(4)
    modes = truth[:, None].expand(4, 2, 5, 2).clone()
    prob = torch.tensor([[0.5, 0.5]] * 4, dtype=torch.float64)
    man_p = torch.tensor([[0.7, 0.2, 0.1], [0.7, 0.2, 0.1], [0.1, 0.8, 0.1], [1.0, 0.0, 0.0]], dtype=torch.float64)
    e = _inputs(modes, prob, [0, 0, 1, 2], maneuver_prob=man_p)
    v = per_window_values(e)
    assert v["maneuver_brier"].tolist() == pytest.approx([0.14, 0.14, 0.06, 2.0])
    # class frequencies (0.5, 0.25, 0.25): truth keep 0.25 + 0.0625 * 2, truth left / right 0.25 + 0.5625 + 0.0625
    assert v["maneuver_brier_climatology"].tolist() == pytest.approx([0.375, 0.375, 0.875, 0.875])


def test_reliability_bins_by_hand():
    r = reliability(torch.tensor([0.05, 0.15, 0.95, 0.92, 0.99]), torch.tensor([False, True, True, False, True]),
                    bins=10)
    assert r["n"] == [1, 1, 0, 0, 0, 0, 0, 0, 0, 3]
    assert r["predicted"][0] == pytest.approx(0.05) and r["predicted"][9] == pytest.approx((0.95 + 0.92 + 0.99) / 3)
    assert r["observed"][1] == 1.0 and r["observed"][9] == pytest.approx(2 / 3) and r["observed"][2] is None
    want = (0.05 + 0.85 + 3 * abs((0.95 + 0.92 + 0.99) / 3 - 2 / 3)) / 5
    assert r["ece"] == pytest.approx(want)
