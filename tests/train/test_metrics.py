"""train.metrics: held-out accuracy that counts a DDP sampler's padded repeats once, and the first
visit of each item (the SVM's de-duplication), in one process; the 2-process runs are in
test_ddp.py."""

from __future__ import annotations

import math

import pytest
import torch

from train.metrics import first_visits, held_out_accuracy


def test_held_out_accuracy_counts_each_item_once():
    # 5 items over 2 "ranks" as a DistributedSampler pads them: [0, 2, 4] and [1, 3, 0]
    index = torch.tensor([0, 2, 4, 1, 3, 0])
    correct = torch.tensor([True, False, True, True, False, True])
    assert held_out_accuracy(index, correct, 5) == pytest.approx(3 / 5)
    # the mean over visits (what a per-batch mean counts) would be 4 / 6
    assert held_out_accuracy(index, correct, 5) != pytest.approx(correct.double().mean().item())


def test_held_out_accuracy_ignores_unvisited_items_and_is_nan_without_visits():
    assert held_out_accuracy(torch.tensor([3, 1]), torch.tensor([1, 0]), 10) == pytest.approx(0.5)
    assert math.isnan(held_out_accuracy(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.bool), 4))


def test_held_out_accuracy_rejects_bad_input():
    with pytest.raises(ValueError, match=r"in \[0, 3\)"):
        held_out_accuracy(torch.tensor([0, 3]), torch.tensor([True, True]), 3)
    with pytest.raises(ValueError, match="2 entries but correct has 1"):
        held_out_accuracy(torch.tensor([0, 1]), torch.tensor([True]), 3)


def test_first_visits_keeps_one_copy_per_item_in_item_order():
    index = torch.tensor([4, 2, 0, 3, 1, 4, 2])  # a gathered shard order with two padded repeats
    pos = first_visits(index)
    assert pos.tolist() == [2, 4, 1, 3, 0]
    assert index[pos].tolist() == [0, 1, 2, 3, 4]
    assert first_visits(torch.zeros(0, dtype=torch.long)).numel() == 0
    with pytest.raises(ValueError, match=">= 0"):
        first_visits(torch.tensor([0, -1]))
