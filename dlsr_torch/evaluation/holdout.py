"""One held-out fold: train a recognizer on the other folds, look at what it does on this one.

The notebooks and ``python -m dlsr_torch.viz.figures`` show detections and atoms of one model; it
is fitted on the training part of outer fold ``fold`` of the same K-fold split the
cross-validation uses (:func:`dlsr_torch.evaluation.recognition.nested_cross_validation`), so its
test images are images it never saw.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch

from dlsr_torch.crops import n_copies
from dlsr_torch.errors import ConfigError
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig, labelled_crops

__all__ = ["Holdout", "holdout_split", "fit_on_holdout"]


@dataclass
class Holdout:
    """A model fitted on the training images of one fold.

    Attributes:
        model: the fitted :class:`GraspRecognizer`.
        train: dataset indices of the training images.
        test: dataset indices of the held-out images.
        scored: the held-out images ``test_accuracy`` is measured on (all of ``test`` unless
            ``max_test_images`` cut it).
        n_rectangles: training rectangles (labelled plus random and turned negatives), without
            their symmetry copies (``config.augment``).
        train_accuracy: recognition accuracy on the training rectangles.
        test_accuracy: recognition accuracy on the labelled rectangles of the held-out images
            (the first ``max_test_images`` of them when that is given).
    """

    model: GraspRecognizer
    train: list[int]
    test: list[int]
    scored: list[int]
    n_rectangles: int
    train_accuracy: float
    test_accuracy: float


def holdout_split(dataset, *, split: str = "image", n_folds: int = 5, fold: int = 0, seed: int = 0) -> tuple[list[int], list[int]]:
    """``(train, test)`` dataset indices of outer fold ``fold`` (image- or object-wise)."""
    from dlsr_torch.evaluation.recognition import _folds

    if isinstance(fold, bool) or not isinstance(fold, int) or not 0 <= fold < n_folds:
        raise ConfigError(f"fold must be an integer in [0, {n_folds}), got {fold!r}")
    object_ids = list(getattr(dataset, "object_ids", None) or []) or None
    train, test = _folds(split, list(range(len(dataset))), object_ids, n_folds, seed)[fold]
    return train.tolist(), test.tolist()


def fit_on_holdout(
    dataset,
    config: PipelineConfig,
    *,
    split: str = "image",
    n_folds: int = 5,
    fold: int = 0,
    seed: int = 0,
    max_train_images: int | None = None,
    max_test_images: int | None = None,
) -> Holdout:
    """Fit ``config`` on the training images of one fold and score the held-out ones.

    Args:
        dataset: a :class:`~dlsr_torch.data.CornellDataset` (or any indexable of samples).
        config: the pipeline; its ``random_negatives`` are added to the training rectangles.
        split, n_folds, fold, seed: the fold (:func:`holdout_split`).
        max_train_images: use only the first this many training images (a quick setting).
        max_test_images: score only the first this many held-out images (``test`` lists them all).
    """
    for name, limit in (("max_train_images", max_train_images), ("max_test_images", max_test_images)):
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, numbers.Integral) or limit < 1):
            raise ConfigError(f"{name} must be an integer >= 1 or None, got {limit!r}")  # -1 would slice from the end
    train, test = holdout_split(dataset, split=split, n_folds=n_folds, fold=fold, seed=seed)
    if max_train_images is not None:
        train = train[: int(max_train_images)]
    crops, mask, labels, _ = labelled_crops((dataset[i] for i in train), size=config.crop_size,
                                            random_negatives=config.random_negatives, seed=config.seed,
                                            rotated_negatives=config.rotated_negatives, augment=config.augment)
    model = GraspRecognizer(config).fit(crops, mask, labels)
    train_acc = float((model.predict(crops, mask) == labels).double().mean())
    scored = test if max_test_images is None else test[: int(max_test_images)]
    tc, tm, tl, _ = labelled_crops((dataset[i] for i in scored), size=config.crop_size)
    test_acc = float((model.predict(tc, tm) == tl).double().mean()) if tl.numel() else float("nan")
    return Holdout(model, train, test, scored, int(labels.numel()) // n_copies(config.augment), train_acc, test_acc)
