"""A 2-process CPU (gloo) DDP run of ``python -m train fit`` on the tiny case (slow: every rank
crops the data and the processes share the machine's cores)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


# ODL-0 with eta = 2 and a budget above every batch's patches: a rank's learner steps are as
# many as the rank with the fewest rows can fill (agreed by an all-reduce), where a count from the
# budget alone left ranks with empty steps (and the other rank waiting in the collective)
ODL_SMALL_STEPS = ["--model.learner", "odl0", "--model.coder", "omp", "--model.max_train_patches", "1000000",
                   "--model.learner_kwargs", "{batch_size: 64}"]


@pytest.mark.slow
@pytest.mark.distributed
# On these 8 images (99 crops) fold 1 holds out an odd count (23) and fold 0 trains on one (73),
# so that the DistributedSampler pads that set with a repeated crop on 2 ranks.
@pytest.mark.parametrize("extra, fold", [([], 1), (ODL_SMALL_STEPS, 0)], ids=["nkm", "odl0_steps_from_the_fewest_rows"])
def test_two_process_ddp_fit_saves_a_loadable_model(tmp_path, extra, fold):
    from dlsr_torch.data import write_synthetic_dataset
    from dlsr_torch.io import load_model

    data = write_synthetic_dataset(tmp_path / "cornell", n_images=8, seed=0, height=240, width=320)
    cmd = [
        sys.executable, "-m", "train", "fit", "--config", str(ROOT / "configs/recognition/tiny.yaml"),
        "--data.data_dir", str(data), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
        "--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu",
        "--trainer.enable_progress_bar", "false", "--data.fold", str(fold), *extra,
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    run = tmp_path / "runs" / "tiny" / "version_0"
    model = load_model(run / "model")
    assert model.is_fitted and model.config.n_components == 16
    assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    # val_accuracy counts each held-out crop once, and the SVM saw each training crop once (its
    # training accuracy is over the training set): the DistributedSampler pads an odd set with a
    # repeated crop, which a per-batch mean synced over the ranks, and the gathered features,
    # counted twice
    import csv

    from dlsr_torch.io import model_extra
    from train import CornellDataModule

    dm = CornellDataModule(str(data), split="image", n_folds=4, fold=fold, seed=0, crop_size=12)
    dm.setup()
    crops, mask, labels, _ = dm.val_set.tensors
    logged = [float(r["val_accuracy"]) for r in csv.DictReader((run / "metrics.csv").open()) if r.get("val_accuracy")]
    assert logged
    assert logged[-1] == pytest.approx(float((model.predict(crops, mask) == labels).double().mean()), abs=1e-6)  # logged as float32
    tcrops, tmask, tlabels, _ = dm.train_set.tensors
    train_acc = float((model.predict(tcrops, tmask) == tlabels).double().mean())
    assert model_extra(run / "model")["train_accuracy"] == pytest.approx(train_acc, abs=1e-9)
    # the SVM is the one fitted here on the same dictionary's features of each training crop once
    # (in crop order); a padded repeat would weigh one crop twice and move the weights
    ref = load_model(run / "model")
    ref.fit_head(ref.features(tcrops, tmask), tlabels.bool())
    torch.testing.assert_close(model.svm.coef_, ref.svm.coef_, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(model.svm.intercept_, ref.svm.intercept_, rtol=1e-6, atol=1e-9)
    odd = {"val": labels.shape[0] % 2, "train": tlabels.shape[0] % 2}
    assert odd == ({"val": 1, "train": 0} if fold == 1 else {"val": 0, "train": 1}), odd


@pytest.mark.slow
@pytest.mark.distributed
def test_two_process_ddp_graspnet_learns_the_stack_and_validates_every_image(tmp_path):
    """GraspNet under 2-process gloo DDP: the stack is learned in on_fit_start (after DDP wrapped
    the module) and rank 0's weights are broadcast; val_accuracy is the one-process accuracy of
    the saved weights on the 5 held-out images (the sampler repeats one on the second rank). With
    one epoch of this tiny network the old per-rank value happened to agree as well: the counting
    itself is checked in test_metrics.py and by the recognition runs above."""
    import csv

    from dlsr_torch.data import write_synthetic_dataset

    data = write_synthetic_dataset(tmp_path / "cornell", n_images=10, seed=0, height=240, width=320)
    cmd = [
        sys.executable, "-m", "train.graspnet", "fit", "--config", str(ROOT / "configs/graspnet/dlsr_init.yaml"),
        "--data.data_dir", str(data), "--data.n_folds", "2", "--data.batch_size", "2", "--data.view_size", "160",
        "--model.k1", "8", "--model.k2", "8", "--model.head_channels", "8", "--model.stack_windows", "200",
        "--model.learner_iter", "3", "--trainer.max_epochs", "1", "--trainer.default_root_dir", str(tmp_path / "runs"),
        "--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu",
        "--trainer.enable_progress_bar", "false", "--trainer.logger", "lightning.pytorch.loggers.CSVLogger",
        "--trainer.logger.save_dir", str(tmp_path / "runs"),
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    (metrics,) = (tmp_path / "runs").rglob("metrics.csv")
    logged = [float(r["val_accuracy"]) for r in csv.DictReader(metrics.open()) if r.get("val_accuracy")]
    assert len(logged) == 1
    # the same weights validated in one process, on the same 5 images
    import lightning.pytorch as pl

    from train.graspnet import GraspNetModule, GraspViewDataModule

    (ckpt,) = (tmp_path / "runs").rglob("*.ckpt")
    module = GraspNetModule.load_from_checkpoint(str(ckpt))
    dm = GraspViewDataModule(str(data), n_folds=2, fold=0, view_size=160, batch_size=2)
    trainer = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False, enable_model_summary=False)
    (ref,) = trainer.validate(module, datamodule=dm, verbose=False)
    assert len(dm.val_index) == 5
    assert logged[0] == pytest.approx(ref["val_accuracy"], abs=1e-6)
