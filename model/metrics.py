"""Displacement and feasibility metrics on tensors, as the X-TRACK paper defines them.

Shapes: N scenarios, T future steps spaced ``dt_s`` seconds (step k at t0 + k dt, k = 1..T).

* ADE = mean over scenarios and all future steps of the Euclidean error.
* FDE = mean over scenarios of the Euclidean error at the last step (5 s at the default 25 x 0.2 s).
* RMSE(h) = sqrt(mean over scenarios of the squared Euclidean error at horizon h seconds).
* Feasibility: from the predicted positions (with the initial state at t0 prepended) the implied speed,
  heading, longitudinal acceleration, yaw rate and jerk; a prediction is infeasible if any step has
  |a_lon| > A_LON_MAX_MPS2 or |yaw rate| > YAW_RATE_MAX_RPS.

Missing future steps (``fut_mask`` False: the literature's sample set keeps windows whose track ends before
the horizon) never count: ADE is the mean over a window's existing steps, FDE and RMSE(h) count only the
windows whose step exists (the per-window value is NaN otherwise and aggregates skip it), as the reference
evaluation's masked sums do. Without a mask every step counts and each metric is computed exactly as above.

The multi-modal, calibration and attention metrics and the registry of every metric ``xtrack evaluate``
reports are in ``model.metric_registry``; aggregates and bootstrap intervals in ``model.intervals``.
"""

from __future__ import annotations

import math

import torch

from xtrack.model.constants import A_LON_MAX_MPS2, YAW_RATE_MAX_RPS
from xtrack.model.masking import masked_mean

HORIZONS_S: tuple[int, ...] = (1, 2, 3, 4, 5)

# Below this implied speed (m/s) the heading of a step is undefined (a stopped vehicle), so its yaw rate
# is taken as 0 instead of the noise of atan2 on a ~zero displacement.
MIN_SPEED_FOR_HEADING_MPS = 0.1


def displacement_errors(pred_xy: torch.Tensor, true_xy: torch.Tensor) -> torch.Tensor:
    """Euclidean error (N, T) in metres between pred_xy and true_xy, both (N, T, 2)."""
    return torch.linalg.vector_norm(pred_xy - true_xy, dim=-1)


def ade(err: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Mean of err (N, T) over scenarios and steps (NaN for N = 0); with ``mask`` (N, T) the mean over each
    window's existing steps, averaged over windows."""
    if not err.numel():
        return math.nan
    return float(err.mean()) if mask is None else float(masked_mean(err, mask, 1).mean())


def fde(err: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Mean error at the last step of err (N, T); with ``mask`` over the windows whose last step exists."""
    if not err.numel():
        return math.nan
    if mask is None:
        return float(err[:, -1].mean())
    last = err[mask[:, -1], -1]
    return float(last.mean()) if last.numel() else math.nan


def horizon_step(horizon_s: float, dt_s: float) -> int:
    """Zero-based step index of horizon ``horizon_s`` (step k lies at (k + 1) * dt_s)."""
    return int(round(horizon_s / dt_s)) - 1


def rmse_at(err: torch.Tensor, horizon_s: float, dt_s: float) -> float:
    """sqrt(mean over scenarios of err[:, step(h)]^2); NaN if the horizon lies beyond T or N = 0."""
    k = horizon_step(horizon_s, dt_s)
    if err.shape[0] == 0 or not 0 <= k < err.shape[1]:
        return math.nan
    return float(torch.sqrt((err[:, k] ** 2).mean()))


def rmse_by_horizon(err: torch.Tensor, dt_s: float, horizons_s=HORIZONS_S) -> dict[str, float]:
    """{"1s": RMSE at 1 s, ..., "5s": ...}."""
    return {f"{h}s": rmse_at(err, h, dt_s) for h in horizons_s}


def displacement_summary(err: torch.Tensor, dt_s: float) -> dict:
    """ADE, FDE and RMSE per horizon of err (N, T): {"n", "ade", "fde", "rmse": {...}}."""
    return {"n": int(err.shape[0]), "ade": ade(err), "fde": fde(err), "rmse": rmse_by_horizon(err, dt_s)}


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def implied_kinematics(
    pred_xy: torch.Tensor, init_state: torch.Tensor, dt_s: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Longitudinal acceleration, yaw rate and jerk implied by predicted positions.

    pred_xy (N, T, 2) local metres at t0 + k dt, k = 1..T; init_state (N, 4) x, y, speed, heading at t0.
    The finite difference p_k - p_{k-1} (p_0 = init position) is the mean velocity over step k, i.e. the
    velocity at t_{k-1/2}; together with the observed speed and heading at t0 that gives
    a_1 = (s_1 - v0) / (dt/2) and a_k = (s_k - s_{k-1}) / dt (likewise the yaw rate), which is exact for
    constant acceleration and for constant turn rate. Jerk is the difference of consecutive a_k over
    their time spacing (3 dt / 4 for the first pair, dt after).

    Returns a_lon (N, T) m/s^2, yaw_rate (N, T) rad/s, jerk (N, T - 1) m/s^3, all float64.
    """
    p = pred_xy.to(torch.float64)
    s0 = init_state.to(torch.float64)
    pts = torch.cat([s0[:, None, 0:2], p], dim=1)  # (N, T + 1, 2)
    vel = torch.diff(pts, dim=1) / dt_s  # (N, T, 2) at t_{k-1/2}
    speed = torch.linalg.vector_norm(vel, dim=-1)  # (N, T)
    heading = torch.atan2(vel[..., 1], vel[..., 0])
    speeds = torch.cat([s0[:, 2:3], speed], dim=1)  # (N, T + 1): t0, t_{1/2}, t_{3/2}, ...
    headings = torch.cat([s0[:, 3:4], heading], dim=1)
    T = p.shape[1]
    gaps = torch.full((T,), dt_s, dtype=torch.float64, device=p.device)
    gaps[0] = dt_s / 2
    a_lon = torch.diff(speeds, dim=1) / gaps
    yaw = _wrap(torch.diff(headings, dim=1)) / gaps
    slow = (speeds[:, 1:] < MIN_SPEED_FOR_HEADING_MPS) | (speeds[:, :-1] < MIN_SPEED_FOR_HEADING_MPS)
    yaw = torch.where(slow, torch.zeros_like(yaw), yaw)
    # a_k sits midway between its two speeds: t = dt/4 for k = 1, (k - 1) dt after
    t_a = torch.arange(T, dtype=torch.float64, device=p.device) * dt_s
    t_a[0] = dt_s / 4
    jerk = torch.diff(a_lon, dim=1) / torch.diff(t_a)
    return a_lon, yaw, jerk


#: the first two implied accelerations / yaw rates use the observed state at t0 (the junction); the rest
#: come from predicted positions alone (within the predicted trajectory)
JUNCTION_STEPS = 2


def feasibility_flags(pred_xy: torch.Tensor, init_state: torch.Tensor, dt_s: float) -> dict[str, torch.Tensor]:
    """Per-window feasibility of predictions pred_xy (N, T, 2) from init_state (N, 4), measured two ways:

    * ``within``: the implied a_lon / yaw rate of the predicted trajectory itself (steps 1..T_f, the values
      computed from predicted positions only: k >= 3 of :func:`implied_kinematics`);
    * ``junction``: at the junction with the observed state (t0 -> step 1: the first two values, which
      compare the first predicted displacements with the speed and heading observed at t0). A prediction
      that is smooth but starts 0.5 m away from where the vehicle is fails only here.

    Returns (N,) tensors: bool ``a_within``, ``yaw_within``, ``a_junction``, ``yaw_junction``,
    ``infeasible`` (any of them), float64 ``abs_jerk`` (mean |jerk| within the trajectory, m/s^3),
    ``max_abs_a_lon`` (m/s^2), ``max_abs_yaw_rate`` (rad/s) over all steps.
    """
    a_lon, yaw, jerk = implied_kinematics(pred_xy, init_state, dt_s)
    j = JUNCTION_STEPS
    flags = {
        "a_within": (a_lon[:, j:].abs() > A_LON_MAX_MPS2).any(1),
        "yaw_within": (yaw[:, j:].abs() > YAW_RATE_MAX_RPS).any(1),
        "a_junction": (a_lon[:, :j].abs() > A_LON_MAX_MPS2).any(1),
        "yaw_junction": (yaw[:, :j].abs() > YAW_RATE_MAX_RPS).any(1),
    }
    flags["infeasible"] = torch.stack(list(flags.values())).any(0)
    within_jerk = jerk[:, j:]
    flags["abs_jerk"] = (within_jerk.abs().mean(1) if within_jerk.shape[1]
                         else torch.full((pred_xy.shape[0],), math.nan, dtype=torch.float64))
    flags["max_abs_a_lon"] = a_lon.abs().amax(1)
    flags["max_abs_yaw_rate"] = yaw.abs().amax(1)
    return flags


def feasibility(pred_xy: torch.Tensor, init_state: torch.Tensor, dt_s: float) -> dict[str, float]:
    """Feasibility of predictions pred_xy (N, T, 2) from init_state (N, 4) (:func:`feasibility_flags`).

    Returns {"infeasible_share": share of predictions with any step beyond a bound (either way),
    "within_infeasible_share", "junction_infeasible_share", "a_lon_exceed_share", "yaw_rate_exceed_share"
    (each bound on its own, either way), "mean_abs_jerk_mps3": mean |jerk| within the trajectories,
    "max_abs_a_lon_mps2", "max_abs_yaw_rate_rps"}.
    """
    keys = ("infeasible_share", "within_infeasible_share", "junction_infeasible_share", "a_lon_exceed_share",
            "yaw_rate_exceed_share", "mean_abs_jerk_mps3", "max_abs_a_lon_mps2", "max_abs_yaw_rate_rps")
    if pred_xy.shape[0] == 0:
        return dict.fromkeys(keys, math.nan)
    f = feasibility_flags(pred_xy, init_state, dt_s)

    def share(m: torch.Tensor) -> float:
        return float(m.double().mean())

    return dict(zip(keys, (
        share(f["infeasible"]), share(f["a_within"] | f["yaw_within"]), share(f["a_junction"] | f["yaw_junction"]),
        share(f["a_within"] | f["a_junction"]), share(f["yaw_within"] | f["yaw_junction"]),
        float(f["abs_jerk"].mean()), float(f["max_abs_a_lon"].max()), float(f["max_abs_yaw_rate"].max()),
    )))
