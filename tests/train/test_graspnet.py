"""GraspNet through Lightning: the two YAML configs parse, a tiny run trains and validates, and
the DLSR init really puts the stack's dictionaries in the first layers."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("lightning")

from train.graspnet import GraspNetModule, GraspViewDataModule, _flip, main  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "graspnet"


@pytest.mark.parametrize("init", ["dlsr", "random"])
def test_configs_parse(init):
    cli = main(["--config", str(CONFIGS / f"{init}_init.yaml")], run=False)
    assert cli.model.hparams.init == init
    assert cli.datamodule.scale == 0.25 and cli.trainer.max_epochs == 40


def test_flips_keep_views_and_targets_aligned():
    v = torch.randn(4, 8, 8, 8)
    m = torch.rand(4, 8, 8) > 0.3
    t = torch.randn(4, 5, 8, 8)
    g = torch.Generator().manual_seed(0)
    fv, fm, ft = _flip(v, m, t, g)
    for i in range(4):
        for hflip in (False, True):
            for vflip in (False, True):
                ev, em, et = v[i].clone(), m[i].clone(), t[i].clone()
                if hflip:
                    ev, em, et = ev.flip(2), em.flip(1), et.flip(2)
                    ev[5], et[2] = -ev[5], -et[2]
                if vflip:
                    ev, em, et = ev.flip(1), em.flip(0), et.flip(1)
                    ev[6], et[2] = -ev[6], -et[2]
                if torch.equal(fv[i], ev):
                    assert torch.equal(fm[i], em) and torch.equal(ft[i], et)
                    break
            else:
                continue
            break
        else:
            raise AssertionError(f"view {i} is not a flip of the input")


def test_tiny_fit_dlsr_init(synthetic_root, tmp_path):
    import lightning.pytorch as pl

    dm = GraspViewDataModule(str(synthetic_root), n_folds=2, fold=0, batch_size=4)
    module = GraspNetModule(init="dlsr", k1=8, k2=8, head_channels=8, stack_windows=200, learner_iter=5)
    before = module.net.conv1.weight.clone()
    trainer = pl.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path)
    trainer.fit(module, datamodule=dm)
    assert bool(module.initialized) and not torch.equal(module.net.conv1.weight, before)
    assert len(module.history) == 1 and 0.0 <= module.history[0]["val_accuracy"] <= 1.0
    # the stack learned on the same windows, folded in, gives the same first-layer weights before training
    fresh = GraspNetModule(init="dlsr", k1=8, k2=8, head_channels=8, stack_windows=200, learner_iter=5)
    fresh.net.set_input_stats(*dm.input_stats())
    stack = fresh.learn_stack(dm.views[dm.train_index], dm.masks[dm.train_index])
    fresh.net.load_stack(stack)
    again = GraspNetModule(init="dlsr", k1=8, k2=8, head_channels=8, stack_windows=200, learner_iter=5)
    again.trainer = trainer  # on_fit_start reads the data module through the trainer
    again.initialized.fill_(False)
    again.on_fit_start()
    assert torch.equal(again.net.conv1.weight, fresh.net.conv1.weight)
    rects, scores = module.detect_views(dm.views[:2], dm.masks[:2], top_k=3)
    assert rects.shape == (2, 3, 5) and torch.isfinite(rects).all()


def test_loss_counts_only_the_valid_pixels():
    """Invalid view pixels are never decoded, so the loss ignores what the net says there: the BCE
    is averaged over the valid pixels and a positive at an invalid pixel is not regressed."""
    import torch.nn.functional as F

    module = GraspNetModule(init="random", k1=4, k2=4, head_channels=4)
    g = torch.Generator().manual_seed(0)
    out = torch.randn(2, 5, 6, 6, generator=g)
    targets = torch.randn(2, 5, 6, 6, generator=g)
    targets[:, 0] = (torch.rand(2, 6, 6, generator=g) > 0.7).float()
    valid = torch.ones(2, 6, 6, dtype=torch.bool)
    # all valid: the plain mean BCE plus the regression at the positives
    pos = targets[:, 0] > 0.5
    plain = F.binary_cross_entropy_with_logits(out[:, 0], targets[:, 0]) + F.smooth_l1_loss(
        out[:, 1:].permute(0, 2, 3, 1)[pos], targets[:, 1:].permute(0, 2, 3, 1)[pos])
    assert torch.allclose(module.loss(out, targets, valid), plain) and torch.allclose(module.loss(out, targets), plain)
    valid[0, :3] = False
    targets[0, :, 1, 1] = torch.tensor([1.0, 0.5, 0.5, 0.5, 0.5])  # a positive where the view is invalid
    base = module.loss(out, targets, valid)
    changed = out.clone()
    changed[0, :, :3] = 100.0  # anything at the invalid pixels
    assert torch.equal(module.loss(changed, targets, valid), base)
    changed[1, 0, 0, 0] += 5.0  # a valid pixel does count
    assert not torch.equal(module.loss(changed, targets, valid), base)
    assert float(module.loss(out, targets, torch.zeros_like(valid))) == 0.0


def test_bad_options():
    from dlsr_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="init"):
        GraspNetModule(init="imagenet")
    with pytest.raises(ConfigError, match="split"):
        GraspViewDataModule(split="scene")


def test_resume_keeps_the_checkpoint_and_the_history(synthetic_root, tmp_path, monkeypatch):
    """A run resumed from last.ckpt does not learn the stack again (the checkpoint's weights are
    kept) and keeps the first epochs' history rows and elapsed time."""
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint

    def trainer(epochs):
        return pl.Trainer(max_epochs=epochs, logger=False, enable_progress_bar=False, enable_model_summary=False,
                          num_sanity_val_steps=0, default_root_dir=tmp_path,
                          callbacks=[ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True, save_top_k=0)])

    kw = dict(init="dlsr", k1=8, k2=8, head_channels=8, stack_windows=200, learner_iter=5)
    dm = GraspViewDataModule(str(synthetic_root), n_folds=2, fold=0, batch_size=4)
    first = GraspNetModule(**kw)
    trainer(1).fit(first, datamodule=dm)
    assert len(first.history) == 1
    resumed = GraspNetModule(**kw)
    monkeypatch.setattr(GraspNetModule, "learn_stack", lambda *a: (_ for _ in ()).throw(AssertionError("learned again")))
    seen = {}

    class Spy(pl.Callback):
        def on_train_start(self, trainer, module):  # after the restore, before any step
            seen["conv1"] = module.net.conv1.weight.detach().clone()

    t = trainer(2)
    t.callbacks.append(Spy())
    t.fit(resumed, datamodule=GraspViewDataModule(str(synthetic_root), n_folds=2, fold=0, batch_size=4),
          ckpt_path=str(tmp_path / "ckpt" / "last.ckpt"))
    torch.testing.assert_close(seen["conv1"], first.net.conv1.weight.detach(), rtol=0, atol=0)
    assert [r["epoch"] for r in resumed.history] == [0, 1]
    assert resumed.history[0] == first.history[0]
    assert resumed.history[1]["elapsed_s"] > resumed.history[0]["elapsed_s"]
