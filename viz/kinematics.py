"""The horizon time series of a scene: (a_lon, yaw rate, speed, heading) per step, truth and every model.

A model that wrote its controls and rollout states (X-TRACK: ``a_lon_mps2, yaw_rate_rps, speed_mps,
heading_local_rad``) is plotted with them. Every other model (position outputs, and the physics baselines,
which write controls but no states) is plotted with the kinematics its positions imply, from
``xtrack.model.metrics.implied_kinematics``: the same a_lon and yaw rate the feasibility table judges.
"""

from __future__ import annotations

import numpy as np
import torch

from xtrack.model.constants import A_LON_MAX_MPS2, YAW_RATE_MAX_RPS
from xtrack.model.metrics import implied_kinematics
from xtrack.viz.scene import Scene


def implied_rollout(xy: np.ndarray, init_state: np.ndarray, dt_s: float) -> np.ndarray:
    """(a_lon m/s^2, yaw rate rad/s, speed m/s, heading rad) (B, T, 4) implied by local positions (B, T, 2)
    from the t0 state ``init_state`` (B, 4) = (x, y, speed, heading).

    a_lon and yaw rate are ``implied_kinematics``'s. It differences speeds and headings of the mean
    velocities over the steps, which sit at t_{k-1/2}, with spacing dt/2 from t0 to t_{1/2} and dt after; the
    speed and heading at the step ends t_k are the integral of those rates over the same spacing plus the
    last half step: speed_k = v0 + a_1 dt/2 + sum_{j=2..k} a_j dt + a_k dt/2 (heading likewise). That is exact
    for constant acceleration and constant turn rate, like implied_kinematics, and keeps the heading
    unwrapped from the t0 heading.
    """
    a, w, _ = implied_kinematics(torch.from_numpy(np.asarray(xy, np.float64)),
                                 torch.from_numpy(np.asarray(init_state, np.float64)), dt_s)
    a, w = a.numpy(), w.numpy()  # (B, T)
    gaps = np.full(a.shape[1], dt_s)
    gaps[0] = dt_s / 2
    speed = init_state[:, 2:3] + np.cumsum(a * gaps, axis=1) + a * dt_s / 2
    heading = init_state[:, 3:4] + np.cumsum(w * gaps, axis=1) + w * dt_s / 2
    return np.stack([a, w, speed, heading], axis=-1)


def rollouts(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(ground truth (B, T_f, 4), predicted (M, B, T_f, 4)) of (a_lon, yaw rate, speed, heading), local frame;
    NaN for windows a model did not predict."""
    b = scene.batch
    init = b.init_state.double().numpy()
    gt = np.concatenate([b.fut_kin.double().numpy(), b.fut_state.double().numpy()], axis=-1)
    gt[~scene.fut_exists] = np.nan  # missing steps of a short future (zeros in the windows) are not drawn
    pred = np.full(scene.pred_xy.shape[:3] + (4,), np.nan)
    for m in range(len(scene.models)):
        has_xy = np.isfinite(scene.pred_xy[m]).all(axis=(1, 2))  # (B,)
        own = np.concatenate([scene.pred_ctrl[m], scene.pred_state[m]], axis=-1)  # (B, T_f, 4)
        has_own = np.isfinite(own).all(axis=(1, 2))
        pred[m][has_own] = own[has_own]
        implied = has_xy & ~has_own
        if implied.any():
            pred[m][implied] = implied_rollout(scene.pred_xy[m][implied], init[implied], scene.dt_s)
    return gt, pred


#: physical bounds of the plotted quantities (``viz.entities.QUANTITIES`` order): |a_lon| and |yaw rate| as
#: the feasibility table judges them, speed >= 0, the local heading within 90 degrees of the road
BOUNDS: tuple[tuple[float, float], ...] = ((-A_LON_MAX_MPS2, A_LON_MAX_MPS2), (-YAW_RATE_MAX_RPS, YAW_RATE_MAX_RPS),
                                           (0.0, np.inf), (-np.pi / 2, np.pi / 2))
#: the smallest y span of each plot (a flat series still gets a readable axis), same order and units
MIN_SPAN: tuple[float, ...] = (1.0, 0.05, 2.0, 0.05)
#: Tukey's far-out fence: values beyond this many interquartile ranges outside the quartiles set no axis
FENCE_IQR = 3.0


def plot_range(values: np.ndarray, truth: np.ndarray, q: int) -> tuple[float, float]:
    """y-axis (lo, hi) of quantity ``q`` for one target: the extent of every model's values ``values`` (any
    shape, NaN ignored) within Tukey's far-out fences of the pooled values and truth (``FENCE_IQR``
    interquartile ranges beyond the quartiles), together with the whole ground truth ``truth``, cut to the
    physical ``BOUNDS[q]``, at least ``MIN_SPAN[q]`` wide, plus 10 % either side. A spike of one model (a
    position model's implied a_lon at the junction with t0, say) then sets no axis: its points beyond are
    drawn on the edge and marked (``log.log_rollouts``)."""
    v = np.asarray(values, np.float64).ravel()
    t = np.asarray(truth, np.float64).ravel()
    v, t = v[np.isfinite(v)], t[np.isfinite(t)]
    lo_b, hi_b = BOUNDS[q]
    pooled = np.concatenate([v, t])
    if pooled.size == 0:
        return (max(lo_b, -MIN_SPAN[q]), min(hi_b, MIN_SPAN[q]))
    q1, q3 = np.percentile(pooled, [25, 75])
    inside = pooled[(pooled >= q1 - FENCE_IQR * (q3 - q1)) & (pooled <= q3 + FENCE_IQR * (q3 - q1))]
    lo, hi = float(inside.min()), float(inside.max())
    if t.size:
        lo, hi = min(lo, float(t.min())), max(hi, float(t.max()))
    lo, hi = max(lo, lo_b), min(hi, hi_b)
    span = max(hi - lo, MIN_SPAN[q])
    mid = (lo + hi) / 2
    return float(mid - 0.6 * span), float(mid + 0.6 * span)


def plot_ranges(scene: Scene) -> dict[int, list[tuple[float, float]]]:
    """Per target the y-axis of each plotted quantity (:func:`plot_range` over all its windows)."""
    gt, pred = rollouts(scene)
    tids = scene.track_ids
    return {int(t): [plot_range(pred[:, tids == t, :, q], gt[tids == t, :, q], q) for q in range(gt.shape[-1])]
            for t in np.unique(tids)}
