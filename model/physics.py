"""Physics baselines: constant velocity (CV), constant acceleration (CA), constant turn rate and
acceleration (CTRA), rolled out in closed form from the target's last observed state.

All functions work in the model's local frame (x along travel, y to the right, heading measured from x
towards y, so a positive yaw rate turns right). With that convention the usual planar kinematics
``dx/dt = v cos(psi), dy/dt = v sin(psi)`` hold unchanged.

Inputs per scenario (B scenarios): ``init_state`` (B, 4) = x_m, y_m, speed_mps, heading_rad at t0, and the
target's last history kinematics ``hist_kin[:, 0, -1]`` (B, 2) = a_lon_mps2, yaw_rate_rps. The rollout is
evaluated at t_k = k * dt_s, k = 1..T_f. Speed is clamped at >= 0: a decelerating vehicle stops at
t_stop = -v0 / a and stays there (no reversing), which is what a real vehicle does.
"""

from __future__ import annotations

import torch

from xtrack.model.base import ModelOutput, TrajectoryModel
from xtrack.model.batch import WindowBatch
from xtrack.model.constants import PHYSICS_BASELINES
from xtrack.model.masking import masked_mean

BASELINES: tuple[str, ...] = PHYSICS_BASELINES

# Below this |yaw rate| (rad/s) the closed CTRA form divides by ~0; use its first-order expansion in w
# instead (error ~ w^2 v t^3 / 6 < 1e-5 m over 5 s at highway speed).
_SMALL_W = 1e-4


def _times(t_fut: int, dt_s: float, like: torch.Tensor) -> torch.Tensor:
    """(T_f,) float64 seconds after t0: dt, 2 dt, ..., T_f dt."""
    return torch.arange(1, t_fut + 1, dtype=torch.float64, device=like.device) * dt_s


def ctra_rollout(
    init_state: torch.Tensor, a_lon: torch.Tensor, yaw_rate: torch.Tensor, t_fut: int, dt_s: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form CTRA positions and speeds.

    init_state (B, 4) x_m, y_m, speed_mps, heading_rad; a_lon (B,) m/s^2; yaw_rate (B,) rad/s.
    Returns xy (B, T_f, 2) float32 metres and speed (B, T_f) float32 m/s. CV is a_lon = yaw_rate = 0 and CA
    is yaw_rate = 0. Computed in float64 because the closed form subtracts terms of size v/w.
    """
    s = init_state.to(torch.float64)
    x0, y0, v0, psi0 = (s[:, i : i + 1] for i in range(4))  # each (B, 1)
    v0 = v0.clamp_min(0.0)
    a = a_lon.to(torch.float64)[:, None]
    w = yaw_rate.to(torch.float64)[:, None]
    t = _times(t_fut, dt_s, s)[None, :]  # (1, T_f)
    # time spent moving: stop when the speed reaches zero under deceleration
    t_stop = torch.where(a < 0, -v0 / a.clamp_max(-1e-12), torch.full_like(a, float("inf")))
    tm = torch.minimum(t, t_stop)  # (B, T_f)
    speed = (v0 + a * tm).clamp_min(0.0)

    small = w.abs() < _SMALL_W
    w_safe = torch.where(small, torch.ones_like(w), w)
    psi = psi0 + w_safe * tm
    # exact integral of (v0 + a t) (cos, sin)(psi0 + w t) from 0 to tm
    dx_turn = ((v0 + a * tm) * w_safe * torch.sin(psi) + a * torch.cos(psi)
               - v0 * w_safe * torch.sin(psi0) - a * torch.cos(psi0)) / w_safe**2
    dy_turn = ((-(v0 + a * tm)) * w_safe * torch.cos(psi) + a * torch.sin(psi)
               + v0 * w_safe * torch.cos(psi0) - a * torch.sin(psi0)) / w_safe**2
    # first order in w: along-track distance d, lateral offset w * q
    d = v0 * tm + 0.5 * a * tm**2
    q = 0.5 * v0 * tm**2 + a * tm**3 / 3.0
    dx_lin = d * torch.cos(psi0) - w * q * torch.sin(psi0)
    dy_lin = d * torch.sin(psi0) + w * q * torch.cos(psi0)
    dx = torch.where(small, dx_lin, dx_turn)
    dy = torch.where(small, dy_lin, dy_turn)
    xy = torch.stack([x0 + dx, y0 + dy], dim=-1)
    return xy.to(torch.float32), speed.to(torch.float32)


def last_kinematics(batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """The target's last observed (a_lon_mps2, yaw_rate_rps), each (B,)."""
    k = batch.hist_kin[:, 0, -1]  # (B, 2)
    return k[:, 0], k[:, 1]


def predict_baseline(kind: str, batch: WindowBatch) -> ModelOutput:
    """Roll out baseline ``kind`` (cv | ca | ctra) for every scenario of ``batch``.

    Returns ModelOutput with xy (B, T_f, 2) local metres and controls (B, T_f, 2) = the (a_lon, yaw rate)
    the baseline assumes (zero after a vehicle has stopped).
    """
    if kind not in BASELINES:
        raise ValueError(f"unknown physics baseline {kind!r}; expected one of {', '.join(BASELINES)}")
    a, w = last_kinematics(batch)
    if kind == "cv":
        a, w = torch.zeros_like(a), torch.zeros_like(w)
    elif kind == "ca":
        w = torch.zeros_like(w)
    xy, speed = ctra_rollout(batch.init_state, a, w, batch.t_fut, batch.dt_s)
    moving = (speed > 0).to(xy.dtype)  # (B, T_f)
    controls = torch.stack([a[:, None] * moving, w[:, None] * moving], dim=-1)
    return ModelOutput(xy=xy, controls=controls)


class PhysicsBaseline(TrajectoryModel):
    """A physics baseline behind the TrajectoryModel interface, so predict/evaluate treat it like a network.

    It has no parameters; ``fit_normalization`` is inherited and harmless. ``name`` is cv, ca or ctra.
    """

    def __init__(self, kind: str) -> None:
        super().__init__()
        if kind not in BASELINES:
            raise ValueError(f"unknown physics baseline {kind!r}; expected one of {', '.join(BASELINES)}")
        self.name = kind

    def forward(self, batch: WindowBatch) -> ModelOutput:
        return predict_baseline(self.name, batch)

    def loss(self, out: ModelOutput, batch: WindowBatch) -> tuple[torch.Tensor, dict[str, float]]:
        mse = masked_mean((out.xy - batch.fut_xy) ** 2, batch.fut_mask)
        return mse, {"mse_xy": float(mse)}
