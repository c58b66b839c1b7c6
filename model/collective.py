"""Tensor-level pieces of data-parallel training: which rows of a global mini-batch a rank takes, and the
few collectives the training loop needs (sums, a stop flag every rank agrees on, rows gathered in order).

Every function is the identity (no ``torch.distributed`` call) when ``world == 1``, so single-process
training never touches a process group. With ``world > 1`` the default process group must be initialised
(``pipeline.distributed``); tensors travel on the CUDA device under NCCL and on the CPU otherwise.
"""

from __future__ import annotations

import torch
import torch.distributed as dist


def comm_device() -> torch.device:
    """Where collective buffers live: the current CUDA device under NCCL, else the CPU (gloo)."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def shard_rows(n: int, rank: int, world: int) -> slice:
    """Positions ``rank::world`` of a global mini-batch of ``n`` rows (as ``DistributedSampler`` deals out
    indices): ranks hold ceil((n - rank) / world) rows, which differ by at most one."""
    return slice(rank, None, world)


def shard_weight(n_rank: int, n_global: int, world: int) -> float:
    """Factor on a rank's mean loss so that DDP's gradient average (1 / world) * sum_r grad(w_r L_r) equals
    the gradient of the global mean loss sum_r (n_r / n) L_r: w_r = world * n_r / n (1.0 for equal shards)."""
    return world * n_rank / n_global


def block_rows(n: int, rank: int, world: int) -> tuple[int, int]:
    """Contiguous block [lo, hi) of ``n`` rows for ``rank`` (validation shards: concatenating the blocks
    in rank order gives the rows back in order)."""
    return n * rank // world, n * (rank + 1) // world


def all_sum(values: list[float], world: int) -> list[float]:
    """Element-wise sum over ranks of a few float64 numbers (loss totals)."""
    if world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=comm_device())
    dist.all_reduce(t)
    return t.cpu().tolist()


def any_rank(flag: bool, world: int) -> bool:
    """True on every rank iff ``flag`` is True on at least one (a decision every rank must take together,
    e.g. a wall-clock deadline: clocks differ, the loop must not)."""
    if world == 1:
        return flag
    t = torch.tensor([int(flag)], dtype=torch.int32, device=comm_device())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def gather_rows(t: torch.Tensor, n_total: int, world: int) -> torch.Tensor:
    """Concatenate over ranks, in rank order, each rank's (n_r, ...) block of ``block_rows(n_total, r, world)``;
    every rank gets the whole (n_total, ...) tensor on the CPU."""
    if world == 1:
        return t
    dev = comm_device()
    size = max(1, -(-n_total // world))  # padded block size (collectives need equal shapes; >= 1 for gloo)
    buf = t.new_zeros((size, *t.shape[1:]), device=dev)
    buf[: t.shape[0]] = t.to(dev)
    parts = [torch.empty_like(buf) for _ in range(world)]
    dist.all_gather(parts, buf)
    sizes = [hi - lo for lo, hi in (block_rows(n_total, r, world) for r in range(world))]
    return torch.cat([p[:k] for p, k in zip(parts, sizes)]).cpu()
