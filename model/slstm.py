"""sLSTM (scalar-memory xLSTM cell, Beck et al. 2024) with head-wise block-diagonal memory mixing.

Per step t, with pre-activations  g~_t = W x_t + b + R h_{t-1}  for the gates g in (z, i, f, o), where R is
block-diagonal over ``num_heads`` heads (each head of size d_h mixes only its own hidden units):

    z_t = tanh(z~)                              cell input
    log i_t = i~                                exponential input gate
    log f_t = logsigmoid(f~)  ("sigmoid")  or  f~  ("exp")
    m_t = max(log f_t + m_{t-1}, log i_t)       log-space stabiliser
    i'_t = exp(log i_t - m_t),  f'_t = exp(log f_t + m_{t-1} - m_t)
    c_t = f'_t c_{t-1} + i'_t z_t,  n_t = f'_t n_{t-1} + i'_t
    h_t = sigmoid(o~) * c_t / n_t

The state starts at c_0 = n_0 = h_0 = 0. Because c_0 = n_0 = 0 the first step does not depend on m_0; as in
the reference xLSTM implementation the first step uses m_1 = log i_1 (so i'_1 = 1, n_1 = 1). From then on
max(i', f') = 1 at every step, hence n_t >= 1 and h never divides by ~0, and every exp() argument is <= 0:
the cell stays finite for arbitrarily large pre-activations.

Two exactly equivalent formulations (``formulation``), both tested against a literal implementation:
    "stabilised": the equations above, states c, n, m.
    "normalised" (default, fewer ops per step): tracks q_t = c_t / n_t and l_t = m_t + log n_t instead,
        lam_t = f'_t n_{t-1} / n_t = sigmoid(log f_t + l_{t-1} - log i_t),  q_t = lam_t q_{t-1} + (1 - lam_t) z_t,
        l_t = logaddexp(log f_t + l_{t-1}, log i_t),  h_t = sigmoid(o~) * q_t.
    The stabiliser cancels out of q (c and n share it); logaddexp and sigmoid are stable for any input.

Speed layout: the input projection for all gates and all steps is one matmul, (B, T, F) -> (T, NH, B, 4 d_h);
the state is kept head-major (NH, B, d_h) so the recurrent update is one ``torch.baddbmm`` per step over
(NH, d_h, 4 d_h) that also adds the precomputed input part. No per-head Python loop.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

FORGET_GATES = ("sigmoid", "exp")
FORMULATIONS = ("normalised", "stabilised")


class SLSTM(nn.Module):
    """One sLSTM layer.

    forward(x, steps=None, sequence=True):
        x: (B, T, input_size), or (B, 1, input_size) together with ``steps`` = T to feed the same input at
           every step (the decoder's repeated context; its projection is then computed once).
        returns (h_seq (B, T, hidden_size) or None when ``sequence`` is False, h_last (B, hidden_size)).

    Parameters (gate order z, i, f, o inside each head):
        w_in:  (input_size, NH * 4 * d_h), b_in: (NH * 4 * d_h)   input projection, head-major columns
        r:     (NH, d_h, 4 * d_h)                                  block-diagonal recurrent matrices R_z,i,f,o
    """

    def __init__(self, input_size: int, hidden_size: int, num_heads: int = 4, forget_gate: str = "sigmoid",
                 formulation: str = "normalised"):
        super().__init__()
        if hidden_size % num_heads:
            raise ValueError(f"hidden_size {hidden_size} is not divisible by num_heads {num_heads}")
        if forget_gate not in FORGET_GATES:
            raise ValueError(f"forget_gate {forget_gate!r}: expected one of {FORGET_GATES}")
        self.input_size = input_size
        self.hidden_size = hidden_size
        self.num_heads = num_heads
        self.head_size = hidden_size // num_heads
        self.forget_gate = forget_gate
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation {formulation!r}: expected one of {FORMULATIONS}")
        self.formulation = formulation
        nh, dh = num_heads, self.head_size
        self.w_in = nn.Parameter(torch.empty(input_size, nh * 4 * dh))
        self.b_in = nn.Parameter(torch.zeros(nh * 4 * dh))
        self.r = nn.Parameter(torch.empty(nh, dh, 4 * dh))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.input_size)
        nn.init.uniform_(self.w_in, -bound, bound)
        nn.init.uniform_(self.r, -1.0 / math.sqrt(self.head_size), 1.0 / math.sqrt(self.head_size))
        with torch.no_grad():
            b = self.b_in.view(self.num_heads, 4, self.head_size)
            b.zero_()
            # Start with a remembering forget gate (as xLSTM does): f~ ~ 3..6 -> f close to 1.
            b[:, 2] = torch.linspace(3.0, 6.0, self.head_size)

    def gate_weights(self) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per gate name: (W (input_size, NH, d_h), b (NH, d_h), R (NH, d_h, d_h)) — a plain view for tests."""
        nh, dh = self.num_heads, self.head_size
        w = self.w_in.view(self.input_size, nh, 4, dh)
        b = self.b_in.view(nh, 4, dh)
        r = self.r.view(nh, dh, 4, dh)
        return {g: (w[:, :, k], b[:, k], r[:, :, k]) for k, g in enumerate("zifo")}

    #: from this many rows on, no-grad forward passes use :meth:`_fused_inference` (measured faster)
    FUSED_MIN_BATCH = 256

    def forward(self, x: torch.Tensor, steps: int | None = None,
                sequence: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
        B, T_in, _ = x.shape
        nh, dh = self.num_heads, self.head_size
        if (steps is None and not torch.is_grad_enabled() and self.formulation == "normalised"
                and B >= self.FUSED_MIN_BATCH and x.dtype == self.w_in.dtype
                and not torch.is_autocast_enabled(x.device.type)):
            # the fused path writes into preallocated buffers (out=), which autocast does not cast: under
            # autocast, or for inputs of another dtype than the weights, the general path below runs instead
            return self._fused_inference(x, sequence)
        T = T_in if steps is None else steps
        if steps is not None and T_in != 1:
            raise ValueError("steps= needs an input of shape (B, 1, F)")
        # One matmul for every gate, head and step, time-major: (T_in, B, NH, 4*dh). Transposing the narrow
        # input (F columns) is much cheaper than permuting the 4H-wide projection.
        xt = x.transpose(0, 1).reshape(T_in * B, -1)
        wx = torch.addmm(self.b_in, xt, self.w_in).view(T_in, B, nh, 4 * dh)
        # (NH, B, 4*dh) views per step; unbind once (indexing wx[t] per step makes autograd zero-fill a
        # full-size gradient per step).
        wx_t = [w.transpose(0, 1) for w in wx.unbind(0)]
        sig_forget = self.forget_gate == "sigmoid"
        stabilised = self.formulation == "stabilised"
        r = self.r
        hs = []
        # First step: h_0 = 0 so there is no recurrent term; m_1 = log i_1, i' = 1, c_1 = z_1, n_1 = 1.
        z, i_t, _, o = self._gates(wx_t[0])
        c = torch.tanh(z)  # normalised form: c holds q = c / n, and m holds l = m + log n
        m = i_t
        n = torch.ones_like(c)
        h = torch.sigmoid(o) * c
        hs.append(h)
        for t in range(1, T):
            z, i_t, f_t, o = self._gates(torch.baddbmm(wx_t[t if steps is None else 0], h, r))
            logf_m = (F.logsigmoid(f_t) if sig_forget else f_t) + m  # log f_t + m_{t-1}
            if stabilised:
                # m_t = max(log f + m, log i) as log i + relu(d): relu's backward is one cheap op where
                # torch.maximum's handles ties in several. i' = exp(-relu(d)), f' = exp(d - relu(d)).
                d = logf_m - i_t
                rd = torch.relu(d)
                m = i_t + rd
                i_p = torch.exp(-rd)
                f_p = torch.exp(d - rd)
                c = torch.addcmul(f_p * c, i_p, torch.tanh(z))
                n = torch.addcmul(i_p, f_p, n)
                h = torch.sigmoid(o) * (c / n)
            else:
                # tracks q = c / n and l = m + log n: the same h as above in 9 instead of 16 ops
                c, m = _normalised_update(z, i_t, logf_m, c)
                h = torch.sigmoid(o) * c
            if sequence:
                hs.append(h)
        return _pack(hs, h, sequence)

    def _gates(self, pre: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(NH, B, 4*dh) -> z, i, f, o each (NH, B, dh) and contiguous: one copy here is cheaper than running
        the transcendental ops (and their backward) on strided slices."""
        nh, b = pre.shape[:2]
        g = pre.view(nh, b, 4, self.head_size).permute(2, 0, 1, 3)
        if g.dtype in (torch.bfloat16, torch.float16):
            # under autocast the matmuls give bf16 / fp16; the exponential gating and the log-space state
            # (l = m + log n grows with every step) need float32, so the gates are promoted in the same copy
            return g.to(torch.float32, memory_format=torch.contiguous_format).unbind(0)
        return g.contiguous().unbind(0)

    def _fused_inference(self, x: torch.Tensor, sequence: bool) -> tuple[torch.Tensor | None, torch.Tensor]:
        """No-grad forward with the input projection fused into the per-step recurrent matmul.

        The training path materialises the whole projection (B*T, 4H) up front; at inference batch sizes
        that tensor (~112 MB for 1024 scenarios) makes the pass memory-bound. Here each step multiplies
        [x_t ; h_{t-1}] (NH, B, F + d_h) by the stacked per-head weights [W ; R] (NH, F + d_h, 4 d_h) in one
        ``baddbmm`` into a reused buffer that stays in cache. Same equations as the "normalised" path (tested
        equal to 1e-5); measured 62 vs 99 ms for 6,847 rows x 16 steps.
        """
        B, T, f_in = x.shape
        nh, dh = self.num_heads, self.head_size
        wr = torch.cat((self.w_in.view(f_in, nh, 4 * dh).permute(1, 0, 2), self.r), 1).contiguous()
        bias = self.b_in.view(nh, 1, 4 * dh)
        xt = x.transpose(0, 1).contiguous()  # (T, B, F)
        a = x.new_zeros(nh, B, f_in + dh)  # [x_t ; h_{t-1}] per head
        out = x.new_empty(nh, B, 4 * dh)
        sig_forget = self.forget_gate == "sigmoid"
        hs = []
        h = x.new_zeros(nh, B, dh)
        for t in range(T):
            a[:, :, :f_in] = xt[t]
            if t == 0:  # h_0 = 0: no recurrent term
                torch.baddbmm(bias, a[:, :, :f_in], wr[:, :f_in], out=out)
            else:
                a[:, :, f_in:] = h
                torch.baddbmm(bias, a, wr, out=out)
            z, i_t, f_t, o = out.view(nh, B, 4, dh).permute(2, 0, 1, 3).contiguous().unbind(0)
            if t == 0:
                c = torch.tanh(z)
                m = i_t
            else:
                logf_m = (F.logsigmoid(f_t) if sig_forget else f_t) + m
                c, m = _normalised_update(z, i_t, logf_m, c)
            h = torch.sigmoid(o) * c
            if sequence:
                hs.append(h)
        return _pack(hs, h, sequence)


def _normalised_update(z: torch.Tensor, log_i: torch.Tensor, logf_m: torch.Tensor,
                       q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One "normalised" step: q_t = lam q_{t-1} + (1 - lam) tanh(z) with lam = f' n_{t-1} / n_t =
    sigmoid(log f + l_{t-1} - log i), and l_t = logaddexp(log f + l_{t-1}, log i). All (NH, B, d_h);
    ``logf_m`` is log f_t + l_{t-1}. Returns (q_t, l_t)."""
    lam = torch.sigmoid(logf_m - log_i)
    return torch.lerp(torch.tanh(z), q, lam), torch.logaddexp(logf_m, log_i)


def _pack(hs: list[torch.Tensor], h: torch.Tensor, sequence: bool) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Head-major hidden states -> (h_seq (B, T, H) or None, h_last (B, H))."""
    nh, b, dh = h.shape
    h_last = h.transpose(0, 1).reshape(b, nh * dh)
    if not sequence:
        return None, h_last
    return torch.stack(hs, 2).permute(1, 2, 0, 3).reshape(b, len(hs), nh * dh), h_last
