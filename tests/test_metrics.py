"""Metrics against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from xtrack.model.intervals import bootstrap_interval, paired_interval
from xtrack.model.metrics import (
    displacement_errors,
    displacement_summary,
    feasibility,
    feasibility_flags,
    horizon_step,
    implied_kinematics,
    rmse_at,
)
from xtrack.model.physics import ctra_rollout
from xtrack.pipeline.schema import A_LON_MAX_MPS2, YAW_RATE_MAX_RPS

DT = 0.2
T = 25


def test_ade_fde_rmse_hand_computed():
    true = torch.zeros(2, T, 2)
    pred = torch.zeros(2, T, 2)
    # scenario 0: error 3-4-5 triangle at every step -> 5 m; scenario 1: error grows k * 0.1 m along y
    pred[0, :, 0] = 3.0
    pred[0, :, 1] = 4.0
    pred[1, :, 1] = torch.arange(1, T + 1) * 0.1
    err = displacement_errors(pred, true)
    s = displacement_summary(err, DT)
    # ADE = (25 * 5 + 0.1 * (1 + ... + 25)) / 50 = (125 + 32.5) / 50
    assert s["ade"] == pytest.approx(157.5 / 50, abs=1e-6)
    # FDE = (5 + 2.5) / 2
    assert s["fde"] == pytest.approx(3.75, abs=1e-6)
    # RMSE at 1 s: step index 4 -> errors 5 and 0.5 -> sqrt((25 + 0.25) / 2)
    assert horizon_step(1, DT) == 4
    assert s["rmse"]["1s"] == pytest.approx(math.sqrt(25.25 / 2), abs=1e-6)
    assert s["rmse"]["5s"] == pytest.approx(math.sqrt((25 + 6.25) / 2), abs=1e-6)
    assert s["n"] == 2
    assert math.isnan(rmse_at(err, 6, DT))  # beyond the horizon


def test_rmse_is_not_mean_error():
    # RMSE squares per-scenario errors before averaging: errors 1 and 3 -> sqrt(5), not 2
    err = torch.zeros(2, T)
    err[0, 4], err[1, 4] = 1.0, 3.0
    assert rmse_at(err, 1, DT) == pytest.approx(math.sqrt(5))


def test_implied_kinematics_exact_for_constant_acceleration_and_turn():
    init = torch.tensor([[0.0, 0.0, 20.0, 0.0], [0.0, 0.0, 10.0, 0.3]])
    xy, _ = ctra_rollout(init, torch.tensor([2.0, 0.0]), torch.tensor([0.0, 0.25]), T, DT)
    a, w, j = implied_kinematics(xy, init, DT)
    assert torch.allclose(a[0], torch.full((T,), 2.0, dtype=torch.float64), atol=1e-3)
    assert torch.allclose(w[0], torch.zeros(T, dtype=torch.float64), atol=1e-4)
    # on a circle the chord is shorter than the arc by (w dt)^2 / 24: the first half-step reads -0.01 m/s^2
    assert torch.allclose(a[1], torch.zeros(T, dtype=torch.float64), atol=2e-2)
    assert torch.allclose(a[1, 1:], torch.zeros(T - 1, dtype=torch.float64), atol=1e-3)
    assert torch.allclose(w[1], torch.full((T,), 0.25, dtype=torch.float64), atol=1e-3)
    assert j.shape == (2, T - 1)
    assert j.abs().max() < 0.1  # only the chord effect above and float32 rounding


def test_feasibility_flags_an_impossible_jump_and_a_sharp_turn():
    init = torch.tensor([[0.0, 0.0, 10.0, 0.0]] * 3)
    t = torch.arange(1, T + 1) * DT
    ok = torch.stack([10.0 * t, torch.zeros(T)], dim=-1)
    jump = ok.clone()
    jump[10:, 0] += 1.0  # 1 m extra in one step: speed +5 m/s in 0.2 s -> a = 25 m/s^2
    turn = ok.clone()
    # heading of step 1 at 30 deg: yaw = 0.5236 / 0.1 s = 5.2 rad/s > 1.24 rad/s
    turn[0] = torch.tensor([2.0 * math.cos(math.radians(30)), 2.0 * math.sin(math.radians(30))])
    turn[1:, 1] = turn[0, 1]
    pred = torch.stack([ok, jump, turn])
    f = feasibility(pred, init, DT)
    assert f["a_lon_exceed_share"] == pytest.approx(1 / 3)
    assert f["yaw_rate_exceed_share"] >= 1 / 3
    assert f["infeasible_share"] == pytest.approx(2 / 3)
    assert f["max_abs_a_lon_mps2"] == pytest.approx(25.0, abs=1e-3)
    assert f["max_abs_a_lon_mps2"] > A_LON_MAX_MPS2
    assert f["max_abs_yaw_rate_rps"] > YAW_RATE_MAX_RPS
    # jump: a goes 0 -> +25 -> -25 -> 0, jerk |.| = 125, 250, 125 m/s^3 over 3 of 24 steps in one of 3
    a, _, j = implied_kinematics(pred[1:2], init[1:2], DT)
    assert j.abs().sum().item() == pytest.approx(500.0, abs=1e-2)


def test_feasibility_yaw_ignored_for_stopped_vehicle():
    init = torch.tensor([[0.0, 0.0, 0.0, 0.0]])
    pred = torch.zeros(1, T, 2) + torch.tensor([0.0, 1e-6]) * torch.arange(T)[:, None]
    f = feasibility(pred, init, DT)
    assert f["yaw_rate_exceed_share"] == 0.0


def test_feasibility_within_and_at_the_junction():
    """A smooth trajectory passes both; the same trajectory offset by 0.5 m from step 1 on is still smooth
    within itself but jumps 0.5 m away from the observed position at t0: it fails only at the junction."""
    init = torch.tensor([[0.0, 0.0, 20.0, 0.0]] * 2)
    smooth, _ = ctra_rollout(init[:1], torch.tensor([1.0]), torch.tensor([0.02]), T, DT)
    offset = smooth + torch.tensor([0.0, 0.5])
    f = feasibility(torch.cat([smooth, offset]), init, DT)
    flags = feasibility_flags(torch.cat([smooth, offset]), init, DT)
    assert flags["infeasible"].tolist() == [False, True]
    assert (flags["a_within"] | flags["yaw_within"]).tolist() == [False, False]
    assert (flags["a_junction"] | flags["yaw_junction"]).tolist() == [False, True]
    assert f["within_infeasible_share"] == 0.0 and f["junction_infeasible_share"] == 0.5
    # 0.5 m sideways within the first step (4 m long): the first segment points atan(0.5 / 4.0) = 0.124 rad
    # off the observed heading, reached within half a step: 1.26 rad/s > 1.244 rad/s; later steps are
    # the smooth trajectory's own (a_lon 1 m/s^2, yaw rate 0.02 rad/s)
    a, w, _ = implied_kinematics(offset, init[1:], DT)
    assert w[0, 0] == pytest.approx(1.257, abs=1e-3) and w[0, 0] > YAW_RATE_MAX_RPS
    assert torch.allclose(w[0, 2:], torch.full((T - 2,), 0.02, dtype=torch.float64), atol=1e-4)
    assert torch.allclose(a[0, 2:], torch.ones(T - 2, dtype=torch.float64), atol=1e-3)


def test_bootstrap_interval_contains_the_mean_and_narrows_with_n():
    g = torch.Generator().manual_seed(3)
    small = torch.rand(50, generator=g, dtype=torch.float64) * 4.0
    big = torch.rand(5000, generator=g, dtype=torch.float64) * 4.0
    lo_s, hi_s = bootstrap_interval(small, "mean", seed=0)
    lo_b, hi_b = bootstrap_interval(big, "mean", seed=0)
    assert lo_s < float(small.mean()) < hi_s and lo_b < float(big.mean()) < hi_b
    assert (hi_b - lo_b) < (hi_s - lo_s) / 5  # ~ 1 / sqrt(100) of the width
    # uniform on [0, 4]: std 4 / sqrt(12) = 1.155; 95 % half-width of the mean ~ 1.96 * 1.155 / sqrt(n)
    assert (hi_b - lo_b) / 2 == pytest.approx(1.96 * 4 / math.sqrt(12) / math.sqrt(5000), rel=0.15)
    assert bootstrap_interval(small, "mean", seed=0) == (lo_s, hi_s)  # seeded: the same twice
    # paired: a model against itself is exactly zero; a model 1 m worse on every window is exactly +1
    assert paired_interval(small, small, "mean", seed=0) == (0.0, 0.0, 0.0)
    d, lo, hi = paired_interval(small + 1.0, small, "mean", seed=0)
    assert d == pytest.approx(1.0) and lo == pytest.approx(1.0) and hi == pytest.approx(1.0)
    # rms aggregate: the interval brackets sqrt(mean(x^2))
    lo, hi = bootstrap_interval(small, "rms", seed=1)
    assert lo < float(small.square().mean().sqrt()) < hi


def test_attention_entropy_is_normalised_over_the_valid_slots():
    from xtrack.model.metric_registry import EvalInputs

    a = torch.zeros(3, 1, 9, 2)  # 3 windows, 1 layer, 9 slots, 2 heads
    a[0, 0, :3] = 1 / 3  # uniform over 3 valid slots -> 1
    a[1, 0, 0, 0], a[1, 0, 1, 0] = 1.0, 0.0  # head 0: one slot takes all of 2 ... (slot 1 invalid then)
    a[1, 0, 0, 1], a[1, 0, 1, 1] = 0.5, 0.5  # head 1: uniform over the same 2 slots
    a[1, 0, 1, 0] = 1e-12  # keep slot 1 valid for head 0 (a softmax weight is never exactly 0)
    a[2, 0, 0] = 1.0  # only the target is valid: nothing to choose between -> left out
    z = torch.zeros(3, T, 2)
    e = EvalInputs(z, z, torch.zeros(3, 4), torch.zeros(3, dtype=torch.long), DT, a)
    ent = e.attention_entropy(1)
    assert ent.shape == (2,)
    assert ent[0].item() == pytest.approx(1.0)
    assert ent[1].item() == pytest.approx(0.5, abs=1e-9)  # (0 + 1) / 2 heads
    assert e.attention_entropy(2) is None


@pytest.mark.parametrize("agg", ["mean", "rms", "max"])
def test_bootstrap_matches_scipy_given_the_same_resamples(agg, monkeypatch):
    """``scipy.stats.bootstrap(method="percentile")`` and the hand-written intervals are the same method: fed
    scipy's own resamples (numpy's generator, reproduced here), the hand-written ``bootstrap_interval`` and
    ``paired_interval`` give its intervals to float rounding. They are kept because they draw the resamples
    with torch's seeded generator, which every published interval was computed with; scipy's draws move the
    endpoints by Monte-Carlo noise (median 2 %, up to 6 % of the width on 60 test intervals)."""
    import numpy as np
    from scipy import stats

    from xtrack.model import intervals as metrics

    g = np.random.default_rng(7)
    v, w = g.lognormal(0.5, 0.6, 273), g.lognormal(0.4, 0.6, 273)
    fn = {"mean": np.mean, "rms": lambda x, axis: np.sqrt(np.mean(x ** 2, axis)), "max": np.max}[agg]
    monkeypatch.setattr(metrics, "bootstrap_indices", lambda n, seed, samples=metrics.BOOTSTRAP_SAMPLES: torch.from_numpy(
        np.random.default_rng(seed).integers(0, n, (samples, n))))
    ref = stats.bootstrap((v,), lambda x, axis=-1: fn(x, axis=axis), n_resamples=metrics.BOOTSTRAP_SAMPLES,
                          method="percentile", vectorized=True, rng=np.random.default_rng(5)).confidence_interval
    lo, hi = metrics.bootstrap_interval(torch.from_numpy(v), agg, seed=5)
    assert (lo, hi) == pytest.approx((ref.low, ref.high), rel=1e-12, abs=1e-12)
    ref = stats.bootstrap((v, w), lambda a, b, axis=-1: fn(a, axis=axis) - fn(b, axis=axis), paired=True,
                          n_resamples=metrics.BOOTSTRAP_SAMPLES, method="percentile", vectorized=True,
                          rng=np.random.default_rng(5)).confidence_interval
    _, lo, hi = metrics.paired_interval(torch.from_numpy(v), torch.from_numpy(w), agg, seed=5)
    assert (lo, hi) == pytest.approx((ref.low, ref.high), rel=1e-12, abs=1e-12)
