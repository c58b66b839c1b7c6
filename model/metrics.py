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

Multi-modal (K modes per window with probabilities; a single-mode model is K = 1 with probability 1):
* minADE_K = mean over windows of the smallest ADE of any of its K modes; minFDE_K likewise with the FDE
  (each minimum taken on its own, the nuScenes convention); miss rate = share of windows whose minFDE_K
  exceeds ``MISS_THRESHOLD_M`` (2 m, final displacement).
* NLL = -log of the mixture density of the whole true trajectory, sum_k p_k prod_{t, axis} Laplace(truth |
  mode k's position, its scale), divided by T: nats per future position (models that give scales only).
* NLL(h) = -log of the mixture density of the true position at horizon h alone, sum_k p_k prod_axis
  Laplace (positions in metres): the per-step mixture the literature's tables report (CS-LSTM's
  ``maskedNLLTest`` marginalises over the maneuver modes at each step).
* Brier score of the maneuver probability: sum over the lateral classes of (p_c - [c is the truth])^2, in
  [0, 2] (models whose modes carry a maneuver: p_c = the summed probability of the modes of class c). Its
  reference is the constant forecast of the evaluated windows' own class frequencies f (climatology):
  any constant forecast q scores ||q - f||^2 + 1 - ||f||^2 on these windows, so f is the best one and
  beating it beats the training class frequencies too.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from xtrack.model.constants import A_LON_MAX_MPS2, MANEUVERS, YAW_RATE_MAX_RPS
from xtrack.model.masking import masked_mean

HORIZONS_S: tuple[int, ...] = (1, 2, 3, 4, 5)
#: a window is a miss when the final displacement of its best mode exceeds this (Argoverse's 2 m)
MISS_THRESHOLD_M = 2.0
#: equal-width probability bins of the reliability diagrams
RELIABILITY_BINS = 10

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


# ----------------------------------------------------------------------------------------------------
# The metric registry: every metric `xtrack evaluate` reports is one entry of METRICS. Adding a metric is
# adding an entry (its per-window values, how they aggregate, where it is shown); the report, its JSON,
# the markdown tables and the bootstrap intervals follow from it.
@dataclass
class EvalInputs:
    """What a metric sees of one model's predictions on N windows (T future steps, dt_s apart):
    pred_xy / true_xy (N, T, 2) float64 local m (pred_xy: the most likely mode); init_state (N, 4);
    maneuver (N,) int64 index into MANEUVERS. Shared intermediate results are computed once (cached
    properties)."""

    pred_xy: torch.Tensor
    true_xy: torch.Tensor
    init_state: torch.Tensor
    maneuver: torch.Tensor
    dt_s: float
    #: (N, L, S, H) attention weights of the model's L layers over the S slots (0 for invalid slots), if any
    attention: torch.Tensor | None = None
    #: (N, K, T, 2) every mode, most likely first (modes_xy[:, 0] = pred_xy); None = one mode, pred_xy
    modes_xy: torch.Tensor | None = None
    #: (N, K) mode probabilities (None: the one mode has probability 1)
    mode_prob: torch.Tensor | None = None
    #: (N, K, T, 2) Laplace scale of each mode's x / y, m, if the model gives scales
    modes_scale: torch.Tensor | None = None
    #: (N, C) probability of each lateral maneuver class, if the model gives one
    maneuver_prob: torch.Tensor | None = None
    #: (N, T) bool: the true future step exists (None: every step does)
    fut_mask: torch.Tensor | None = None

    @property
    def masked(self) -> bool:
        """Some steps may be missing: per-window values can be NaN (undefined) and aggregates skip them."""
        return self.fut_mask is not None

    def step_mean(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, ..., T) -> (N, ...) mean over the existing steps (the last dim)."""
        return masked_mean(x, self.fut_mask, -1, step_dim=-1)

    def final(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, ..., T) -> (N, ...) value at the last step; NaN for windows whose last step is missing."""
        if self.fut_mask is None:
            return x[..., -1]
        ok = self.fut_mask[:, -1].reshape(-1, *[1] * (x.dim() - 2))
        return torch.where(ok, x[..., -1], torch.nan)

    @functools.cached_property
    def err(self) -> torch.Tensor:
        """(N, T) Euclidean error, m."""
        return displacement_errors(self.pred_xy, self.true_xy)

    @functools.cached_property
    def feas(self) -> dict[str, torch.Tensor]:
        return feasibility_flags(self.pred_xy, self.init_state, self.dt_s)

    def at(self, horizon_s: float) -> torch.Tensor | None:
        """(N,) error at horizon ``horizon_s`` (None when the horizon lies beyond T; NaN for windows whose step
        at that horizon is missing)."""
        k = horizon_step(horizon_s, self.dt_s)
        if not 0 <= k < self.err.shape[1]:
            return None
        if self.fut_mask is None:
            return self.err[:, k]
        return torch.where(self.fut_mask[:, k], self.err[:, k], torch.nan)

    def subset(self, rows: torch.Tensor) -> EvalInputs:
        def sel(t):
            return None if t is None else t[rows]

        return EvalInputs(self.pred_xy[rows], self.true_xy[rows], self.init_state[rows], self.maneuver[rows],
                          self.dt_s, sel(self.attention), sel(self.modes_xy), sel(self.mode_prob),
                          sel(self.modes_scale), sel(self.maneuver_prob), sel(self.fut_mask))

    @property
    def n_modes(self) -> int:
        return 1 if self.modes_xy is None else self.modes_xy.shape[1]

    @functools.cached_property
    def mode_err(self) -> torch.Tensor:
        """(N, K, T) Euclidean error of every mode, m."""
        if self.modes_xy is None:
            return self.err[:, None]
        return displacement_errors(self.modes_xy, self.true_xy[:, None])

    @functools.cached_property
    def probs(self) -> torch.Tensor:
        """(N, K) mode probabilities (ones for a single-mode model)."""
        if self.mode_prob is None:
            return self.pred_xy.new_ones(self.pred_xy.shape[0], self.n_modes)
        return self.mode_prob

    def nll(self) -> torch.Tensor | None:
        """(N,) mixture negative log-likelihood of the true trajectory, nats per future position (module
        docstring); None without scales."""
        if self.modes_scale is None or self.modes_xy is None:
            return None
        b = self.modes_scale.double()
        e = (self.true_xy[:, None] - self.modes_xy).abs().double()
        if self.fut_mask is None:
            log_k = -(torch.log(2.0 * b) + e / b).sum((2, 3))  # (N, K) log density of the trajectory per mode
            n_pos = self.true_xy.shape[1]
        else:  # the density of the existing positions only
            w = self.fut_mask[:, None, :, None].double()
            log_k = -((torch.log(2.0 * b) + e / b) * w).sum((2, 3))
            n_pos = self.fut_mask.sum(1).double()
        log_p = torch.logsumexp(torch.log(self.probs.double().clamp_min(1e-300)) + log_k, 1)
        return -log_p / n_pos

    def nll_at(self, horizon_s: float) -> torch.Tensor | None:
        """(N,) mixture NLL of the true position at horizon ``horizon_s`` alone (nats, positions in m); None
        without scales or beyond T, NaN where that step is missing."""
        k = horizon_step(horizon_s, self.dt_s)
        if self.modes_scale is None or self.modes_xy is None or not 0 <= k < self.true_xy.shape[1]:
            return None
        b = self.modes_scale[:, :, k].double()  # (N, K, 2)
        e = (self.true_xy[:, None, k] - self.modes_xy[:, :, k]).abs().double()
        log_k = -(torch.log(2.0 * b) + e / b).sum(2)  # (N, K)
        v = -torch.logsumexp(torch.log(self.probs.double().clamp_min(1e-300)) + log_k, 1)
        return v if self.fut_mask is None else torch.where(self.fut_mask[:, k], v, torch.nan)

    def maneuver_onehot(self) -> torch.Tensor:
        n_cls = len(MANEUVERS)
        return torch.nn.functional.one_hot(self.maneuver, n_cls).double()

    def brier(self) -> torch.Tensor | None:
        """(N,) Brier score of the maneuver probability; None where the model gives none."""
        if self.maneuver_prob is None:
            return None
        return (self.maneuver_prob.double() - self.maneuver_onehot()).square().sum(1)

    def brier_climatology(self) -> torch.Tensor | None:
        """(N,) Brier score of the constant forecast of these windows' class frequencies (the reference;
        reported beside the models that give a maneuver probability)."""
        if self.maneuver_prob is None:
            return None
        y = self.maneuver_onehot()
        return (y.mean(0, keepdim=True) - y).square().sum(1)

    def attention_entropy(self, layer: int) -> torch.Tensor | None:
        """(M,) normalised entropy of layer ``layer`` (1-based) per window, mean over heads: 1 = uniform over
        the window's valid slots, 0 = all weight on one. Windows with fewer than 2 valid slots (nothing to
        choose between) are left out; None without attention or without that layer."""
        if self.attention is None or layer > self.attention.shape[1]:
            return None
        a = self.attention[:, layer - 1].double()  # (N, S, H)
        n_valid = (a > 0).sum(1)  # (N, H)
        ent = -(a * torch.log(a.clamp_min(1e-300))).sum(1)  # (N, H)
        norm = (ent / torch.log(n_valid.clamp_min(2).double())).mean(1)  # (N,)
        return norm[(n_valid >= 2).all(1)]


AGGREGATES = ("mean", "rms", "max")


@dataclass(frozen=True)
class Metric:
    """key: path in a model's metrics.json entry, e.g. ("rmse", "1s"). label: its markdown header.
    table: the metrics.md table it is shown in (``TABLES``). per_window(inputs) -> (N,) values (float or
    bool), or None where the metric does not apply. agg: "mean" (shares of bool values too), "rms"
    (sqrt of the mean of squares) or "max". per_maneuver: also reported per maneuver class.
    interval: a 95 % bootstrap interval is reported, and one for the paired difference to CV. digits:
    decimals in metrics.md."""

    key: tuple[str, ...]
    label: str
    table: str
    per_window: Callable[[EvalInputs], torch.Tensor | None]
    agg: str = "mean"
    per_maneuver: bool = False
    interval: bool = False
    digits: int = 3

    def __post_init__(self) -> None:
        if self.agg not in AGGREGATES:
            raise ValueError(f"metric {self.key}: agg {self.agg!r} not in {AGGREGATES}")
        if self.table not in TABLES:
            raise ValueError(f"metric {self.key}: unknown table {self.table!r}")

    @property
    def name(self) -> str:
        """Flat name, e.g. ``rmse_1s``."""
        return "_".join(self.key)


def aggregate(values: torch.Tensor, agg: str, skip_nan: bool = False) -> float:
    """One number from per-window values (N,) (NaN for N = 0). Booleans aggregate to a share. ``skip_nan``:
    windows where the metric is undefined (NaN: a missing future step) are left out."""
    if skip_nan:
        values = defined(values)
    if values.numel() == 0:
        return math.nan
    v = values.double()
    if agg == "mean":
        return float(v.mean())
    if agg == "rms":
        return float(v.square().mean().sqrt())
    return float(v.max())


def defined(values: torch.Tensor) -> torch.Tensor:
    """The values (N,) without the NaN ones (windows where the metric is undefined); unchanged when none is."""
    if values.dtype == torch.bool or not bool(torch.isnan(values).any()):
        return values
    return values[~torch.isnan(values)]


#: metrics.md tables: key -> (title, layout). "horizons": one row per metric, one column per model;
#: "maneuvers": one row per model, each metric overall and per maneuver; "models": one row per model.
TABLES: dict[str, tuple[str, str]] = {
    "A": ("RMSE (m) by prediction horizon", "horizons"),
    "B": ("ADE / FDE (m) overall and per maneuver", "maneuvers"),
    "C": ("physical feasibility of the predictions (within: the predicted trajectory itself, steps 1..T_f; "
          "junction: its start against the state observed at t0)", "models"),
    "E": ("attention over the neighbour slots: normalised entropy, mean over heads and windows with at "
          "least two valid slots (1 = uniform, 0 = one slot takes all)", "models"),
    "M": ("multi-modal: K modes, best-of-K displacement (min over a window's modes), miss rate (minFDE_K > "
          f"{MISS_THRESHOLD_M:g} m), mixture NLL of the truth (nats per position; models with scales), Brier "
          "score of the lateral maneuver probability and of the constant class-frequency forecast", "models"),
    "L": ("the literature's protocol: mixture NLL of the true position at each horizon (nats, positions in m; "
          "models with scales)", "horizons"),
}


def _miss(e: EvalInputs) -> torch.Tensor:
    """(N,) the window is a miss (bool; with missing steps float 0 / 1, NaN where the last step is missing)."""
    fde_k = e.final(e.mode_err).amin(1)
    miss = fde_k > MISS_THRESHOLD_M
    return miss if not e.masked else torch.where(torch.isnan(fde_k), torch.nan, miss.double())


def _horizon_metric(h: int) -> Metric:
    return Metric(("rmse", f"{h}s"), str(h), "A", lambda e, h=h: e.at(h), agg="rms", per_maneuver=True,
                  interval=h == HORIZONS_S[-1])


METRICS: tuple[Metric, ...] = (
    Metric(("ade",), "ADE", "B", lambda e: e.step_mean(e.err), per_maneuver=True, interval=True),
    Metric(("fde",), "FDE", "B", lambda e: e.final(e.err), per_maneuver=True, interval=True),
    *(_horizon_metric(h) for h in HORIZONS_S),
    Metric(("feasibility", "infeasible_share"), "infeasible share", "C", lambda e: e.feas["infeasible"]),
    Metric(("feasibility", "within_infeasible_share"), "infeasible within", "C",
           lambda e: e.feas["a_within"] | e.feas["yaw_within"]),
    Metric(("feasibility", "junction_infeasible_share"), "infeasible at junction", "C",
           lambda e: e.feas["a_junction"] | e.feas["yaw_junction"]),
    Metric(("feasibility", "a_lon_exceed_share"), "a_lon over bound", "C",
           lambda e: e.feas["a_within"] | e.feas["a_junction"]),
    Metric(("feasibility", "yaw_rate_exceed_share"), "yaw rate over bound", "C",
           lambda e: e.feas["yaw_within"] | e.feas["yaw_junction"]),
    Metric(("feasibility", "mean_abs_jerk_mps3"), "mean abs jerk within (m/s^3)", "C", lambda e: e.feas["abs_jerk"]),
    Metric(("feasibility", "max_abs_a_lon_mps2"), "max abs a_lon (m/s^2)", "C", lambda e: e.feas["max_abs_a_lon"],
           agg="max"),
    Metric(("feasibility", "max_abs_yaw_rate_rps"), "max abs yaw rate (rad/s)", "C",
           lambda e: e.feas["max_abs_yaw_rate"], agg="max"),
    Metric(("attention", "entropy_layer1"), "layer 1", "E", lambda e: e.attention_entropy(1)),
    Metric(("attention", "entropy_layer2"), "layer 2", "E", lambda e: e.attention_entropy(2)),
    Metric(("modes",), "K", "M", lambda e: torch.full((e.pred_xy.shape[0],), float(e.n_modes)), agg="max",
           digits=0),
    Metric(("min_ade",), "minADE_K", "M", lambda e: e.step_mean(e.mode_err).amin(1), per_maneuver=True),
    Metric(("min_fde",), "minFDE_K", "M", lambda e: e.final(e.mode_err).amin(1), per_maneuver=True, interval=True),
    Metric(("miss_rate",), f"miss rate ({MISS_THRESHOLD_M:g} m)", "M", lambda e: _miss(e), per_maneuver=True),
    Metric(("nll",), "NLL (nats/position)", "M", lambda e: e.nll()),
    Metric(("maneuver_brier",), "Brier (maneuver)", "M", lambda e: e.brier()),
    Metric(("maneuver_brier_climatology",), "Brier (class frequencies)", "M", lambda e: e.brier_climatology()),
    *(Metric(("nll_at", f"{h}s"), f"NLL {h}", "L", lambda e, h=h: e.nll_at(h)) for h in HORIZONS_S),
)


def reliability(prob: torch.Tensor, outcome: torch.Tensor, bins: int = RELIABILITY_BINS) -> dict:
    """Reliability diagram data of probabilities prob (M,) for events outcome (M,) bool: per equal-width bin
    {"n": count, "predicted": mean probability, "observed": frequency of the event} (None for empty bins)
    and the expected calibration error "ece" = sum_bins n / M |predicted - observed|."""
    p, y = prob.double().flatten(), outcome.double().flatten()
    idx = (p * bins).long().clamp(0, bins - 1)
    n = torch.bincount(idx, minlength=bins).double()
    sp = torch.bincount(idx, weights=p, minlength=bins)
    sy = torch.bincount(idx, weights=y, minlength=bins)
    keep = n > 0
    pred = torch.where(keep, sp / n.clamp_min(1), torch.nan)
    obs = torch.where(keep, sy / n.clamp_min(1), torch.nan)
    ece = float(((pred - obs).abs() * n)[keep].sum() / max(p.numel(), 1)) if p.numel() else math.nan
    return {"bins": bins, "n": n.long().tolist(), "predicted": [None if not k else float(v) for k, v in zip(keep, pred)],
            "observed": [None if not k else float(v) for k, v in zip(keep, obs)], "ece": ece}


def reliabilities(inputs: EvalInputs) -> dict:
    """{"maneuver": reliability of the maneuver probabilities (every window and class, one against the
    rest), "modes": reliability of the mode probabilities for the event "this mode has the window's
    smallest ADE"}, each only where the model gives them (maneuver probabilities; K > 1 modes)."""
    out = {}
    if inputs.maneuver_prob is not None:
        out["maneuver"] = reliability(inputs.maneuver_prob, inputs.maneuver_onehot() > 0.5)
    if inputs.n_modes > 1:
        ade_k = inputs.step_mean(inputs.mode_err)  # (N, K)
        best = torch.nn.functional.one_hot(ade_k.argmin(1), inputs.n_modes) > 0
        out["modes"] = reliability(inputs.probs, best)
    return out


def per_window_values(inputs: EvalInputs, metrics: tuple[Metric, ...] = METRICS) -> dict[str, torch.Tensor]:
    """{metric name: (N,) values} of every metric that applies to ``inputs``."""
    out = {}
    for m in metrics:
        v = m.per_window(inputs)
        if v is not None:
            out[m.name] = v
    return out


# ----------------------------------------------------------------------------------------------------
# Bootstrap intervals: resample windows with replacement (seeded), recompute the aggregate. The method is
# scipy.stats.bootstrap(method="percentile")'s, to float rounding on the same resamples
# (tests/test_metrics.py); kept by hand because scipy draws with numpy's generator, and every published
# interval was drawn with torch's: switching would move them by Monte-Carlo noise (up to ~6 % of a width).
BOOTSTRAP_SAMPLES = 2000


def bootstrap_indices(n: int, seed: int, samples: int = BOOTSTRAP_SAMPLES) -> torch.Tensor:
    """(samples, n) int64 resampled window indices, a function of (n, seed) only."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, n, (samples, n), generator=g)


def _agg_rows(values: torch.Tensor, idx: torch.Tensor, agg: str) -> torch.Tensor:
    v = values.double()[idx]  # (samples, n)
    if agg == "mean":
        return v.mean(1)
    if agg == "rms":
        return v.square().mean(1).sqrt()
    return v.amax(1)


def bootstrap_interval(values: torch.Tensor, agg: str = "mean", seed: int = 0, level: float = 0.95,
                       samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float]:
    """Percentile bootstrap interval of ``aggregate(values, agg)`` over windows (values (N,))."""
    if values.numel() == 0:
        return math.nan, math.nan
    stats = _agg_rows(values, bootstrap_indices(values.numel(), seed, samples), agg)
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    lo, hi = torch.quantile(stats, q).tolist()
    return lo, hi


def paired_interval(values: torch.Tensor, reference: torch.Tensor, agg: str = "mean", seed: int = 0,
                    level: float = 0.95, samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float, float]:
    """(difference, lo, hi): ``aggregate(values) - aggregate(reference)`` on the same N windows and its
    percentile bootstrap interval, both resampled with the same indices (a paired comparison: the
    window-to-window variation common to both cancels). A model against itself gives exactly (0, 0, 0)."""
    if values.numel() == 0:
        return math.nan, math.nan, math.nan
    idx = bootstrap_indices(values.numel(), seed, samples)
    d = _agg_rows(values, idx, agg) - _agg_rows(reference, idx, agg)
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    lo, hi = torch.quantile(d, q).tolist()
    return aggregate(values, agg) - aggregate(reference, agg), lo, hi
