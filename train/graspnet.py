"""Lightning training of :class:`dlsr_torch.graspnet.GraspNet`, DLSR-initialized or from random init.

    python -m train.graspnet fit --config configs/graspnet/dlsr_init.yaml
    python -m train.graspnet fit --config configs/graspnet/random_init.yaml

:class:`GraspViewDataModule` turns every image of a Cornell-layout root into its view
(:func:`dlsr_torch.graspnet.image_view`) and target maps (:func:`dlsr_torch.graspnet.grasp_targets`)
once, and splits the images into one outer fold image-wise or object-wise (the folds of
:mod:`dlsr_torch.data.splits`, as the recognition and detection CVs use).

:class:`GraspNetModule` with ``init="dlsr"`` learns, at the start of fitting and without labels, a
two-layer :class:`~dlsr_torch.stacking.StackedDLSR` (NKM dictionaries, ST coders) on random
24x24 windows of the *training* views, and loads it into the network's first two layers
(:meth:`GraspNet.load_stack`); ``init="random"`` keeps PyTorch's default initialization. Then
everything trains end to end with Adam: BCE on the quality logit, smooth-L1 on the angle and
size maps at the positive pixels, both over the valid view pixels only (those the decoder can
pick). Training batches are flipped at random (horizontal and
vertical, with the normals' x / y and the angle maps' sign flipped to match), seeded by
``(seed, global step)`` so a resumed run sees the same batches. A run resumed from a checkpoint
keeps the checkpoint's weights (the stack is not learned again) and its ``history``.

Validation: the top-1 decoded grasp of each held-out view, mapped back to the image, judged by
the rectangle metric against the image's positives (``val_accuracy``), with the wall time since
the start of training (``elapsed_s``); :attr:`GraspNetModule.history` keeps one row per epoch.
"""

from __future__ import annotations

import math
import time
from typing import Any, Literal

import lightning.pytorch as pl
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, TensorDataset

from dlsr_torch.errors import ConfigError
from train.datamodule import EpochSeededSampler, mix_seed

__all__ = ["GraspViewDataModule", "GraspNetModule", "main"]

#: channel indices of the normals' x and y components (dlsr_torch.channels order R G B K D Nx Ny Nz)
_NX, _NY = 5, 6


class GraspViewDataModule(pl.LightningDataModule):
    """Views and target maps of a Cornell-layout root, one outer fold held out.

    Args:
        data_dir: the dataset root. split: ``"image"`` or ``"object"``. n_folds, fold, seed:
            the outer fold (``fold=-1``: train on everything).
        view_size: window side in image pixels; scale: view pixels per image pixel.
        batch_size: views per batch.
    """

    def __init__(self, data_dir: str = "../shared/cornell", split: Literal["image", "object"] = "image", n_folds: int = 5,
                 fold: int = 0, seed: int = 0, view_size: int = 320, scale: float = 0.25, batch_size: int = 8):
        super().__init__()
        if split not in ("image", "object"):
            raise ConfigError(f"split must be 'image' or 'object', got {split!r}")
        if not isinstance(fold, int) or not -1 <= fold < n_folds:
            raise ConfigError(f"fold must be -1 or in [0, n_folds={n_folds}), got {fold!r}")
        self.save_hyperparameters()
        self.data_dir, self.split, self.n_folds, self.fold, self.seed = data_dir, split, n_folds, fold, seed
        self.view_size, self.scale, self.batch_size = view_size, scale, batch_size
        self.views = None

    def prepare_views(self) -> None:
        """Views, masks, targets and the positives of every image (once per data module)."""
        if self.views is not None:
            return
        from dlsr_torch.data import CornellDataset
        from dlsr_torch.geometry import corners_to_centre
        from dlsr_torch.graspnet import grasp_targets, image_view

        ds = CornellDataset(self.data_dir)
        views, masks, targets, self.meta, self.positives = [], [], [], [], []
        for i in range(len(ds)):
            s = ds[i]
            v = image_view(s.rgb, s.depth, s.depth_mask, size=self.view_size, scale=self.scale, image_id=ds.image_ids[i])
            side = v.channels.shape[-1]
            views.append(v.channels)
            masks.append(v.mask)
            targets.append(grasp_targets(v.to_view(corners_to_centre(s.positives.double())), side, side))
            self.meta.append((v.origin, v.scale))
            self.positives.append(s.positives.double())
        self.views, self.masks, self.targets = torch.stack(views), torch.stack(masks), torch.stack(targets)
        self.dataset_size = len(ds)
        self.object_ids = ds.object_ids

    def setup(self, stage: str | None = None) -> None:
        from dlsr_torch.data import image_wise_folds, object_wise_folds

        self.prepare_views()
        n = self.dataset_size
        if self.fold == -1:
            self.train_index, self.val_index = torch.arange(n), torch.zeros(0, dtype=torch.long)
        else:
            folds = image_wise_folds(n, n_folds=self.n_folds, seed=self.seed) if self.split == "image" else object_wise_folds(self.object_ids, n_folds=self.n_folds, seed=self.seed)
            tr, va = folds[self.fold]
            self.train_index, self.val_index = torch.as_tensor(tr, dtype=torch.long), torch.as_tensor(va, dtype=torch.long)

    def input_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-channel mean and std ``(C,)`` over the valid pixels of the training views."""
        v, m = self.views[self.train_index], self.masks[self.train_index]
        w = m[:, None].float()
        count = w.sum(dim=(0, 2, 3))
        mean = (v * w).sum(dim=(0, 2, 3)) / count
        var = (((v - mean[None, :, None, None]) ** 2) * w).sum(dim=(0, 2, 3)) / count
        return mean, var.sqrt()

    def train_dataloader(self) -> DataLoader:
        i = self.train_index
        ds = TensorDataset(self.views[i], self.masks[i], self.targets[i])
        return DataLoader(ds, batch_size=self.batch_size, sampler=EpochSeededSampler(len(ds), self.seed))

    def val_dataloader(self) -> DataLoader | list:
        if self.val_index.numel() == 0:
            return []
        ds = TensorDataset(self.val_index)
        return DataLoader(ds, batch_size=self.batch_size, shuffle=False)


def _flip(views, masks, targets, g: torch.Generator):
    """Random horizontal / vertical flips of a batch, consistent across channels and maps."""
    views, masks, targets = views.clone(), masks.clone(), targets.clone()
    for dim, normal in ((3, _NX), (2, _NY)):
        sel = torch.rand(views.shape[0], generator=g) < 0.5
        if sel.any():
            views[sel] = views[sel].flip(dim)
            views[sel, normal] = -views[sel, normal]
            masks[sel] = masks[sel].flip(dim - 1)
            targets[sel] = targets[sel].flip(dim)
            targets[sel, 2] = -targets[sel, 2]  # a mirror turns theta into -theta: sin 2t changes sign
    return views, masks, targets


class GraspNetModule(pl.LightningModule):
    """:class:`~dlsr_torch.graspnet.GraspNet` trained end to end (see the module docstring).

    Args:
        init: ``"dlsr"`` (first two layers from a stacked dictionary) or ``"random"``.
        k1, k2, tau1, tau2, head_channels: the network (:class:`GraspNet`).
        lr, weight_decay: Adam's.
        stack_windows: random 24x24 training windows the stack is learned on.
        learner_iter: Lloyd passes of the NKM learners.
        seed: of the windows, the learners and the flips.
    """

    def __init__(self, init: Literal["dlsr", "random"] = "dlsr", k1: int = 32, k2: int = 32, tau1: float = 0.25, tau2: float = 0.25,
                 head_channels: int = 32, lr: float = 3e-3, weight_decay: float = 1e-4, stack_windows: int = 1000,
                 learner_iter: int = 20, seed: int = 0):
        super().__init__()
        if init not in ("dlsr", "random"):
            raise ConfigError(f"init must be 'dlsr' or 'random', got {init!r}")
        self.save_hyperparameters()
        from dlsr_torch.graspnet import GraspNet

        with torch.random.fork_rng():  # the init (of the head, and all of it for "random") depends on seed only
            torch.manual_seed(seed)
            self.net = GraspNet(k1, k2, tau1=tau1, tau2=tau2, head_channels=head_channels)
        self.register_buffer("initialized", torch.tensor(False))
        self.history: list[dict[str, float]] = []
        self._t0: float | None = None
        self._hits: list[tuple[int, bool]] = []  # (image index, top-1 right)

    # -- initialization ------------------------------------------------------------------------
    def _random_windows(self, views, masks, n: int, size: int = 24) -> tuple[torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(mix_seed(self.hparams.seed, 17))
        b, _, h, w = views.shape
        idx = torch.randint(0, b, (n,), generator=g)
        ys = torch.randint(0, h - size + 1, (n,), generator=g)
        xs = torch.randint(0, w - size + 1, (n,), generator=g)
        win = torch.stack([views[i, :, y : y + size, x : x + size] for i, y, x in zip(idx.tolist(), ys.tolist(), xs.tolist())])
        wm = torch.stack([masks[i, y : y + size, x : x + size] for i, y, x in zip(idx.tolist(), ys.tolist(), xs.tolist())])
        return win, wm

    def learn_stack(self, views: torch.Tensor, masks: torch.Tensor):
        """The two-layer NKM/ST stack on random windows of ``views`` (no labels)."""
        from dlsr_torch.stacking import LayerConfig, StackedDLSR

        hp = self.hparams
        kw = {"max_iter": hp.learner_iter}
        first = LayerConfig(n_channels=8, patch_size=6, n_components=hp.k1, learner="nkm", coder="st", tau=hp.tau1,
                            pool_size=3, pool_stride=2, learner_kwargs=kw, seed=hp.seed)
        second = LayerConfig(n_channels=2 * hp.k1, patch_size=2, n_components=hp.k2, learner="nkm", coder="st", tau=hp.tau2,
                             learner_kwargs=kw, seed=hp.seed + 1)
        win, wm = self._random_windows(views, masks, hp.stack_windows)
        return StackedDLSR([first, second]).fit(win, wm)

    def on_fit_start(self) -> None:
        # Lightning restores a checkpoint after `setup` and before `on_fit_start`: a resumed run
        # has `initialized` set and the checkpoint's input statistics and weights, and does not
        # learn the stack again (it would be overwritten)
        if bool(self.initialized):
            return
        dm = self.trainer.datamodule
        mean, std = dm.input_stats()
        self.net.set_input_stats(mean, std)
        if self.hparams.init == "dlsr":
            i = dm.train_index
            self.net.load_stack(self.learn_stack(dm.views[i], dm.masks[i]))
        self.initialized.fill_(True)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # DDP broadcast rank 0's weights when it wrapped the module, before this: every rank
            # learned the same stack from the same seeds, and rank 0's copy makes them equal bit for bit
            for t in self.state_dict().values():
                if t.is_floating_point():  # weights and input statistics (`initialized` is True on every rank)
                    torch.distributed.broadcast(t, src=0)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["graspnet_history"] = [dict(row) for row in self.history]
        checkpoint["graspnet_elapsed_s"] = time.perf_counter() - self._t0 if self._t0 is not None else 0.0

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # a resumed run keeps the epochs' rows and counts elapsed_s from the first start
        self.history = [dict(row) for row in checkpoint.get("graspnet_history", [])]
        self._t0 = time.perf_counter() - float(checkpoint.get("graspnet_elapsed_s", 0.0))

    # -- training ------------------------------------------------------------------------------
    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    def loss(self, out: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """BCE of the quality logit, averaged over the ``valid`` pixels ``(B, H, W)`` bool (all
        when None), plus smooth-L1 of the angle and size maps at the valid positive pixels.
        Invalid pixels (no depth, or outside the image) are never decoded
        (:func:`~dlsr_torch.graspnet.decode_grasps` takes peaks only at valid pixels), so they
        take no part in the loss either; a batch without a valid pixel gives a zero loss."""
        if valid is None:
            valid = torch.ones_like(targets[:, 0], dtype=torch.bool)
        pos = (targets[:, 0] > 0.5) & valid
        bce_all = F.binary_cross_entropy_with_logits(out[:, 0], targets[:, 0], reduction="none")
        n_valid = valid.sum()
        bce = (bce_all * valid).sum() / n_valid.clamp_min(1)
        if pos.any():
            reg = F.smooth_l1_loss(out[:, 1:].permute(0, 2, 3, 1)[pos], targets[:, 1:].permute(0, 2, 3, 1)[pos])
        else:
            reg = out[:, 1:].sum() * 0.0
        return bce + reg

    def on_train_start(self) -> None:
        if self._t0 is None:
            self._t0 = time.perf_counter()

    def training_step(self, batch, batch_idx):
        views, masks, targets = batch
        g = torch.Generator().manual_seed(mix_seed(self.hparams.seed, self.global_step))
        views, masks, targets = _flip(views, masks, targets, g)
        out = self.net(self.net.normalize(views, masks))
        loss = self.loss(out, targets, masks)
        self.log("train_loss", loss, prog_bar=True, batch_size=views.shape[0])
        return loss

    # -- validation: top-1 under the rectangle metric ------------------------------------------
    @torch.no_grad()
    def detect_views(self, views: torch.Tensor, masks: torch.Tensor, top_k: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-k rectangles ``(B, k, 5)`` in view pixels and their scores ``(B, k)``."""
        from dlsr_torch.graspnet import decode_grasps

        out = self.net(self.net.normalize(views, masks))
        return decode_grasps(out, top_k=top_k, valid=masks)

    def validation_step(self, batch, batch_idx):
        from dlsr_torch.evaluation.detection import detection_success
        from dlsr_torch.geometry import centre_to_corners
        from dlsr_torch.graspnet.views import view_to_image

        dm = self.trainer.datamodule
        (index,) = batch
        index = index.cpu()  # Lightning moved the batch to the module's device; the views stay on the CPU
        rects, _ = self.detect_views(dm.views[index].to(self.device), dm.masks[index].to(self.device))
        for j, i in enumerate(index.tolist()):
            origin, scale = dm.meta[i]
            r = view_to_image(rects[j, :1].double().cpu(), origin, scale)
            self._hits.append((i, bool(detection_success(centre_to_corners(r), dm.positives[i]))))

    def on_validation_epoch_end(self) -> None:
        from train.metrics import held_out_accuracy

        hits, self._hits = self._hits, []
        # each held-out image once, summed over the DDP ranks (whose DistributedSampler pads
        # with repeated images); a collective, so every rank calls it, with or without hits
        index = torch.tensor([i for i, _ in hits], dtype=torch.long, device=self.device)
        correct = torch.tensor([h for _, h in hits], dtype=torch.bool, device=self.device)
        acc = held_out_accuracy(index, correct, len(self.trainer.datamodule.meta))
        if math.isnan(acc):  # nothing validated on any rank
            return
        elapsed = time.perf_counter() - self._t0 if self._t0 is not None else 0.0
        self.log("val_accuracy", acc, prog_bar=True, sync_dist=True)  # equal on every rank
        self.log("elapsed_s", elapsed)
        if not self.trainer.sanity_checking:
            self.history.append({"epoch": int(self.current_epoch), "val_accuracy": acc, "elapsed_s": elapsed})


def main(args: list[str] | None = None, run: bool = True):
    """``python -m train.graspnet {fit,validate} --config configs/graspnet/<init>.yaml``."""
    from lightning.pytorch.cli import LightningCLI

    return LightningCLI(GraspNetModule, GraspViewDataModule, save_config_kwargs={"overwrite": True}, args=args, run=run)


if __name__ == "__main__":
    main()
