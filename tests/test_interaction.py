"""Star-graph GAT: attention normalisation, masking, batching by offsets, dense path == GATConv path."""

from __future__ import annotations

import pytest
import torch

from xtrack.model.interaction import StarGAT, star_edges


def _scene(B=6, S=9, F=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(B, S, F, generator=g)
    valid = torch.rand(B, S, generator=g) < 0.6
    valid[:, 0] = True
    valid[1] = False  # a scenario with no neighbour at all
    valid[1, 0] = True
    valid[2] = True  # a full one
    return h, valid


def test_star_edges_by_hand():
    valid = torch.tensor([[True, False, True], [True, True, False]])
    e1, e2, n_t = star_edges(valid)
    # target edges in (b, s) order (node b*S+s -> b*S), then neighbour self loops
    assert e1.tolist() == [[0, 2, 3, 4, 2, 4], [0, 0, 3, 3, 2, 4]]
    assert e2.tolist() == [[0, 2, 3, 4], [0, 0, 1, 1]]
    assert n_t == 4


@pytest.mark.parametrize("dense", [False, True])
def test_attention_sums_to_one_and_masks(dense):
    torch.manual_seed(0)
    gat = StarGAT(10, channels=8, heads=4, out_size=16)
    h, valid = _scene()
    with torch.set_grad_enabled(not dense):
        _, att = gat(h, valid, dense=dense)
    for a in att:
        assert a.shape == (6, 9, 4)
        assert torch.allclose(a.sum(1), torch.ones(6, 4), atol=1e-6)
        assert (a[~valid] == 0).all()
        assert (a[valid] > 0).all()
    assert torch.allclose(att[0][1, 0], torch.ones(4))  # alone: all attention on the self loop


@pytest.mark.parametrize("dense", [False, True])
def test_masked_neighbour_has_no_influence(dense):
    torch.manual_seed(1)
    gat = StarGAT(10, channels=8, heads=4, out_size=16)
    h, valid = _scene()
    b, s = 0, int((~valid[0]).nonzero()[0])
    out, _ = gat(h, valid, dense=dense)
    h2 = h.clone()
    h2[b, s] = 1e3 * torch.randn(10)
    out2, _ = gat(h2, valid, dense=dense)
    assert torch.equal(out, out2)
    # ...while changing a valid neighbour does change the target's output
    s_valid = int(valid[0, 1:].nonzero()[0]) + 1
    h3 = h.clone()
    h3[b, s_valid] += 1.0
    out3, _ = gat(h3, valid, dense=dense)
    assert not torch.allclose(out3[0], out[0])
    assert torch.equal(out3[1:], out[1:])  # scenarios do not leak into each other


def test_dense_equals_gatconv():
    torch.manual_seed(2)
    gat = StarGAT(10, channels=8, heads=4, out_size=16)
    with torch.no_grad():  # non-zero bias so the neighbour self-loop bias path is checked too
        gat.conv1.bias.normal_()
        gat.conv2.bias.normal_()
    h, valid = _scene(B=32, seed=3)
    h.requires_grad_(True)
    w = torch.randn(32, 16)
    out_p, att_p = gat(h, valid, dense=False)
    out_d, att_d = gat(h, valid, dense=True)
    assert (out_p - out_d).abs().max().item() < 1e-5
    for a, b in zip(att_p, att_d):
        assert (a - b).abs().max().item() < 1e-6
    # training runs the dense path: its gradients are GATConv's (inputs and every parameter)
    params = [h, *gat.parameters()]
    g_p = torch.autograd.grad((out_p * w).sum() + att_p[1][:, 1:].sum(), params)
    g_d = torch.autograd.grad((out_d * w).sum() + att_d[1][:, 1:].sum(), params)
    for a, b in zip(g_p, g_d):
        assert (a - b).abs().max().item() < 1e-5 * (1.0 + a.abs().max().item())
    with torch.inference_mode():  # the default is the dense path, with or without gradients
        out_auto, _ = gat(h, valid)
    assert (out_auto - out_p).abs().max().item() < 1e-5


def test_per_scenario_graph_equals_batched():
    """Offsets batching: scenario b alone gives the same output as inside the batch."""
    torch.manual_seed(4)
    gat = StarGAT(10, channels=8, heads=4, out_size=16)
    h, valid = _scene()
    out, att = gat(h, valid, dense=False)
    for b in range(6):
        ob, ab = gat(h[b : b + 1], valid[b : b + 1], dense=False)
        assert torch.allclose(ob[0], out[b], atol=1e-6)
        assert torch.allclose(ab[1][0], att[1][b], atol=1e-6)
