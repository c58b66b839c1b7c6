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

Computed in an exactly equivalent "normalised" form with fewer ops per step (tested against a literal
implementation of the equations above, states c, n, m): it tracks q_t = c_t / n_t and l_t = m_t + log n_t,
    lam_t = f'_t n_{t-1} / n_t = sigmoid(log f_t + l_{t-1} - log i_t),  q_t = lam_t q_{t-1} + (1 - lam_t) z_t,
    l_t = logaddexp(log f_t + l_{t-1}, log i_t),  h_t = sigmoid(o~) * q_t.
The stabiliser cancels out of q (c and n share it); logaddexp and sigmoid are stable for any input.

Speed layout: the input projection for all gates and all steps is one matmul; the state is kept head-major
(NH, B, d_h) so the recurrent update is one ``torch.baddbmm`` per step over (NH, d_h, 4 d_h) that also adds
the precomputed input part. No per-head Python loop. Three paths compute the "normalised" form (tested
equal to each other and to a literal per-head implementation):
    * training on CPUs (gradients on): :class:`_NormalisedCPU`, a hand-written backward pass (one batched
      matmul per weight gradient over all steps, ~20 element-wise ops per step instead of autograd's ~11
      nodes) and the cell input's tanh as 2 sigmoid(2z) - 1 (one sigmoid call for z and o);
    * no-grad batches of >= ``FUSED_MIN_BATCH`` rows: :meth:`SLSTM._fused_inference`;
    * everything else (small no-grad batches, autocast, GPUs, other dtypes): :meth:`SLSTM._general`, plain
      autograd ops.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

FORGET_GATES = ("sigmoid", "exp")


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

    def __init__(self, input_size: int, hidden_size: int, num_heads: int = 4, forget_gate: str = "sigmoid"):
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
        if steps is not None and T_in != 1:
            raise ValueError("steps= needs an input of shape (B, 1, F)")
        if x.device.type == "cpu" and x.dtype == self.w_in.dtype and not torch.is_autocast_enabled("cpu"):
            # the fast paths write into preallocated buffers (out=), which autocast does not cast: under
            # autocast, for inputs of another dtype than the weights and on GPUs, the general path runs
            if torch.is_grad_enabled():
                seq, last = _NormalisedCPU.apply(x, self.w_in, self.b_in, self.r, self.num_heads,
                                                 self.forget_gate == "sigmoid", T_in if steps is None else steps,
                                                 sequence)
                return (seq if sequence else None), last
            if steps is None and B >= self.FUSED_MIN_BATCH:
                return self._fused_inference(x, sequence)
        # (small no-grad batches too: with a few rows per step the op count, not the kernels, sets the time,
        # and the general path has the fewest ops)
        return self._general(x, steps, sequence)

    def _general(self, x: torch.Tensor, steps: int | None, sequence: bool):
        """The normalised form in plain autograd ops (any device and dtype, autocast): the reference the fast
        paths are tested against."""
        B, T_in, _ = x.shape
        nh, dh = self.num_heads, self.head_size
        T = T_in if steps is None else steps
        # One matmul for every gate, head and step, time-major: (T_in, B, NH, 4*dh). Transposing the narrow
        # input (F columns) is much cheaper than permuting the 4H-wide projection.
        xt = x.transpose(0, 1).reshape(T_in * B, -1)
        wx = torch.addmm(self.b_in, xt, self.w_in).view(T_in, B, nh, 4 * dh)
        # (NH, B, 4*dh) views per step; unbind once (indexing wx[t] per step makes autograd zero-fill a
        # full-size gradient per step).
        wx_t = [w.transpose(0, 1) for w in wx.unbind(0)]
        sig_forget = self.forget_gate == "sigmoid"
        r = self.r
        hs = []
        # First step: h_0 = 0 so there is no recurrent term; m_1 = log i_1, i' = 1, c_1 = z_1, n_1 = 1.
        z, i_t, _, o = self._gates(wx_t[0])
        c = torch.tanh(z)  # c holds q = c / n, and m holds l = m + log n
        m = i_t
        h = torch.sigmoid(o) * c
        hs.append(h)
        for t in range(1, T):
            z, i_t, f_t, o = self._gates(torch.baddbmm(wx_t[t if steps is None else 0], h, r))
            logf_m = (F.logsigmoid(f_t) if sig_forget else f_t) + m  # log f_t + m_{t-1}
            # tracks q = c / n and l = m + log n: the h of the equations in 9 instead of 16 ops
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
        ``baddbmm`` into a reused buffer that stays in cache. Same equations and gate layout as
        :class:`_NormalisedCPU` (tested equal to the general path to 1e-5); measured 62 vs 99 ms for 6,847
        rows x 16 steps against the up-front projection.
        """
        B, T, f_in = x.shape
        nh, dh = self.num_heads, self.head_size
        w, b, r = _internal_weights(self.w_in, self.b_in, self.r, nh)
        wr = torch.cat((w, r), 1)  # (NH, F + dh, 4 dh)
        xt = x.transpose(0, 1).contiguous()  # (T, B, F)
        a = x.new_zeros(nh, B, f_in + dh)  # [x_t ; h_{t-1}] per head
        out = x.new_empty(nh, B, 4 * dh)
        sig_forget = self.forget_gate == "sigmoid"
        hs = []
        h = q = lg = None
        for t in range(T):
            a[:, :, :f_in] = xt[t]
            if t == 0:  # h_0 = 0: no recurrent term
                torch.baddbmm(b, a[:, :, :f_in], wr[:, :f_in], out=out)
            else:
                a[:, :, f_in:] = h
                torch.baddbmm(b, a, wr, out=out)
            pre = out
            h, q, lg = _step(pre, q, lg, sig_forget)[:3]
            if sequence:
                hs.append(h)
        return _pack(hs, h, sequence)


#: Internal gate layout of the fast paths, per head: (i, f, 2z, o) instead of the parameters' (z, i, f, o):
#: the cell input's tanh is computed as tanh(z) = 2 sigmoid(2z) - 1, so one sigmoid call covers z and o
#: (torch's tanh is several times slower than its sigmoid on CPUs); the factor 2 lives in the internal
#: copy of the weights. Position k holds parameter gate _ORDER[k]; parameter gate g sits at _INVERSE[g].
_ORDER = (1, 2, 0, 3)
_INVERSE = (2, 0, 1, 3)
_SCALE = (1.0, 1.0, 2.0, 1.0)


def _internal_weights(w_in: torch.Tensor, b_in: torch.Tensor, r: torch.Tensor, nh: int):
    """Parameters -> internal layout: W (NH, F, 4 dh), bias (NH, 1, 4 dh), R (NH, dh, 4 dh)."""
    f_in = w_in.shape[0]
    dh = r.shape[1]
    order = torch.tensor(_ORDER, device=w_in.device)
    scale = w_in.new_tensor(_SCALE).view(4, 1)
    w = (w_in.view(f_in, nh, 4, dh).index_select(2, order) * scale).permute(1, 0, 2, 3).reshape(nh, f_in, 4 * dh)
    b = (b_in.view(nh, 4, dh).index_select(1, order) * scale).view(nh, 1, 4 * dh)
    rr = (r.view(nh, dh, 4, dh).index_select(2, order) * scale).view(nh, dh, 4 * dh)
    return w, b, rr


def _to_parameter_layout(g: torch.Tensor, gate_dim: int) -> torch.Tensor:
    """A gradient in the internal gate layout (gate axis ``gate_dim`` of size 4) -> the parameters'."""
    shape = [1] * g.ndim
    shape[gate_dim] = 4
    return (g * g.new_tensor(_SCALE).view(shape)).index_select(gate_dim, torch.tensor(_INVERSE, device=g.device))


def _step(pre: torch.Tensor, q: torch.Tensor | None, lg: torch.Tensor | None, sig_forget: bool):
    """One "normalised" step from the pre-activations ``pre`` (NH, B, 4 dh) in the internal layout (i, f,
    2z, o). q, lg: the previous q_t and l_t (None at the first step: c_0 = n_0 = 0, so q_1 = tanh z_1,
    l_1 = log i_1). Returns (h, q, l, gates (4, NH, B, dh) gate-major, sigmoid(2z, o) (2, NH, B, dh),
    tanh z, lambda or None), the others (NH, B, dh).

    The gates are copied gate-major first: torch's transcendental CPU kernels are vectorised for contiguous
    operands only (on strided slices of ``pre`` they run several times slower than the copy costs)."""
    nh, b, d = pre.shape
    g = pre.view(nh, b, 4, d // 4).permute(2, 0, 1, 3).contiguous()
    szo = torch.sigmoid(g[2:])
    sz, so = szo[0], szo[1]
    tz = torch.mul(sz, 2.0).sub_(1.0)
    if q is None:
        q, lg, lam = tz, g[0], None
    else:
        a = (F.logsigmoid(g[1]) if sig_forget else g[1]) + lg  # log f_t + l_{t-1}
        lam = torch.sigmoid(a - g[0])  # f' n_{t-1} / n_t
        q = torch.lerp(tz, q, lam)
        lg = torch.logaddexp(a, g[0])
    return so * q, q, lg, g, szo, tz, lam


class _NormalisedCPU(torch.autograd.Function):
    """The "normalised" sLSTM over a whole sequence with a hand-written backward pass (CPU, float).

    forward(x (B, T_in, F), w_in, b_in, r, num_heads, sigmoid forget gate, steps T, sequence) ->
    (h_seq (B, T, H) (empty when not ``sequence``), h_last (B, H)); T_in is T or 1 (repeated input).

    Autograd would record ~11 nodes per step and zero-fill / accumulate gradients node by node; here the
    forward keeps the few activations the backward needs (per step: the gates, sigmoid(2z, o),
    tanh z, lambda, q, h), the backward walks the steps once with ~20 element-wise ops each, and the
    weight gradients are one batched matmul each over all steps (dR from every h_{t-1} and dpre_t at once,
    dW from the inputs and every dpre_t). Gradients equal autograd's through :meth:`SLSTM._general` (tested
    to float rounding, and with ``gradcheck`` in float64).
    """

    @staticmethod
    def forward(ctx, x, w_in, b_in, r, nh: int, sig_forget: bool, steps: int, sequence: bool):
        B, T_in, f_in = x.shape
        dh = r.shape[1]
        w, b, rr = _internal_weights(w_in, b_in, r, nh)
        xt = x.transpose(0, 1).reshape(T_in * B, f_in)
        wx = torch.baddbmm(b, xt.expand(nh, -1, -1), w).view(nh, T_in, B, 4 * dh)  # every step's input part
        save = any(ctx.needs_input_grad[:4])
        pres, szos, tzs, lams, qs, hs = [], [], [], [], [], []
        h = q = lg = None
        for t in range(steps):
            w_t = wx[:, t if T_in > 1 else 0]
            pre = w_t if h is None else torch.baddbmm(w_t, h, rr)
            h, q, lg, g, szo, tz, lam = _step(pre, q, lg, sig_forget)
            if save:
                pres.append(g)
                szos.append(szo)
                tzs.append(tz)
                lams.append(lam)
                qs.append(q)
            if save or sequence:
                hs.append(h)
        last = h.transpose(0, 1).reshape(B, nh * dh)
        seq = torch.stack(hs, 2).permute(1, 2, 0, 3).reshape(B, steps, nh * dh) if sequence else x.new_empty(0)
        if save:  # (saved tensors, unlike attributes, are freed by autograd after the backward pass)
            ctx.save_for_backward(xt, w, rr, *pres, *szos, *tzs, *lams, *qs, *hs)
            ctx.dims = (B, T_in, f_in, nh, dh, steps, sig_forget, sequence)
        if not sequence:
            ctx.mark_non_differentiable(seq)
        return seq, last

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_seq, g_last):
        B, T_in, f_in, nh, dh, T, sig_forget, sequence = ctx.dims
        xt, w, rr, *acts = ctx.saved_tensors
        pres, szos, tzs, lams, qs, hs = (acts[k * T : (k + 1) * T] for k in range(6))
        D = 4 * dh
        gh_seq = g_seq.view(B, T, nh, dh).permute(2, 1, 0, 3) if sequence and g_seq is not None else None
        dpre_all = xt.new_empty(nh, T, B, D)
        rt = rr.transpose(1, 2)
        gq = gl = gh_rec = None
        for t in range(T - 1, -1, -1):
            gh = gh_rec
            if gh_seq is not None:
                gh = gh_seq[:, t] if gh is None else gh + gh_seq[:, t]
            if t == T - 1 and g_last is not None:
                gl_view = g_last.view(B, nh, dh).transpose(0, 1)
                gh = gl_view if gh is None else gh + gl_view
            if gh is None:
                gh = xt.new_zeros(nh, B, dh)
            sz, so = szos[t][0], szos[t][1]
            d4 = xt.new_empty(4, nh, B, dh)  # gate-major, like the forward's gates
            d_i, d_f, d_z, d_o = d4.unbind(0)
            torch.mul(gh * qs[t], torch.addcmul(so, so, so, value=-1.0), out=d_o)  # h = so q
            gqt = gh * so if gq is None else torch.addcmul(gq, gh, so)
            if t > 0:
                lam = lams[t]
                gq = gqt * lam  # q_t = lam q_{t-1} + (1 - lam) tanh z
                d_tz = gqt - gq
                # lam = sigmoid(a - log i) and l_t = logaddexp(a, log i): dl/da = lam, dl/dlog_i = 1 - lam
                dd = gqt * (qs[t - 1] - tzs[t]) * torch.addcmul(lam, lam, lam, value=-1.0)
                d_a = dd if gl is None else torch.addcmul(dd, gl, lam)
                if gl is None:
                    torch.neg(dd, out=d_i)
                else:
                    torch.sub(gl, d_a, out=d_i)
                if sig_forget:  # d logsigmoid(f) / df = sigmoid(-f)
                    torch.mul(d_a, torch.sigmoid(torch.neg(pres[t][1])), out=d_f)
                else:
                    d_f.copy_(d_a)
                gl = d_a  # a = log f_t + l_{t-1}
            else:  # q_1 = tanh z_1, l_1 = log i_1
                d_tz = gqt
                if gl is None:
                    d_i.zero_()
                else:
                    d_i.copy_(gl)
                d_f.zero_()
            torch.mul(d_tz, torch.addcmul(sz, sz, sz, value=-1.0), out=d_z).mul_(2.0)  # tanh z = 2 sigmoid(2z) - 1
            dpre = dpre_all[:, t]
            dpre.view(nh, B, 4, dh).copy_(d4.permute(1, 2, 0, 3))
            if t > 0:
                gh_rec = torch.bmm(dpre, rt)
        need_x, need_w, need_b, need_r = ctx.needs_input_grad[:4]
        dx = dw = db = dr = None
        if need_r and T > 1:
            h_prev = torch.stack(hs[:-1], 1).view(nh, (T - 1) * B, dh)
            dr = torch.bmm(h_prev.transpose(1, 2), dpre_all[:, 1:].reshape(nh, (T - 1) * B, D))
            dr = _to_parameter_layout(dr.view(nh, dh, 4, dh), 2).reshape(nh, dh, D)
        elif need_r:
            dr = rr.new_zeros(nh, dh, D)
        d_in = dpre_all.view(nh, T * B, D) if T_in > 1 else dpre_all.sum(1)  # (NH, T_in * B, D)
        if need_b:
            db = _to_parameter_layout(d_in.sum(1).view(nh, 4, dh), 1).reshape(nh * D)
        if need_w:
            dw = torch.bmm(xt.t().expand(nh, -1, -1), d_in)  # (NH, F, D)
            dw = _to_parameter_layout(dw.view(nh, f_in, 4, dh), 2).permute(1, 0, 2, 3).reshape(f_in, nh * D)
        if need_x:
            dx = torch.bmm(d_in, w.transpose(1, 2)).sum(0).view(T_in, B, f_in).transpose(0, 1)
        return dx, dw, db, dr, None, None, None, None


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
