"""Cornell rectangle crops for Lightning: one outer cross-validation fold as train / validation.

:class:`CornellDataModule` reads a Cornell-layout folder (:class:`dlsr_torch.data.CornellDataset`),
splits its images image-wise or object-wise (:func:`dlsr_torch.data.image_wise_folds` /
:func:`dlsr_torch.data.object_wise_folds`, Jiang et al. 2011; Trottier et al. 2017), crops every
positive and negative rectangle once (:func:`dlsr_torch.pipeline.labelled_crops`) and serves
``(crops (B, C, S, S) float32, crop_mask (B, S, S) bool, label (B,) bool, index (B,) int64)``
batches, ``index`` being each crop's position in its set.

Under DDP Lightning wraps the samplers in a ``DistributedSampler`` that shards the rectangles and
pads every rank to the same count with repeated crops; the module uses ``index`` to count each
crop once in the SVM fit and in ``val_accuracy`` (:func:`train.metrics.held_out_accuracy`). The
streaming standardization, whitening and dictionary statistics do see the up to ``world - 1``
repeated crops of each epoch.
"""

from __future__ import annotations

from typing import Iterator, Literal

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler, TensorDataset

from dlsr_torch.errors import ConfigError
from dlsr_torch.crops import check_augment
from dlsr_torch.pipeline import check_rotated_negatives

__all__ = ["CornellDataModule", "EpochSeededSampler", "mix_seed"]


def mix_seed(*values: int) -> int:
    """One 63-bit seed from several integers (numpy's SeedSequence hash), never the global RNG."""
    return int(np.random.SeedSequence([int(v) & 0xFFFFFFFF for v in values]).generate_state(2, np.uint64)[0] >> np.uint64(1))


class EpochSeededSampler(Sampler[int]):
    """A shuffle that depends only on ``(seed, epoch)``, so a resumed run sees the same order.

    Lightning calls :meth:`set_epoch` at every epoch start (as for a ``DistributedSampler``).
    """

    def __init__(self, n: int, seed: int = 0):
        self.n, self.seed, self.epoch = n, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(mix_seed(self.seed, self.epoch))
        return iter(torch.randperm(self.n, generator=g).tolist())

    def __len__(self) -> int:
        return self.n


class CornellDataModule(pl.LightningDataModule):
    """Train on every outer fold but ``fold``, validate on ``fold``.

    Args:
        data_dir: the Cornell-layout dataset root (``01/`` ... ``10/``).
        split: ``"image"`` (image-wise folds) or ``"object"`` (object-wise: unseen objects).
        n_folds: number of outer folds (5 in Trottier et al. 2017).
        fold: the held-out fold in ``[0, n_folds)``; ``-1`` trains on every image (no validation).
        seed: seed of the fold split and of the per-epoch shuffle.
        crop_size: S, side of the rectangle crops (must equal the model's ``crop_size``; the CLI
            links it to ``model.crop_size``).
        batch_size: rectangle crops per batch.
        num_workers: DataLoader workers (the crops are in memory: 0 is usually right).
        random_negatives: per training image, extra random non-grasp rectangles
            (:func:`dlsr_torch.pipeline.random_negative_rectangles`); the CLI links it to the
            model's ``random_negatives``. Held-out images keep their labelled rectangles only.
        rotated_negatives: per training grasp, this many turned copies as non-grasps
            (:func:`dlsr_torch.pipeline.rotated_negative_rectangles`, 0 to 3); linked to the
            model's ``rotated_negatives`` like ``random_negatives``.
        augment: symmetry copies of every training crop (``["turn", "mirror"]``,
            :mod:`dlsr_torch.crops.symmetry`); linked to the model's ``augment``. Held-out crops
            are never copied.
    """

    def __init__(
        self,
        data_dir: str = "../shared/cornell",
        split: Literal["image", "object"] = "image",
        n_folds: int = 5,
        fold: int = 0,
        seed: int = 0,
        crop_size: int = 24,
        batch_size: int = 64,
        num_workers: int = 0,
        random_negatives: int = 0,
        rotated_negatives: int = 0,
        augment: list[str] = [],  # noqa: B006 (never mutated: check_augment copies it)
    ):
        super().__init__()
        if split not in ("image", "object"):
            raise ConfigError(f"split must be 'image' or 'object', got {split!r}")
        if isinstance(n_folds, bool) or not isinstance(n_folds, int) or n_folds < 2:
            raise ConfigError(f"n_folds must be an integer >= 2, got {n_folds!r}")
        if not isinstance(fold, int) or not -1 <= fold < n_folds:
            raise ConfigError(f"fold must be -1 (train on everything) or in [0, n_folds={n_folds}), got {fold!r}")
        for name, v, low in (("crop_size", crop_size, 1), ("batch_size", batch_size, 1), ("num_workers", num_workers, 0),
                             ("random_negatives", random_negatives, 0)):
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(f"{name} must be an integer >= {low}, got {v!r}")
        check_rotated_negatives(rotated_negatives)
        self.augment = check_augment(augment or [])
        self.save_hyperparameters()
        self.data_dir, self.split, self.n_folds, self.fold, self.seed = data_dir, split, n_folds, fold, seed
        self.crop_size, self.batch_size, self.num_workers = crop_size, batch_size, num_workers
        self.random_negatives, self.rotated_negatives = random_negatives, rotated_negatives
        self.train_set: TensorDataset | None = None
        self.val_set: TensorDataset | None = None
        self.train_images: torch.Tensor | None = None
        self.val_images: torch.Tensor | None = None

    def _split(self, dataset) -> tuple[torch.Tensor, torch.Tensor]:
        from dlsr_torch.data import image_wise_folds, object_wise_folds

        n = len(dataset)
        if self.fold == -1:
            return torch.arange(n), torch.zeros(0, dtype=torch.long)
        if self.split == "image":
            folds = image_wise_folds(n, n_folds=self.n_folds, seed=self.seed)
        else:
            folds = object_wise_folds(dataset.object_ids, n_folds=self.n_folds, seed=self.seed)
        return folds[self.fold]

    def _crops(self, dataset, index: torch.Tensor, random_negatives: int = 0, rotated_negatives: int = 0,
               augment: list[str] | tuple = ()) -> TensorDataset:
        from dlsr_torch.pipeline import labelled_crops

        crops, mask, labels, _ = labelled_crops((dataset[int(i)] for i in index), size=self.crop_size,
                                                random_negatives=random_negatives, seed=self.seed,
                                                rotated_negatives=rotated_negatives, augment=augment)
        return TensorDataset(crops, mask, labels, torch.arange(labels.shape[0]))

    def setup(self, stage: str | None = None) -> None:
        """Crop the rectangles of the train and held-out images (once; later calls reuse them)."""
        if self.train_set is not None:
            return
        from dlsr_torch.data import CornellDataset

        from dlsr_torch.detection.prior import SizePrior

        dataset = CornellDataset(self.data_dir)
        self.train_images, self.val_images = self._split(dataset)
        # the detectors' (w, h) prior from the training images' grasps, stored beside the model
        # as `dlsr-grasp train` stores it (DLSRModule.on_train_end)
        self.size_prior = SizePrior.from_dataset(dataset, self.train_images.tolist()).to_dict()
        self.train_set = self._crops(dataset, self.train_images, self.random_negatives, self.rotated_negatives, self.augment)
        labels = self.train_set.tensors[2]
        if bool(labels.all()) or not bool(labels.any()):  # all() holds for no crops too
            from dlsr_torch.errors import ConfigError

            # found here, not in the SVM epoch after the standardizer, ZCA and dictionary ran
            kinds = "no rectangle" if labels.numel() == 0 else ("grasps only" if bool(labels.all()) else "non-grasps only")
            raise ConfigError(f"the training images of fold {self.fold} ({len(self.train_images)} images) give {kinds} "
                              f"({labels.numel()} crops): the SVM needs both classes; add negatives (data.random_negatives) "
                              "or other images")
        self.val_set = self._crops(dataset, self.val_images) if self.val_images.numel() else None

    def train_dataloader(self) -> DataLoader:
        assert self.train_set is not None, "call setup() first"
        sampler = EpochSeededSampler(len(self.train_set), self.seed)
        return DataLoader(self.train_set, batch_size=self.batch_size, sampler=sampler, num_workers=self.num_workers)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            return []  # fold = -1: nothing held out, Lightning skips validation
        return DataLoader(self.val_set, batch_size=self.batch_size, shuffle=False, num_workers=self.num_workers)

