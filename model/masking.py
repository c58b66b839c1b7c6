"""Reductions over future steps that honour ``WindowBatch.fut_mask`` (True where the future step exists).

The literature's sample set (``xtrack balance --protocol cslstm``) keeps windows whose track ends before the
horizon: their missing steps hold zeros and ``fut_mask`` False. Every loss and metric over future steps
reduces through these functions, so a missing step never counts.

``mask is None`` means every step exists (balanced windows): then each function computes exactly what the
plain reduction computes (the same torch call), so training and scores on such windows are bit-identical
to code that knows no mask.

Shapes: ``x`` has the batch in dim 0 and the future steps in dim ``step_dim``; ``mask`` is (B, T_f) bool.
"""

from __future__ import annotations

import torch


def _weights(x: torch.Tensor, mask: torch.Tensor, step_dim: int) -> torch.Tensor:
    """mask (B, T) as x's dtype, shaped to broadcast against x (batch dim 0, steps dim ``step_dim``)."""
    shape = [1] * x.dim()
    shape[0] = mask.shape[0]
    shape[step_dim] = mask.shape[1]
    return mask.reshape(shape).to(x.dtype)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None, dim=None, step_dim: int = 1) -> torch.Tensor:
    """Mean of ``x`` over ``dim`` (None: every element) counting only the elements of existing steps.

    mask None: ``x.mean()`` / ``x.mean(dim)``. Otherwise sum over the valid elements / their count (a
    reduction with no valid element gives 0, never NaN)."""
    if mask is None:
        return x.mean() if dim is None else x.mean(dim)
    w = _weights(x, mask, step_dim % x.dim())
    num = (x * w).sum() if dim is None else (x * w).sum(dim)
    den = w.expand_as(x).sum() if dim is None else w.expand_as(x).sum(dim)
    return num / den.clamp_min(1)


def last_step(x: torch.Tensor, mask: torch.Tensor | None, step_dim: int = 1) -> torch.Tensor:
    """``x`` at each window's last existing step (the step dim removed); mask None: ``x.select(step_dim, -1)``.
    A window without any existing step gives its last step."""
    if mask is None:
        return x.select(step_dim, -1)
    step_dim = step_dim % x.dim()
    T = mask.shape[1]
    last = T - 1 - torch.flip(mask, (1,)).to(torch.int64).argmax(1)  # (B,) index of the last True
    shape = [1] * x.dim()
    shape[0] = mask.shape[0]
    idx = last.reshape(shape).expand(*[s if d != step_dim else 1 for d, s in enumerate(x.shape)])
    return x.gather(step_dim, idx).squeeze(step_dim)
