"""Image-wise and object-wise K-fold splits."""

from __future__ import annotations

import pytest
import torch

from dlsr_torch.data import image_wise_folds, object_wise_folds
from dlsr_torch.errors import ConfigError


def check_partition(folds, n):
    tests = torch.cat([t for _, t in folds])
    assert torch.equal(torch.sort(tests).values, torch.arange(n))  # disjoint, covering all
    for train, test in folds:
        assert train.dtype == torch.int64 and test.dtype == torch.int64
        assert torch.equal(torch.sort(torch.cat([train, test])).values, torch.arange(n))
        assert torch.equal(train, torch.sort(train).values) and torch.equal(test, torch.sort(test).values)


@pytest.mark.parametrize("n, k", [(10, 5), (11, 3), (885, 5), (2, 2)])
def test_image_wise_partition_and_sizes(n, k):
    folds = image_wise_folds(n, n_folds=k, seed=1)
    assert len(folds) == k
    check_partition(folds, n)
    sizes = [t.numel() for _, t in folds]
    assert max(sizes) - min(sizes) <= 1


def test_image_wise_deterministic_and_seeded():
    a = image_wise_folds(50, seed=3)
    b = image_wise_folds(list(range(50)), seed=3)  # ids: only the length counts
    assert all(torch.equal(x[1], y[1]) for x, y in zip(a, b))
    torch.manual_seed(123)  # global state must not matter
    c = image_wise_folds(50, seed=3)
    assert all(torch.equal(x[1], y[1]) for x, y in zip(a, c))
    d = image_wise_folds(50, seed=4)
    assert not all(torch.equal(x[1], y[1]) for x, y in zip(a, d))


def test_object_wise_keeps_objects_together():
    g = torch.Generator().manual_seed(0)
    objects = torch.randint(0, 30, (200,), generator=g).tolist()
    folds = object_wise_folds(objects, n_folds=5, seed=2)
    check_partition(folds, 200)
    obj = torch.tensor(objects)
    seen = {}
    for k, (train, test) in enumerate(folds):
        test_objects = set(obj[test].tolist())
        assert not test_objects & set(obj[train].tolist())
        for o in test_objects:
            assert o not in seen, f"object {o} in test folds {seen.get(o)} and {k}"
            seen[o] = k
    assert set(seen) == set(objects)
    # Balanced by image count: greedy largest-first is within the largest object of the mean.
    sizes = torch.tensor([t.numel() for _, t in folds])
    assert (sizes.max() - sizes.min()) <= torch.bincount(obj).max()


def test_object_wise_greedy_balance_exact():
    # Objects of 4, 3, 3, 2, 2, 1 images into 3 folds: greedy gives loads 5, 5, 5.
    objects = [0] * 4 + [1] * 3 + [2] * 3 + [3] * 2 + [4] * 2 + [5] * 1
    sizes = sorted(t.numel() for _, t in object_wise_folds(objects, n_folds=3, seed=0))
    assert sizes == [5, 5, 5]


def test_object_wise_deterministic():
    objects = [i // 3 for i in range(40)]
    a = object_wise_folds(objects, seed=7)
    b = object_wise_folds(torch.tensor(objects), seed=7)
    assert all(torch.equal(x[1], y[1]) for x, y in zip(a, b))
    differs = any(
        not all(torch.equal(x[1], y[1]) for x, y in zip(a, object_wise_folds(objects, seed=s))) for s in range(8, 12)
    )
    assert differs


def test_errors():
    with pytest.raises(ConfigError, match="n_folds must be an integer >= 2"):
        image_wise_folds(10, n_folds=1)
    with pytest.raises(ConfigError, match="n_folds=11 is more than the 10 images"):
        image_wise_folds(10, n_folds=11)
    with pytest.raises(ConfigError, match="n_folds=4 is more than the 3 distinct objects"):
        object_wise_folds([0, 0, 1, 2, 2], n_folds=4)
    with pytest.raises(ConfigError, match=r"1 image\(s\) have none \(positions \[1\]\)"):
        object_wise_folds([0, None, 1], n_folds=2)
    with pytest.raises(ConfigError, match="object_ids is empty"):
        object_wise_folds([], n_folds=2)
