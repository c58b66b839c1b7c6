"""Social interaction of X-TRACK: a 2-layer graph attention network over one star graph per scenario.

Graph (built for the whole batch by index offsets, node id = b * S + s):
    * edge slot s -> target (b * S) for every valid slot s, slot 0 being the target's own self loop; these
      edges come first, in (b, s) order, so attention rows map one-to-one to (B, S) slots;
    * a self loop on every valid neighbour, so a neighbour's layer-1 output is its own transformed encoding
      (without it, a node with no incoming edge would leave layer 1 with only the bias, and layer 2 would see
      no neighbour information at all). These edges do not touch the target's attention.
Invalid slots have no edges: they get exactly 0 attention and cannot influence the output.

Layer 1 updates every node; layer 2 is only needed at the targets, so it runs bipartite (all nodes ->
targets). Then ``Linear + LeakyReLU(0.1)`` gives the interaction feature of the target.

Two numerically identical paths over the same ``GATConv`` parameters:
    * a dense (B, S) star attention (the default, for training and inference: on star graphs of at most 9
      nodes PyG's edge gathers and scatters cost more than the dense products; measured 3.3 -> 1.x ms for a
      training step's forward and backward at batch 32, see docs/benchmarks.md);
    * ``torch_geometric.nn.GATConv`` message passing (``dense=False``), the reference.
``tests/test_interaction.py`` checks that outputs, attention and gradients agree.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.nn import GATConv


def star_edges(slot_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
    """slot_valid (B, S) bool -> (edge_index_1 (2, E1) over B*S nodes, edge_index_2 (2, E2) nodes -> targets
    (dst is the scenario index b), n_target_edges = E2 = number of valid slots)."""
    B, S = slot_valid.shape
    dev = slot_valid.device
    node = torch.arange(B * S, device=dev).view(B, S)
    src_t = node[slot_valid]  # valid slots in (b, s) order, slot 0 included
    dst_b = torch.arange(B, device=dev)[:, None].expand(B, S)[slot_valid]
    nb = slot_valid.clone()
    nb[:, 0] = False
    src_n = node[nb]
    e1 = torch.stack((torch.cat((src_t, src_n)), torch.cat((dst_b * S, src_n))))
    e2 = torch.stack((src_t, dst_b))
    return e1, e2, int(src_t.numel())


def _dense_star(conv: GATConv, xs: torch.Tensor, valid: torch.Tensor):
    """GATConv restricted to star graphs, dense. xs (B, S, F) source nodes (slot 0 = the target, its own
    self loop), valid (B, S). Returns (target out (B, H*C), alpha (B, S, H), transformed sources (B, S, H, C)).

    GATConv's ``lin`` has no bias, so the target's transform is the slot-0 row of the sources'; the
    attention-weighted sum is a broadcast product and a sum over slots (cheaper than einsum's set-up at
    these sizes)."""
    B, S, _ = xs.shape
    H, C = conv.heads, conv.out_channels
    ps = conv.lin(xs).view(B, S, H, C)
    a_s = (ps * conv.att_src).sum(-1)  # (B, S, H)
    a_d = (ps[:, 0] * conv.att_dst.view(1, H, C)).sum(-1)  # (B, H)
    e = F.leaky_relu(a_s + a_d[:, None], conv.negative_slope)
    e = e.masked_fill(~valid[:, :, None], float("-inf"))
    alpha = torch.softmax(e, dim=1)
    out = (alpha[..., None] * ps).sum(1).reshape(B, H * C) + conv.bias
    return out, alpha, ps


class StarGAT(nn.Module):
    """forward(h (B, S, in_size) per-slot encodings, slot_valid (B, S), dense: bool = True) ->
    (interaction feature of the target (B, out_size), [alpha_1 (B, S, H), alpha_2 (B, S, H)]).

    alpha_l[b, s, k] is head k's attention of target b on slot s in layer l (slot 0 = self loop, invalid
    slots exactly 0); it sums to 1 over s. ``dense=False`` runs torch-geometric's message passing instead
    (the reference the dense path is tested against).
    """

    def __init__(self, in_size: int, channels: int = 16, heads: int = 4, out_size: int = 64,
                 negative_slope: float = 0.1):
        super().__init__()
        self.heads, self.channels, self.negative_slope = heads, channels, negative_slope
        self.conv1 = GATConv(in_size, channels, heads=heads, concat=True, add_self_loops=False)
        self.conv2 = GATConv(heads * channels, channels, heads=heads, concat=True, add_self_loops=False)
        self.out = nn.Linear(heads * channels, out_size)

    def forward(self, h: torch.Tensor, slot_valid: torch.Tensor, dense: bool = True):
        return self._forward_dense(h, slot_valid) if dense else self._forward_pyg(h, slot_valid)

    def _forward_pyg(self, h: torch.Tensor, slot_valid: torch.Tensor):
        B, S, Fin = h.shape
        e1, e2, n_t = star_edges(slot_valid)
        x = h.reshape(B * S, Fin)
        y1, (_, a1) = self.conv1(x, e1, return_attention_weights=True)  # (B*S, H*C), (E1, H)
        y1 = F.leaky_relu(y1, self.negative_slope)
        y2, (_, a2) = self.conv2((y1, y1[::S]), e2, return_attention_weights=True)  # (B, H*C), (E2, H)
        att = []
        for a in (a1[:n_t], a2):
            full = a.new_zeros(B, S, self.heads)
            full[slot_valid] = a
            att.append(full)
        return F.leaky_relu(self.out(y2), self.negative_slope), att

    def _forward_dense(self, h: torch.Tensor, slot_valid: torch.Tensor):
        B, S, _ = h.shape
        t1, a1, p1 = _dense_star(self.conv1, h, slot_valid)
        # Neighbours only have their self loop (alpha = 1): output = own transform + bias. Slot 0 = target.
        y1 = torch.cat((t1[:, None], p1[:, 1:].reshape(B, S - 1, -1) + self.conv1.bias), 1)
        y1 = F.leaky_relu(y1, self.negative_slope)
        t2, a2, _ = _dense_star(self.conv2, y1, slot_valid)
        return F.leaky_relu(self.out(t2), self.negative_slope), [a1, a2]
