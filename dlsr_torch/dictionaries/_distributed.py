"""Collective helpers so that learners' statistics are summed over processes under DDP.

Every helper is a no-op unless ``torch.distributed.is_available() and is_initialized()``, so the
learners run unchanged in one process. Under Lightning DDP (or any process group), learners
all-reduce their per-step sums (ODL's ``A``/``B`` increments, k-means' per-cluster sums and
counts) so that every rank sees the statistics of the global mini-batch and keeps the same
dictionary.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

__all__ = ["is_distributed", "world_size", "rank", "all_reduce_sum", "broadcast", "all_gather_cat"]


def is_distributed() -> bool:
    """True when a default process group is up."""
    return dist.is_available() and dist.is_initialized()


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def all_reduce_sum(*tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Sum each tensor over all ranks (in place, one flattened collective); returns them."""
    if not is_distributed() or not tensors:
        return tensors
    # One collective for all tensors: flatten into a float64 buffer (exact for counts).
    flat = torch.cat([t.reshape(-1).to(torch.float64) for t in tensors])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    offset = 0
    for t in tensors:
        n = t.numel()
        t.copy_(flat[offset : offset + n].view_as(t).to(t.dtype))
        offset += n
    return tensors


def broadcast(tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
    """Overwrite ``tensor`` on every rank with rank ``src``'s value (in place)."""
    if is_distributed():
        dist.broadcast(tensor, src=src)
    return tensor


def all_gather_cat(tensor: torch.Tensor) -> torch.Tensor:
    """Concatenate along dim 0 the (equal-shaped) ``tensor`` of every rank, in rank order."""
    if not is_distributed():
        return tensor
    parts = [torch.empty_like(tensor) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, tensor.contiguous())
    return torch.cat(parts, dim=0)
