"""K-fold cross-validation splits of the Cornell Grasping Dataset.

Two protocols, after Jiang, Moseson, Saxena (ICRA 2011) and used by Trottier et al. (WACV 2017):

* **image-wise**: images are shuffled and cut into ``n_folds`` folds of near-equal size
  (sizes differ by at most one), so the same object appears in train and test in new poses;
* **object-wise**: every object's images go to exactly one test fold, so test objects are
  unseen. Objects are shuffled, then (stable) sorted by image count, largest first, and each is
  put into the fold with the fewest images so far (ties: the lowest fold index) - the greedy
  "largest first" heuristic for balanced partitions; the shuffle breaks ties between objects of
  equal size differently for every seed.

Both are deterministic for a seed: randomness comes from a ``torch.Generator`` seeded with
``seed``, never the global state. Each split is ``(train_idx, test_idx)``, two sorted int64
tensors of dataset positions; the test folds are disjoint and cover every image.
"""

from __future__ import annotations

from typing import Sequence

import torch

from dlsr_torch.errors import ConfigError

__all__ = ["image_wise_folds", "object_wise_folds", "Fold"]

Fold = tuple[torch.Tensor, torch.Tensor]


def _generator(seed: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(int(seed))
    return g


def _check_folds(n_folds: int, n_units: int, unit: str) -> None:
    if not isinstance(n_folds, int) or n_folds < 2:
        raise ConfigError(f"n_folds must be an integer >= 2, got {n_folds!r}")
    if n_folds > n_units:
        raise ConfigError(f"n_folds={n_folds} is more than the {n_units} {unit}; every test fold needs at least one")


def _to_splits(fold_of: torch.Tensor, n_folds: int) -> list[Fold]:
    everything = torch.arange(fold_of.numel())
    return [(everything[fold_of != k], everything[fold_of == k]) for k in range(n_folds)]


def image_wise_folds(images: int | Sequence, n_folds: int = 5, seed: int = 0) -> list[Fold]:
    """Image-wise K-fold splits.

    Args:
        images: the number of images, or a sequence of image ids (only its length is used).
        n_folds: number of folds, at least 2 and at most the number of images.
        seed: seed of the shuffle.

    Returns:
        ``n_folds`` pairs ``(train_idx, test_idx)`` of sorted int64 positions.

    Raises:
        ConfigError: ``n_folds < 2`` or more folds than images.
    """
    n = images if isinstance(images, int) else len(images)
    _check_folds(n_folds, n, "images")
    order = torch.randperm(n, generator=_generator(seed))
    fold_of = torch.empty(n, dtype=torch.int64)
    # Position p of the shuffled order goes to fold p * K // n: contiguous chunks of size
    # floor(n/K) or ceil(n/K), like numpy.array_split.
    fold_of[order] = torch.arange(n) * n_folds // n
    return _to_splits(fold_of, n_folds)


def object_wise_folds(object_ids: Sequence[int | None] | torch.Tensor, n_folds: int = 5, seed: int = 0) -> list[Fold]:
    """Object-wise K-fold splits: each object's images lie in exactly one test fold.

    Args:
        object_ids: the object of every image (``CornellDataset.object_ids``), ints.
        n_folds: number of folds, at least 2 and at most the number of distinct objects.
        seed: seed of the shuffle that orders objects of equal image count.

    Returns:
        ``n_folds`` pairs ``(train_idx, test_idx)`` of sorted int64 image positions; test
        folds are balanced by image count (greedy largest-first into the lightest fold).

    Raises:
        ConfigError: ``n_folds < 2``, more folds than objects, or images without an object id
            (a dataset read without a mapping file).
    """
    ids = list(object_ids.tolist()) if isinstance(object_ids, torch.Tensor) else list(object_ids)
    missing = [i for i, o in enumerate(ids) if o is None]
    if missing:
        raise ConfigError(
            f"object_wise_folds needs an object id for every image; {len(missing)} image(s) have none "
            f"(positions {missing[:10]}{' ...' if len(missing) > 10 else ''}); give the dataset a mapping file "
            "(cgd_objects.txt) or use image_wise_folds"
        )
    if not ids:
        raise ConfigError("object_ids is empty")
    objects, inverse, counts = torch.unique(torch.as_tensor(ids, dtype=torch.int64), return_inverse=True, return_counts=True)
    _check_folds(n_folds, objects.numel(), "distinct objects")
    shuffled = torch.randperm(objects.numel(), generator=_generator(seed))
    order = shuffled[torch.sort(counts[shuffled], descending=True, stable=True).indices]
    # Greedy partition: a loop over objects (at most a few hundred), each step O(K).
    load = [0] * n_folds
    fold_of_object = torch.empty(objects.numel(), dtype=torch.int64)
    for obj in order.tolist():
        k = min(range(n_folds), key=lambda f: (load[f], f))
        fold_of_object[obj] = k
        load[k] += int(counts[obj])
    return _to_splits(fold_of_object[inverse], n_folds)
