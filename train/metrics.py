"""Held-out accuracy that counts every item once, on one process or under DDP.

Under DDP Lightning shards a validation set with a ``DistributedSampler``, which pads every rank to
``ceil(n / world)`` items by repeating items from the start of the list. A per-batch mean logged
with ``sync_dist=True`` then counts up to ``world - 1`` items twice and weighs the ranks equally
whatever their counts. :func:`held_out_accuracy` sums per-item hits and visits over the ranks
instead, so the result is the single-process accuracy of the same predictions.
"""

from __future__ import annotations

import torch

from dlsr_torch.dictionaries import _distributed as ddp

__all__ = ["first_visits", "held_out_accuracy"]


def held_out_accuracy(index: torch.Tensor, correct: torch.Tensor, n: int) -> float:
    """Accuracy over the items this rank and every other rank saw, each item counted once.

    Args:
        index: ``(M,)`` int64, each visit's item in ``[0, n)`` (repeats allowed: a padded item).
        correct: ``(M,)`` bool or 0/1, whether the prediction of that visit was right.
        n: the number of items the indices refer to.

    Returns:
        The mean over the items visited on any rank of their hit (every visit of an item sees
        the same model, so its visits agree; the fraction is used in case they do not), or NaN
        when no rank visited any item.

    Raises:
        ValueError: ``index`` and ``correct`` of different lengths, or an index outside ``[0, n)``.
    """
    index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
    correct = torch.as_tensor(correct).reshape(-1)
    if index.numel() != correct.numel():
        raise ValueError(f"index has {index.numel()} entries but correct has {correct.numel()}")
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= n):
        raise ValueError(f"held-out indices must lie in [0, {n}), got [{int(index.min())}, {int(index.max())}]")
    # float64 counts, on the visits' device (NCCL reduces CUDA tensors only)
    both = torch.zeros(2, n, dtype=torch.float64, device=index.device)
    both[0].index_add_(0, index, torch.ones_like(index, dtype=torch.float64))
    both[1].index_add_(0, index, correct.to(device=index.device, dtype=torch.float64))
    ddp.all_reduce_sum(both)  # the learners' helper: a no-op in one process
    seen = both[0] > 0
    if not bool(seen.any()):
        return float("nan")
    return float((both[1][seen] / both[0][seen]).mean())


def first_visits(index: torch.Tensor) -> torch.Tensor:
    """Positions of each item's first visit, in item order (to drop a sampler's padded repeats).

    Args:
        index: ``(M,)`` int64 item indices, ``>= 0``, repeats allowed.

    Returns:
        ``(U,)`` int64 positions into ``index``, one per distinct item, sorted by item.
    """
    index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
    if index.numel() == 0:
        return index.clone()
    if int(index.min()) < 0:
        raise ValueError(f"item indices must be >= 0, got {int(index.min())}")
    m = index.numel()
    first = torch.full((int(index.max()) + 1,), m, dtype=torch.long, device=index.device)
    first.scatter_reduce_(0, index, torch.arange(m, device=index.device), reduce="amin")
    return first[first < m]
