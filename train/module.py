"""The DLSR recognition pipeline (Trottier, Giguère, Chaib-draa, WACV 2017) trained by Lightning.

Nothing here is learned by gradient descent: every stage is a streaming statistic, so
:class:`DLSRRecognitionModule` uses manual optimization with no optimizer and one phase per epoch
(``max_epochs = 3 + dictionary_epochs``):

====================  ===========================================================================
epoch                 phase
====================  ===========================================================================
0                     ``ChannelStandardizer.partial_fit`` on every patch of every batch
                      (masked entries excluded); finalized at epoch end.
1                     ``ZCAWhitening.partial_fit`` on the fully valid standardized patches;
                      finalized at epoch end.
2 … 2 + D − 1         ``learner.partial_fit`` on whitened fully valid patches, a seeded random
                      subsample of each batch so that an epoch offers at most
                      ``max_train_patches`` patches; the subsample of a batch is cut into steps of
                      the learner's own ``batch_size`` (ODL's η, k-means' mini-batch).
3 + D − 1 (last)      features of every batch; the L2-SVM is fitted on all of them (all-gathered
                      under DDP, each crop once) once the epoch's batches are done, before
                      validation.
====================  ===========================================================================

Under ``partial_fit`` the learners are their streaming versions, which differ from the batch
``fit`` of :meth:`dlsr_torch.pipeline.DLSRFeatures.fit`:

* ``nkm`` / ``gsvq``: mini-batch k-means (Sculley, WWW 2010; per-centre rate ``1 / count``)
  seeded by k-means++ on the first batch, instead of exact Lloyd passes;
* ``odl0`` / ``odl1``: Mairal et al. (2010) Algorithm 1, one step per learner batch, several
  epochs = several passes over (fresh subsamples of) the data;
* ``rp`` / ``r``: need a single pass; dictionary epochs after the first are no-ops (the random
  patches' reservoir is not part of the checkpoint, so a second pass could not resume exactly).

Standardization and ZCA use every training patch, while :meth:`DLSRFeatures.fit` fits ZCA on the
``max_train_patches`` subsample: the dictionaries are therefore close to, not equal to, the batch
pipeline's.

Resuming: the standardizer's and ZCA's float64 sums, the learner's state (centres, sums, counts,
ODL's ``A``/``B``, step counters) are registered buffers and land in the checkpoint; every random
draw comes from a generator seeded by ``(seed, epoch, batch index, rank)``. A run resumed from an
end-of-epoch checkpoint (``last.ckpt``) therefore ends with the same dictionary, SVM and
validation accuracy as an uninterrupted one. Mid-epoch checkpoints are not supported.

When training ends the fitted :class:`~dlsr_torch.pipeline.GraspRecognizer` is written with
:func:`dlsr_torch.io.save_model` to ``<log_dir>/model/`` (beside LightningCLI's ``config.yaml``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info

from dlsr_torch.errors import ConfigError
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig
from train.datamodule import mix_seed

__all__ = ["DLSRRecognitionModule", "PHASES"]

PHASES = ("standardize", "whiten", "dictionary", "svm")

# Learners that only need one pass over the data (Coates, Lee, Ng 2011: random baselines).
_ONE_PASS = ("rp", "r")


def learner_steps(rows: torch.Tensor, n_rows: int, step: int, generator: torch.Generator) -> list[torch.Tensor]:
    """A batch's learner steps: ``n_rows`` of its ``rows`` ``(R, P)`` (a random subset when it
    has more), cut into ``ceil(n_rows / step)`` chunks of at most ``step`` rows, the learner's
    own ``batch_size`` (ODL's η, k-means' mini-batch). Under DDP every rank passes the agreed
    ``n_rows`` (the fewest any rank has), so the ranks take the same number of steps, each of
    the learner's size; cutting all of a rank's rows into that many steps made the steps of a
    rank with more rows larger than ``step``."""
    if rows.shape[0] > n_rows:
        rows = rows[torch.randperm(rows.shape[0], generator=generator)[:n_rows].to(rows.device)]
    return list(torch.tensor_split(rows, max(1, math.ceil(n_rows / step))))


class DLSRRecognitionModule(pl.LightningModule):
    """Lightning training of :class:`dlsr_torch.pipeline.GraspRecognizer`, one stage per epoch.

    The arguments are the fields of :class:`dlsr_torch.pipeline.PipelineConfig` (see there) plus
    ``dictionary_epochs``, the number of ``partial_fit`` passes of the dictionary learner. The
    trainer must run ``max_epochs = 3 + dictionary_epochs``.

    Batches are ``(crops (B, C, S, S), crop_mask (B, S, S), labels (B,) bool)``.

    Attributes:
        recognizer: the :class:`GraspRecognizer` being trained (standardizer, ZCA, dictionary,
            coder, SVM).
        learner: the dictionary learner (a submodule: its streaming state is checkpointed).
    """

    def __init__(
        self,
        learner: str = "nkm",
        coder: str = "n",
        n_components: int = 300,
        alpha: float = 0.1,
        n_nonzero_coefs: int = 5,
        tau: float = 0.0,
        C: float = 1.0,
        crop_size: int = 24,
        patch_size: int = 6,
        n_channels: int = 8,
        zca_eps: float = 0.1,
        patch_norm: str = "none",
        patch_norm_eps: float = 0.1,
        max_train_patches: int = 200_000,
        learner_kwargs: dict[str, Any] | None = None,
        chunk_size: int = 256,
        random_negatives: int = 0,
        rotated_negatives: int = 0,
        augment: list[str] = [],  # noqa: B006 (never mutated: check_augment copies it)
        seed: int = 0,
        dictionary_epochs: int = 1,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.automatic_optimization = False
        if isinstance(dictionary_epochs, bool) or not isinstance(dictionary_epochs, int) or dictionary_epochs < 1:
            raise ConfigError(f"dictionary_epochs must be a positive integer, got {dictionary_epochs!r}")
        learner_kwargs = dict(learner_kwargs or {})  # names checked by PipelineConfig (check_learner_kwargs)
        self.config = PipelineConfig(
            learner=learner, coder=coder, n_components=n_components, alpha=alpha, n_nonzero_coefs=n_nonzero_coefs,
            tau=tau, C=C, crop_size=crop_size, patch_size=patch_size, n_channels=n_channels, zca_eps=zca_eps,
            patch_norm=patch_norm, patch_norm_eps=patch_norm_eps,
            max_train_patches=max_train_patches, learner_kwargs=learner_kwargs, chunk_size=chunk_size,
            random_negatives=random_negatives, rotated_negatives=rotated_negatives, augment=augment or [],
            seed=seed,
        )
        self.dictionary_epochs = dictionary_epochs
        self.recognizer = GraspRecognizer(self.config)
        self.learner = self._make_learner()
        # torch's DistributedDataParallel (which Lightning's "ddp" wraps the module in) refuses a
        # module without a trainable parameter; this one is never used (no backward ever runs).
        self.ddp_anchor = torch.nn.Parameter(torch.zeros(1))
        self._features: list[torch.Tensor] = []
        self._labels: list[torch.Tensor] = []
        self._index: list[torch.Tensor] = []  # the SVM epoch's crop indices (DDP pads with repeats)
        self._val: list[tuple[torch.Tensor, torch.Tensor]] = []  # (index, correct) per validation batch
        self.train_accuracy: float | None = None
        # whether the steps compile the batched coders: on_fit_start decides from the number of
        # training images (dlsr_torch._compile.default_compile); off for a module used outside a fit
        self._compile = False

    def _make_learner(self) -> torch.nn.Module:
        from dlsr_torch.dictionaries import make_learner
        from dlsr_torch.dictionaries.unsupervised import learner_options

        cfg = self.config
        kwargs = learner_options(cfg.learner, cfg.learner_kwargs, alpha=cfg.alpha, n_nonzero_coefs=cfg.n_nonzero_coefs)
        # The learner draws from this generator, re-seeded before every partial_fit (see
        # _reseed), so its draws do not depend on how many batches ran in this process.
        self._learner_gen = torch.Generator()
        return make_learner(cfg.learner, n_components=cfg.n_components, seed=self._learner_gen, **kwargs)

    # -- phases ------------------------------------------------------------------------------
    @property
    def n_epochs(self) -> int:
        """The number of epochs a full fit takes: ``3 + dictionary_epochs``."""
        return 3 + self.dictionary_epochs

    def phase(self, epoch: int | None = None) -> str:
        """The phase of ``epoch`` (default: the current one), one of :data:`PHASES`."""
        e = self.current_epoch if epoch is None else epoch
        if e == 0:
            return "standardize"
        if e == 1:
            return "whiten"
        if e < 2 + self.dictionary_epochs:
            return "dictionary"
        return "svm"

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Nothing is trained by gradient descent: a zero-rate SGD on the DDP anchor alone, stepped
        once per batch (:meth:`training_step`) so that ``trainer.global_step`` counts the batches.
        Lightning counts manual optimization's steps by optimizer steps, and its
        ``ModelCheckpoint`` skips an epoch end whose ``global_step`` it has saved already: with no
        optimizer it stayed 0 and ``last.ckpt`` was written only when the run ended, so an
        interrupted run left nothing to resume from (2026-12-25)."""
        return torch.optim.SGD([self.ddp_anchor], lr=0.0)

    def on_fit_start(self) -> None:
        if self.trainer.max_epochs != self.n_epochs:
            fix = f"set trainer.max_epochs={self.n_epochs}"
            if self.trainer.max_epochs is not None and self.trainer.max_epochs >= 4:
                fix += f" or model.dictionary_epochs={self.trainer.max_epochs - 3}"
            else:
                fix += " (at least 4: one epoch per phase)"
            raise ConfigError(
                f"trainer.max_epochs is {self.trainer.max_epochs}, but this model trains in 3 + dictionary_epochs = "
                f"{self.n_epochs} epochs (standardize, whiten, {self.dictionary_epochs} dictionary pass(es), SVM); {fix}"
            )
        if self.trainer.ckpt_path is not None and self.recognizer.is_fitted:
            # the weights are restored by now (the loops' progress is not): an SVM is fitted only
            # at the end of the last epoch, so this checkpoint is of a finished run, and Lightning
            # would end at once ("max_epochs reached") with no model written
            raise ConfigError(
                f"the checkpoint {self.trainer.ckpt_path} is of a finished run (all {self.n_epochs} epochs, its SVM "
                "fitted): there is nothing to resume; its model is in the model/ folder of that run's log directory")
        dm = getattr(self.trainer, "datamodule", None)
        from dlsr_torch import _compile

        # a run over 8 training images or more compiles the batched coders (LARS, OMP) and the
        # learners on them, unless DLSR_COMPILE=0, as dlsr-grasp train does
        n_images = len(dm.train_images) if dm is not None and getattr(dm, "train_images", None) is not None else None
        self._compile = _compile.default_compile(self.device, n_images)
        # the data make the training crops, the model records how in model.json: they must agree
        # (the CLI links them; the Python API does not)
        for name in ("crop_size", "random_negatives", "rotated_negatives", "augment"):
            if dm is not None and hasattr(dm, name) and getattr(dm, name) != getattr(self.config, name):
                raise ConfigError(f"data.{name} ({getattr(dm, name)!r}) differs from model.{name} ({getattr(self.config, name)!r}); "
                                  "set both to the same value (the saved model records the model's)")

    def on_train_epoch_start(self) -> None:
        phase = self.phase()
        if phase == "standardize":
            self.recognizer.features.standardizer.reset()
        elif phase == "whiten":
            self.recognizer.features.whitening.reset()
        elif phase == "svm":
            self._features, self._labels, self._index = [], [], []

    # -- one step ----------------------------------------------------------------------------
    def training_step(self, batch: tuple[torch.Tensor, ...], batch_idx: int) -> None:
        from dlsr_torch import _compile

        with _compile.compiling(self._compile):
            self._training_step(batch, batch_idx)
        self.optimizers().step()  # no gradient, no update: counts the batch (configure_optimizers)
        return None

    def _training_step(self, batch: tuple[torch.Tensor, ...], batch_idx: int) -> None:
        from dlsr_torch.patches import extract_patches

        crops, mask, labels, index = batch
        feats = self.recognizer.features
        phase = self.phase()
        if phase == "svm":
            self._features.append(feats(crops, mask).detach())
            self._labels.append(labels.detach())
            self._index.append(index.detach())
            return None
        p = self.config.n_features
        if phase == "standardize":
            x, m = extract_patches(crops, mask, self.config.patch_size)
            feats.standardizer.partial_fit(x.reshape(-1, p), m.reshape(-1, p))
        elif phase == "whiten":
            x, m = extract_patches(crops, mask, self.config.patch_size)
            z = feats.standardizer.transform(x, m)
            feats.whitening.partial_fit(z.reshape(-1, p), m.reshape(-1, p))
        else:
            self._dictionary_step(crops, mask, batch_idx)
        return None

    def _dictionary_step(self, crops: torch.Tensor, mask: torch.Tensor, batch_idx: int) -> None:
        cfg = self.config
        if cfg.learner in _ONE_PASS and self.current_epoch > 2:
            return  # one pass is the whole algorithm
        w, m = self.recognizer.features.patches(crops, mask)
        rows = w.reshape(-1, cfg.n_features)[m.reshape(-1, cfg.n_features).all(dim=1)]
        world = self.trainer.world_size
        n_batches = self.trainer.num_training_batches
        # floor: n_batches * world budgets never exceed max_train_patches in one epoch
        budget = max(1, cfg.max_train_patches // max(1, int(n_batches) * world)) if math.isfinite(n_batches) else cfg.max_train_patches
        g = torch.Generator().manual_seed(mix_seed(cfg.seed, self.current_epoch, batch_idx, self.global_rank))
        if rows.shape[0] > budget:
            rows = rows[torch.randperm(rows.shape[0], generator=g)[:budget].to(rows.device)]
        if self.learner.components_.dim() != 2:
            # First step: the whole subsample, so initialisation (k-means++, K data rows) sees
            # as many rows as possible; learners broadcast rank 0's initial atoms under DDP.
            self._reseed(batch_idx, -1)
            self.learner.partial_fit(rows)
        else:
            step = getattr(self.learner, "batch_size", budget)
            n_rows = min(budget, rows.shape[0])
            if world > 1:
                # each step is a collective: every rank takes as many as the rank with the fewest
                # rows can fill (a short last batch, such as one crop, has fewer than the budget)
                agreed = torch.tensor([n_rows], dtype=torch.int64, device=rows.device)
                torch.distributed.all_reduce(agreed, op=torch.distributed.ReduceOp.MIN)
                n_rows = int(agreed)
            for j, chunk in enumerate(learner_steps(rows, n_rows, step, g)):
                if chunk.shape[0] == 0:
                    if world > 1:
                        raise RuntimeError(
                            f"rank {self.global_rank} has no fully valid patch in batch {batch_idx} of epoch {self.current_epoch} "
                            "(every crop of the batch has padding or missing depth on every patch); its learner step is a "
                            "collective the other ranks wait in"
                        )
                    continue
                self._reseed(batch_idx, j)
                self.learner.partial_fit(chunk)

    def _reseed(self, batch_idx: int, step: int) -> None:
        self._learner_gen.manual_seed(mix_seed(self.config.seed, 1, self.current_epoch, batch_idx, step))

    # -- epoch ends ---------------------------------------------------------------------------
    def _reduce_sum(self, *tensors: torch.Tensor) -> None:
        if self.trainer.world_size > 1:
            for t in tensors:
                t.copy_(self.trainer.strategy.reduce(t, reduce_op="sum"))

    def on_train_epoch_end(self) -> None:
        phase = self.phase()
        feats = self.recognizer.features
        if phase == "standardize":
            s = feats.standardizer
            self._reduce_sum(s.count_, s.sum_, s.sumsq_)
            s.finalize()
        elif phase == "whiten":
            z = feats.whitening
            self._reduce_sum(z.sum_, z.outer_, z.count_)
            z.finalize()
        elif phase == "dictionary":
            if self.learner.components_.dim() != 2:  # random patches: fewer than K rows offered
                raise ConfigError(
                    f"the dictionary epoch offered {type(self.learner).__name__} too few fully valid patches for "
                    f"n_components={self.config.n_components}; raise max_train_patches or use more training images"
                )
            feats.dictionary = self.learner.components_.detach().to(torch.float32).clone()
        else:
            self._fit_svm()
            if self.train_accuracy is not None:
                self.log("train_accuracy", self.train_accuracy, sync_dist=True)  # equal on every rank

    def _fit_svm(self) -> None:
        """Fit the L2-SVM on the features of the whole last epoch (once)."""
        from train.metrics import first_visits

        if not self._features:
            return
        x, y, index = torch.cat(self._features), torch.cat(self._labels), torch.cat(self._index)
        self._features, self._labels, self._index = [], [], []
        if self.trainer.world_size > 1:
            # The DistributedSampler pads every rank to the same count (shapes agree) by repeating
            # crops from the start of its list: keep each crop's first copy, in crop order, so the
            # SVM sees the training set once, as in one process.
            x = self.all_gather(x).reshape(-1, x.shape[-1])
            y = self.all_gather(y.to(torch.uint8)).reshape(-1).bool()  # gloo has no bool collectives
            first = first_visits(self.all_gather(index).reshape(-1))
            x, y = x[first], y[first]
        self.recognizer.fit_head(x, y)
        pred = self.recognizer.svm.decision_function(x.double()) > 0
        self.train_accuracy = float((pred == y.bool()).double().mean())

    # -- validation ------------------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        # Lightning validates after the last training batch but before on_train_epoch_end. A
        # validation inside the SVM epoch (val_check_interval < 1) comes before all its features
        # are in: the SVM is fitted at the last batch only, and validated from then on.
        if self.trainer.state.fn == "fit" and self.phase() == "svm" and self.trainer.is_last_batch:
            self._fit_svm()

    def on_validation_start(self) -> None:
        if self.trainer.state.fn == "validate" and not self.recognizer.is_fitted:
            # `validate` alone scores an untrained model: nothing to report
            raise ConfigError("validate needs a trained model: pass --ckpt_path with the last.ckpt of a run that "
                              "reached its SVM epoch (python -m train validate --config ... --ckpt_path ...)")

    def validation_step(self, batch: tuple[torch.Tensor, ...], batch_idx: int) -> None:
        if not self.recognizer.is_fitted:
            return None
        from dlsr_torch import _compile

        crops, mask, labels, index = batch
        with _compile.compiling(self._compile):
            predicted = self.recognizer.predict(crops, mask)
        self._val.append((index.detach(), (predicted == labels.bool()).detach()))
        return None

    def on_validation_epoch_end(self) -> None:
        from train.metrics import held_out_accuracy

        visits, self._val = self._val, []
        if not self.recognizer.is_fitted:
            return  # the same on every rank: before the SVM phase nothing is validated
        index = torch.cat([i for i, _ in visits]) if visits else torch.zeros(0, dtype=torch.long, device=self.device)
        correct = torch.cat([c for _, c in visits]) if visits else torch.zeros(0, dtype=torch.bool, device=self.device)
        # every held-out crop once, summed over the ranks (a collective: every rank calls it)
        loader = self.trainer.val_dataloaders
        loader = loader[0] if isinstance(loader, (list, tuple)) else loader
        acc = held_out_accuracy(index, correct, len(loader.dataset))
        if not math.isnan(acc):
            self.log("val_accuracy", acc, sync_dist=True, prog_bar=True)  # equal on every rank

    # -- results -------------------------------------------------------------------------------
    def model_dir(self) -> Path:
        """``<log_dir>/model``: where :meth:`on_train_end` saves the fitted recognizer."""
        root = self.trainer.log_dir or self.trainer.default_root_dir
        return Path(root) / "model"

    def on_train_end(self) -> None:
        from dlsr_torch.io import save_model

        folder = self.model_dir()  # on every rank: trainer.log_dir is a collective under DDP
        if not self.recognizer.is_fitted or not self.trainer.is_global_zero:
            return  # interrupted before the SVM phase: nothing to save
        # at on_train_end Lightning's current_epoch already counts the last epoch as completed
        extra = {"dictionary_epochs": self.dictionary_epochs, "epochs": self.current_epoch}
        if self.train_accuracy is not None:
            extra["train_accuracy"] = self.train_accuracy
        val = self.trainer.callback_metrics.get("val_accuracy")
        if val is not None:
            extra["val_accuracy"] = float(val)
        prior = getattr(getattr(self.trainer, "datamodule", None), "size_prior", None)
        if prior is not None:  # read by the detection verbs, as for `dlsr-grasp train`'s folders
            extra["size_prior"] = prior
        save_model(self.recognizer, folder, extra=extra)
        rank_zero_info(f"model saved to {folder}")  # with no logger, the trainer's default_root_dir (the working directory)
