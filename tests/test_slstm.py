"""sLSTM against a literal per-head, per-step implementation of the xLSTM equations."""

from __future__ import annotations

import math

import pytest
import torch

from xtrack.model.slstm import SLSTM


def reference_slstm(x: torch.Tensor, cell: SLSTM) -> torch.Tensor:
    """Step-by-step sLSTM written from the equations, with explicit loops over heads. x (B, T, F) -> (B, T, H)."""
    gw = {g: (w.detach(), b.detach(), r.detach()) for g, (w, b, r) in cell.gate_weights().items()}
    B, T, _ = x.shape
    nh, dh = cell.num_heads, cell.head_size
    h = torch.zeros(B, nh, dh)
    c = torch.zeros(B, nh, dh)
    n = torch.zeros(B, nh, dh)
    m = torch.zeros(B, nh, dh)
    out = []
    for t in range(T):
        h_new = torch.zeros(B, nh, dh)
        c_new, n_new, m_new = torch.zeros_like(c), torch.zeros_like(n), torch.zeros_like(m)
        for k in range(nh):
            pre = {}
            for g, (w, b, r) in gw.items():
                # input part W_g x + b_g, recurrent part only within head k: h_k R_g[k]
                pre[g] = x[:, t] @ w[:, k] + b[k] + h[:, k] @ r[k]
            z = torch.tanh(pre["z"])
            log_i = pre["i"]
            log_f = torch.log(torch.sigmoid(pre["f"])) if cell.forget_gate == "sigmoid" else pre["f"]
            if t == 0:  # c_0 = n_0 = 0: the stabiliser starts at log i_1
                mk = log_i
            else:
                mk = torch.maximum(log_f + m[:, k], log_i)
            i_p = torch.exp(log_i - mk)
            f_p = torch.exp(log_f + m[:, k] - mk) if t else torch.zeros_like(mk)
            c_new[:, k] = f_p * c[:, k] + i_p * z
            n_new[:, k] = f_p * n[:, k] + i_p
            m_new[:, k] = mk
            h_new[:, k] = torch.sigmoid(pre["o"]) * c_new[:, k] / n_new[:, k]
        h, c, n, m = h_new, c_new, n_new, m_new
        out.append(h.reshape(B, nh * dh))
    return torch.stack(out, 1)


@pytest.mark.parametrize("forget_gate", ["sigmoid", "exp"])
def test_matches_reference(forget_gate):
    torch.manual_seed(1)
    cell = SLSTM(5, 16, num_heads=4, forget_gate=forget_gate)
    with torch.no_grad():  # random weights everywhere, incl. the bias, so every gate matters
        for p in cell.parameters():
            p.normal_(0.0, 0.7)
    x = torch.randn(3, 12, 5)
    got, last = cell(x)
    ref = reference_slstm(x, cell)
    assert got.shape == (3, 12, 16)
    assert (got - ref).abs().max().item() < 1e-5
    assert torch.equal(last, got[:, -1])


def test_heads_do_not_mix():
    """Block-diagonal R: a recurrent weight of head 0 must not affect head 1 unless through the input."""
    torch.manual_seed(2)
    cell = SLSTM(3, 8, num_heads=2)
    x = torch.randn(2, 6, 3)
    base, _ = cell(x)
    with torch.no_grad():
        cell.r[0] += 1.0
    moved, _ = cell(x)
    assert torch.equal(base[..., 4:], moved[..., 4:])  # head 1 untouched
    assert not torch.allclose(base[..., :4], moved[..., :4])


def test_repeated_input_equals_expanded_sequence():
    torch.manual_seed(3)
    cell = SLSTM(6, 16)
    ctx = torch.randn(4, 1, 6)
    a, _ = cell(ctx, steps=9)
    b, _ = cell(ctx.expand(4, 9, 6))
    assert torch.allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("forget_gate", ["sigmoid", "exp"])
def test_finite_for_huge_preactivations(forget_gate):
    torch.manual_seed(4)
    cell = SLSTM(4, 16, forget_gate=forget_gate)
    with torch.no_grad():
        for p in cell.parameters():
            p.normal_(0.0, 1.0).mul_(100.0)
    x = torch.randn(8, 16, 4) * 100.0
    h, _ = cell(x)
    assert torch.isfinite(h).all()
    # |h| = sigmoid(o) |c| / n <= 1 because |z| <= 1 and c, n share the same weights
    assert h.abs().max().item() <= 1.0 + 1e-5
    h.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in cell.parameters())


def test_exponential_gate_outweighs_history():
    """Exponential input gate: a huge input gate at the last step makes h ~ o * z of that step alone."""
    cell = SLSTM(1, 4, num_heads=1)
    with torch.no_grad():
        cell.w_in.zero_()
        cell.b_in.zero_()
        cell.r.zero_()
        gw = cell.gate_weights()
        gw["z"][0][0, 0] = 1.0  # z~ = x
        gw["i"][0][0, 0] = 1.0  # log i = x
        gw["o"][1][0] = 50.0  # o ~ 1
    x = torch.tensor([[[-0.5], [-0.5], [30.0]]])
    h, _ = cell(x)
    assert math.isclose(h[0, -1, 0].item(), math.tanh(30.0), rel_tol=1e-5)


@pytest.mark.parametrize("forget_gate", ["sigmoid", "exp"])
@pytest.mark.parametrize("sequence", [True, False])
def test_fused_inference_path_equals_the_training_path(forget_gate, sequence):
    """Large no-grad batches take the fused per-step projection; it must give the same h as the path
    that training (and the literal reference test above) uses."""
    torch.manual_seed(3)
    cell = SLSTM(7, 16, num_heads=4, forget_gate=forget_gate)
    x = torch.randn(SLSTM.FUSED_MIN_BATCH + 5, 9, 7) * 3
    seq_ref, last_ref = cell(x, sequence=sequence)  # grad enabled -> training path
    with torch.no_grad():
        seq, last = cell(x, sequence=sequence)  # fused path
    assert torch.allclose(last, last_ref, atol=1e-5)
    if sequence:
        assert torch.allclose(seq, seq_ref, atol=1e-5)


@pytest.mark.parametrize("forget_gate", ["sigmoid", "exp"])
@pytest.mark.parametrize(("steps", "sequence"), [(None, True), (None, False), (7, True), (7, False)])
def test_training_path_gradients_equal_autograd_through_the_general_path(forget_gate, steps, sequence):
    """Training (gradients on, CPU, float32) runs the hand-written backward of ``_NormalisedCPU``; outputs
    and every gradient must be autograd's through the plain-op general path."""
    torch.manual_seed(5)
    cell = SLSTM(5, 16, num_heads=4, forget_gate=forget_gate)
    with torch.no_grad():
        for p in cell.parameters():
            p.normal_(0.0, 0.7)
    x = torch.randn(6, 1 if steps else 9, 5, requires_grad=True)
    w_last = torch.randn(16)
    outs = []
    for run in (lambda: cell(x, steps=steps, sequence=sequence), lambda: cell._general(x, steps, sequence)):
        seq, last = run()
        loss = (last * w_last).sum() + (seq.square().sum() if sequence else 0.0)
        outs.append((seq, last, torch.autograd.grad(loss, [x, *cell.parameters()])))
    (seq_f, last_f, g_f), (seq_g, last_g, g_g) = outs
    assert (last_f - last_g).abs().max().item() < 1e-6
    if sequence:
        assert (seq_f - seq_g).abs().max().item() < 1e-6
    for a, b in zip(g_f, g_g):
        assert (a - b).abs().max().item() < 1e-5 * (1.0 + b.abs().max().item())


@pytest.mark.parametrize("forget_gate", ["sigmoid", "exp"])
def test_training_path_passes_gradcheck_in_float64(forget_gate):
    from xtrack.model.slstm import _NormalisedCPU

    torch.manual_seed(6)
    w = torch.randn(3, 2 * 4 * 4, dtype=torch.float64, requires_grad=True) * 0.7
    b = torch.randn(2 * 4 * 4, dtype=torch.float64, requires_grad=True)
    r = torch.randn(2, 4, 16, dtype=torch.float64, requires_grad=True)
    x = torch.randn(3, 4, 3, dtype=torch.float64, requires_grad=True)
    x1 = torch.randn(3, 1, 3, dtype=torch.float64, requires_grad=True)
    sig = forget_gate == "sigmoid"
    for args, steps, seq in (((x, w, b, r), 4, True), ((x, w, b, r), 4, False), ((x1, w, b, r), 5, True)):
        def f(*a, steps=steps, seq=seq):
            return _NormalisedCPU.apply(*a, 2, sig, steps, seq)[0 if seq else 1]

        assert torch.autograd.gradcheck(f, args, fast_mode=True)
