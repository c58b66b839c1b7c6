"""Kinematic layer of X-TRACK: bounded controls (a_lon, yaw rate) -> non-holonomic rollout -> positions.

Controls are squashed smoothly into the paper's feasibility bounds, ``bound * tanh(u / bound)`` (identity
near 0, slope 1, never beyond +-bound), with bounds ``constants.A_LON_MAX_MPS2`` and ``constants.YAW_RATE_MAX_RPS``.

Rollout (the paper's second-order update), for k = 1..T_f with state (x, y, v, psi) at k-1:
    x_k = x + v cos(psi) dt + (a_k cos(psi) - psi_dot_k v sin(psi)) dt^2 / 2
    y_k = y + v sin(psi) dt + (a_k sin(psi) + psi_dot_k v cos(psi)) dt^2 / 2
    v_k = v + a_k dt,   psi_k = psi + psi_dot_k dt
computed without a loop over steps: v and psi are cumulative sums of the controls, the position increments
depend only on the state at k-1 (an exclusive cumsum), so positions are a cumulative sum of increments.
Local frame: psi measured from x towards y, so a positive yaw rate turns towards +y (right of travel).
"""

from __future__ import annotations

import torch
from torch import nn

from xtrack.model.constants import A_LON_MAX_MPS2, YAW_RATE_MAX_RPS


def bound_controls(u: torch.Tensor) -> torch.Tensor:
    """u: (..., 2) raw (a_lon m/s^2, yaw rate rad/s) -> same shape, smoothly bounded to the schema limits."""
    lim = u.new_tensor([A_LON_MAX_MPS2, YAW_RATE_MAX_RPS])
    return lim * torch.tanh(u / lim)


def rollout(controls: torch.Tensor, init_state: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrate controls (no bounding here).

    controls: (B, T_f, 2) a_lon m/s^2, yaw rate rad/s applied over each step.
    init_state: (B, 4) x m, y m, speed m/s, heading rad (local) at t0.
    returns xy (B, T_f, 2) m at steps 1..T_f, states (B, T_f, 2) speed m/s and heading rad at steps 1..T_f.

    The update above regrouped, with P = v dt + a dt^2 / 2 and Q = psi_dot v dt^2 / 2 (the state at k-1):
    dx = cos(psi) P - sin(psi) Q, dy = sin(psi) P + cos(psi) Q; speed and heading are one cumulative sum
    of both controls. About half the element-wise ops of the term-by-term form (what a batch-1 forward
    pass spends here is per-op overhead); the same values to float rounding.
    """
    a, w = controls.unbind(-1)  # (B, T_f)
    states = init_state[:, None, 2:] + torch.cumsum(controls, 1) * dt  # (B, T_f, 2): v_k, psi_k
    v_prev, psi_prev = (states - controls * dt).unbind(-1)  # the state at k-1: exclusive cumsum, no concat
    cos, sin = torch.cos(psi_prev), torch.sin(psi_prev)
    half_dt2 = 0.5 * dt * dt
    p = torch.add(v_prev * dt, a, alpha=half_dt2)
    q = w * v_prev * half_dt2
    d = torch.stack((torch.addcmul(cos * p, sin, q, value=-1.0), torch.addcmul(sin * p, cos, q)), -1)
    return init_state[:, None, :2] + torch.cumsum(d, 1), states


class KinematicLayer(nn.Module):
    """forward(u (B, T_f, 2) raw controls, init_state (B, 4), dt s) ->
    (xy (B, T_f, 2) m, states (B, T_f, 2) speed/heading, controls (B, T_f, 2) the bounded controls used).

    ``float64``: integrate in double precision and return the input dtype. A float32 cumulative sum of
    25 steps of ~6 m drifts by ~1e-5 m from the exact sum; in float64 zero controls reproduce constant
    velocity to the float32 rounding of the result (the cost is negligible next to the networks)."""

    def __init__(self, float64: bool = False):
        super().__init__()
        self.float64 = float64

    def forward(self, u: torch.Tensor, init_state: torch.Tensor, dt: float):
        if u.dtype in (torch.bfloat16, torch.float16):
            # mixed precision: the head's controls arrive in bf16 / fp16 under autocast; positions of ~100 m
            # need at least float32 (bf16 resolves ~0.5 m there), so the rollout runs outside autocast
            with torch.autocast(u.device.type, enabled=False):
                return self.forward(u.float(), init_state.float(), dt)
        controls = bound_controls(u)
        if self.float64:
            xy, states = rollout(controls.double(), init_state.double(), dt)
            return xy.to(u.dtype), states.to(u.dtype), controls
        xy, states = rollout(controls, init_state, dt)
        return xy, states, controls
