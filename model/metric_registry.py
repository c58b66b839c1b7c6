"""The metric registry: every metric ``xtrack evaluate`` reports is one entry of :data:`METRICS`, computed
per window from :class:`EvalInputs`. Adding a metric is adding an entry (its per-window values, how they
aggregate, where it is shown); the report, its JSON, the markdown tables and the bootstrap intervals
(``model.intervals``) follow from it. The displacement and feasibility metrics themselves live in
``model.metrics``.

Shapes: N windows, K modes, T future steps spaced ``dt_s`` seconds, L attention layers, S slots, H heads.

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

from xtrack.model.constants import MANEUVERS
from xtrack.model.intervals import AGGREGATES
from xtrack.model.masking import masked_mean
from xtrack.model.metrics import HORIZONS_S, displacement_errors, feasibility_flags, horizon_step

#: a window is a miss when the final displacement of its best mode exceeds this (Argoverse's 2 m)
MISS_THRESHOLD_M = 2.0
#: equal-width probability bins of the reliability diagrams
RELIABILITY_BINS = 10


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
