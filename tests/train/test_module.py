"""End-to-end Lightning training of the recognition pipeline on a tiny synthetic Cornell folder:
the saved model folder, resuming from ``last.ckpt``, and the documented errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("lightning")

import lightning.pytorch as pl  # noqa: E402
from lightning.pytorch.callbacks import Callback, ModelCheckpoint  # noqa: E402
from lightning.pytorch.loggers import CSVLogger  # noqa: E402

from dlsr_torch.errors import ConfigError  # noqa: E402
from dlsr_torch.pipeline import PipelineConfig  # noqa: E402
from train import CornellDataModule, DLSRRecognitionModule  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "recognition"


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    from dlsr_torch.data import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("tiny") / "cornell", n_images=8, seed=0, height=240, width=320)


@pytest.fixture(scope="module")
def tiny_data(tiny_root) -> CornellDataModule:
    """One data module shared by the runs of this file (its crops are computed once)."""
    dm = CornellDataModule(str(tiny_root), split="image", n_folds=4, fold=0, seed=0, crop_size=12, batch_size=32)
    dm.setup("fit")
    return dm


def tiny_model(**changes) -> DLSRRecognitionModule:
    cfg = PipelineConfig.from_yaml(CONFIGS / "tiny.yaml").to_dict()
    cfg.update(changes)
    return DLSRRecognitionModule(**cfg)


class StopAfter(Callback):
    """Stop training cleanly at the end of epoch ``epoch`` (an interruption)."""

    def __init__(self, epoch: int):
        self.epoch = epoch

    def on_train_epoch_end(self, trainer, pl_module):
        if trainer.current_epoch == self.epoch:
            trainer.should_stop = True


def make_trainer(root: Path, max_epochs: int, *callbacks: Callback, name: str = "run") -> pl.Trainer:
    """A trainer with the recognition configs' checkpoint callback (configs/recognition/*.yaml)."""
    ckpt = ModelCheckpoint(save_last=True, save_top_k=1, every_n_epochs=1, save_on_train_epoch_end=True)
    return pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=max_epochs,
        logger=CSVLogger(str(root), name=name),
        callbacks=[ckpt, *callbacks],
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        log_every_n_steps=1,
    )


def fitted_state(model: DLSRRecognitionModule) -> dict[str, torch.Tensor]:
    keep = ("recognizer.", "learner.")
    return {k: v.detach().clone() for k, v in model.state_dict().items() if k.startswith(keep)}


@pytest.fixture(scope="module")
def full_run(tiny_data, tmp_path_factory):
    """An uninterrupted fit with two dictionary epochs (3 + 2 epochs)."""
    root = tmp_path_factory.mktemp("runs")
    model = tiny_model(dictionary_epochs=2)
    trainer = make_trainer(root, 5, name="full")
    trainer.fit(model, datamodule=tiny_data)
    return model, trainer


def test_fit_saves_a_model_that_loads_and_scores_like_the_trained_one(full_run, tiny_data, tiny_root):
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.io import load_model

    model, trainer = full_run
    assert model.recognizer.is_fitted
    assert model.recognizer.features.dictionary.shape == (16, 8 * 4 * 4)
    folder = Path(trainer.log_dir) / "model"
    assert (folder / "model.json").is_file() and (folder / "model.safetensors").is_file()
    assert (Path(trainer.log_dir) / "checkpoints" / "last.ckpt").is_file()
    loaded = load_model(folder)
    assert loaded.config == model.config
    sample = CornellDataset(str(tiny_root))[int(tiny_data.val_images[0])]
    corners = torch.cat([sample.positives, sample.negatives])
    expected = model.recognizer.cpu().score_rectangles(sample, corners)
    torch.testing.assert_close(loaded.score_rectangles(sample, corners), expected, rtol=0, atol=0)
    # the validation accuracy logged is that of the saved model on the held-out crops
    crops, mask, labels, index = tiny_data.val_set.tensors
    assert torch.equal(index, torch.arange(labels.shape[0]))
    acc = (loaded.predict(crops, mask) == labels).double().mean()
    assert float(trainer.callback_metrics["val_accuracy"]) == pytest.approx(float(acc), abs=1e-6)
    # the folder holds what the detection verbs read, as `dlsr-grasp train`'s do: the size prior of
    # the training images' grasps; and the epochs run (3 + 2 dictionary epochs)
    from dlsr_torch.detection.prior import SizePrior
    from dlsr_torch.io import model_extra

    extra = model_extra(folder)
    want = SizePrior.from_dataset(CornellDataset(str(tiny_root)), tiny_data.train_images.tolist()).to_dict()
    assert extra["size_prior"] == want and extra["epochs"] == 5 and extra["dictionary_epochs"] == 2


def test_dictionary_is_the_learner_output_with_unit_rows(full_run):
    model, _ = full_run
    d = model.recognizer.features.dictionary
    torch.testing.assert_close(d, model.learner.components_.float())
    torch.testing.assert_close(d.norm(dim=1), torch.ones(d.shape[0]))
    # two mini-batch k-means passes: every batch of both dictionary epochs made a step
    assert int(model.learner.n_iter_) == 2 * 3


@pytest.mark.parametrize("stop_after", [pytest.param(1, marks=pytest.mark.slow), 2])
def test_resume_from_last_ckpt_equals_uninterrupted_run(full_run, tiny_data, tmp_path, stop_after):
    """Interrupted after the whitening epoch (1) or the first dictionary epoch (2): the resumed run
    ends with the same standardizer, ZCA, learner state, dictionary, SVM and val accuracy."""
    reference, ref_trainer = full_run
    first = tiny_model(dictionary_epochs=2)
    t1 = make_trainer(tmp_path, 5, StopAfter(stop_after), name="interrupted")
    t1.fit(first, datamodule=tiny_data)
    assert first.current_epoch == stop_after + 1 and not first.recognizer.is_fitted
    ckpt = Path(t1.log_dir) / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    resumed = tiny_model(dictionary_epochs=2)  # a fresh process would start from a fresh module
    torch.manual_seed(1234)  # the global RNG must not matter
    t2 = make_trainer(tmp_path, 5, name="resumed")
    t2.fit(resumed, datamodule=tiny_data, ckpt_path=str(ckpt))
    got, want = fitted_state(resumed), fitted_state(reference)
    assert got.keys() == want.keys()
    for k in want:
        torch.testing.assert_close(got[k], want[k].to(got[k].device), rtol=0, atol=0, msg=k)
    assert float(t2.callback_metrics["val_accuracy"]) == float(ref_trainer.callback_metrics["val_accuracy"])


def test_checkpoint_holds_the_streaming_state(full_run):
    model, trainer = full_run
    state = torch.load(Path(trainer.log_dir) / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]
    for key in (
        "recognizer.features.standardizer.sumsq_",
        "recognizer.features.whitening.outer_",
        "learner.sums_",
        "learner.counts_",
        "learner.cluster_centers_",
        "recognizer.svm.coef_",
    ):
        assert key in state and state[key].numel() > 0, key


class CrashAt(Callback):
    """Raise at the start of epoch ``epoch``: an interruption that never reaches ``on_train_end``
    (a killed job), unlike :class:`StopAfter`. Records the checkpoints found at each epoch start."""

    def __init__(self, epoch: int):
        self.epoch = epoch
        self.seen: list[list[str]] = []

    def on_train_epoch_start(self, trainer, pl_module):
        folder = Path(trainer.log_dir) / "checkpoints"
        self.seen.append(sorted(p.name for p in folder.glob("last*.ckpt")) if folder.is_dir() else [])
        if trainer.current_epoch == self.epoch:
            raise RuntimeError("killed")


def test_an_epoch_end_writes_last_ckpt_and_a_crashed_run_resumes_from_it(full_run, tiny_data, tmp_path):
    """last.ckpt is written at every epoch end, not only when training ends: a run killed in epoch
    3 resumes from the end of epoch 2 and ends as the uninterrupted one. (With no optimizer
    ``global_step`` stayed 0, Lightning's ModelCheckpoint skipped every epoch end as already
    saved, and a killed run left no checkpoint at all.)"""
    reference, ref_trainer = full_run
    crash = CrashAt(3)
    t1 = make_trainer(tmp_path, 5, crash, name="crashed")
    with pytest.raises(RuntimeError, match="killed"):
        t1.fit(tiny_model(dictionary_epochs=2), datamodule=tiny_data)
    assert crash.seen == [[], ["last.ckpt"], ["last.ckpt"], ["last.ckpt"]]
    ckpt = Path(t1.log_dir) / "checkpoints" / "last.ckpt"
    saved = torch.load(ckpt, weights_only=False)
    assert saved["epoch"] == 2 and saved["global_step"] == 3 * 3  # 3 batches per epoch
    resumed = tiny_model(dictionary_epochs=2)
    t2 = make_trainer(tmp_path, 5, name="resumed")
    t2.fit(resumed, datamodule=tiny_data, ckpt_path=str(ckpt))
    got, want = fitted_state(resumed), fitted_state(reference)
    for k in want:
        torch.testing.assert_close(got[k], want[k].to(got[k].device), rtol=0, atol=0, msg=k)
    assert float(t2.callback_metrics["val_accuracy"]) == float(ref_trainer.callback_metrics["val_accuracy"])
    # the finished run's own last.ckpt has nothing left to resume: said, not a silent no-op
    done = Path(t2.log_dir) / "checkpoints" / "last.ckpt"
    with pytest.raises(ConfigError, match=r"is of a finished run \(all 5 epochs"):
        make_trainer(tmp_path, 5, name="again").fit(tiny_model(dictionary_epochs=2), datamodule=tiny_data, ckpt_path=str(done))
    # validate scores the checkpoint's model, and refuses a module with none
    v = make_trainer(tmp_path, 5, name="val")
    metrics = v.validate(tiny_model(dictionary_epochs=2), datamodule=tiny_data, ckpt_path=str(done), verbose=False)
    assert metrics[0]["val_accuracy"] == float(ref_trainer.callback_metrics["val_accuracy"])
    with pytest.raises(ConfigError, match="validate needs a trained model"):
        make_trainer(tmp_path, 5, name="val0").validate(tiny_model(dictionary_epochs=2), datamodule=tiny_data, verbose=False)


def test_max_epochs_must_be_three_plus_dictionary_epochs(tiny_data, tmp_path):
    trainer = make_trainer(tmp_path, 4)
    with pytest.raises(ConfigError, match=r"max_epochs is 4.*3 \+ dictionary_epochs = 5.*max_epochs=5 or model.dictionary_epochs=1"):
        trainer.fit(tiny_model(dictionary_epochs=2), datamodule=tiny_data)
    # below 4 no dictionary_epochs fits: only max_epochs is suggested
    with pytest.raises(ConfigError, match=r"max_epochs is 2.*set trainer.max_epochs=4 \(at least 4"):
        make_trainer(tmp_path, 2).fit(tiny_model(), datamodule=tiny_data)


def test_crop_size_must_match_the_data(tiny_data, tmp_path):
    trainer = make_trainer(tmp_path, 4)
    with pytest.raises(ConfigError, match=r"data.crop_size \(12\) differs from model.crop_size \(24\)"):
        trainer.fit(tiny_model(crop_size=24), datamodule=tiny_data)


@pytest.mark.parametrize("name, value", [("random_negatives", 5), ("rotated_negatives", 2), ("augment", ["turn"])])
def test_negatives_and_augment_must_match_the_data(tiny_data, tmp_path, name, value):
    """The data module makes the training crops and the saved model records the model's
    options: a model told of negatives or copies the data never made is refused."""
    trainer = make_trainer(tmp_path, 4)
    with pytest.raises(ConfigError, match=rf"data.{name} .* differs from model.{name}"):
        trainer.fit(tiny_model(**{name: value}), datamodule=tiny_data)


def test_validation_inside_the_svm_epoch_waits_for_all_its_features(tiny_data, tmp_path):
    """With val_check_interval 0.5 Lightning validates halfway through the SVM epoch: the SVM
    was fitted there on the first half of the crops and refitted on the second half only
    (coefficients 0.12 off, a logged train accuracy of 1.0 for 0.73). It is fitted once, on
    every training crop's features."""
    model = tiny_model()
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_epochs=4, logger=False, enable_checkpointing=False, default_root_dir=str(tmp_path),
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0, val_check_interval=0.5)
    trainer.fit(model, datamodule=tiny_data)
    crops, mask, labels, _ = tiny_data.train_set.tensors
    rec = model.recognizer
    feats = rec.features(crops, mask)
    import copy

    ref = copy.deepcopy(rec)
    ref.fit_head(feats, labels.bool())
    torch.testing.assert_close(rec.svm.coef_, ref.svm.coef_, atol=1e-8, rtol=0)
    assert model.train_accuracy == pytest.approx(float((rec.predict(crops, mask) == labels).double().mean()))


def test_learner_steps_are_at_most_the_learners_batch_size():
    """Under DDP the ranks agree on the fewest rows any has (3000 here): a rank with 5000 took
    12 steps of 416-417 rows, not of the learner's 256, so its ODL steps were larger. It takes
    a random 3000 of them, in steps of at most 256; a rank with just its share keeps its order."""
    from train.module import learner_steps

    rows = torch.arange(5000, dtype=torch.float64)[:, None].expand(-1, 4).contiguous()
    chunks = learner_steps(rows, 3000, 256, torch.Generator().manual_seed(0))
    assert len(chunks) == 12 and max(c.shape[0] for c in chunks) <= 256
    taken = torch.cat(chunks)[:, 0]
    assert taken.shape == (3000,) and taken.unique().numel() == 3000 and taken.max() > 3000
    torch.testing.assert_close(torch.cat(learner_steps(rows[:3000], 3000, 256, torch.Generator().manual_seed(0))), rows[:3000])


def test_phases_by_epoch():
    m = tiny_model(dictionary_epochs=3)
    assert m.n_epochs == 6
    assert [m.phase(e) for e in range(6)] == ["standardize", "whiten", "dictionary", "dictionary", "dictionary", "svm"]


def test_hyperparameters_are_the_pipeline_config_plus_dictionary_epochs():
    import dataclasses
    import inspect

    names = list(inspect.signature(DLSRRecognitionModule.__init__).parameters)[1:]
    assert names == [f.name for f in dataclasses.fields(PipelineConfig)] + ["dictionary_epochs"]
    m = tiny_model()
    assert set(m.hparams) == set(names)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"dictionary_epochs": 0}, "dictionary_epochs must be a positive integer"),
        ({"learner": "pca"}, "unknown learner 'pca'"),
        ({"learner_kwargs": {"seed": 3}}, r"learner_kwargs must not set \['seed'\]"),
        ({"learner_kwargs": {"max_itr": 3}}, r"learner_kwargs \['max_itr'\] are not options of the nkm learner"),
    ],
)
def test_bad_options(changes, match):
    with pytest.raises(ConfigError, match=match):
        tiny_model(**changes)


def test_datamodule_folds_and_batches(tiny_data, tiny_root):
    from dlsr_torch.data import CornellDataset, image_wise_folds

    dm = tiny_data
    train_idx, val_idx = image_wise_folds(8, n_folds=4, seed=0)[0]
    assert dm.train_images.tolist() == train_idx.tolist() and dm.val_images.tolist() == val_idx.tolist()
    crops, mask, labels, index = next(iter(dm.train_dataloader()))
    assert crops.shape == (32, 8, 12, 12) and crops.dtype == torch.float32
    # each crop's position in its set (a shuffled batch), which DDP de-duplicates by
    assert index.dtype == torch.int64 and len(set(index.tolist())) == 32 and int(index.max()) < len(dm.train_set)
    torch.testing.assert_close(crops, dm.train_set.tensors[0][index], rtol=0, atol=0)
    assert mask.shape == (32, 12, 12) and mask.dtype == torch.bool and labels.dtype == torch.bool
    assert labels.any() and not labels.all()
    # the shuffle depends on (seed, epoch) only
    s = dm.train_dataloader().sampler
    s.set_epoch(3)
    order = list(s)
    s.set_epoch(0)
    assert list(s) != order
    s.set_epoch(3)
    assert list(s) == order and sorted(order) == list(range(len(dm.train_set)))
    everything = CornellDataModule(str(tiny_root), n_folds=4, fold=-1, crop_size=12)
    train_all, held_out = everything._split(CornellDataset(str(tiny_root)))
    assert train_all.tolist() == list(range(8)) and held_out.numel() == 0
    assert everything.val_dataloader() == []
    objects = CornellDataModule(str(tiny_root), split="object", n_folds=2, fold=1, crop_size=12)
    ds = CornellDataset(str(tiny_root))
    tr, te = objects._split(ds)
    assert {ds.object_ids[i] for i in tr.tolist()}.isdisjoint(ds.object_ids[i] for i in te.tolist())
    # random negatives go into the training set only
    more = CornellDataModule(str(tiny_root), split="image", n_folds=4, fold=0, seed=0, crop_size=12, random_negatives=5)
    more.setup()
    assert len(more.train_set) == len(dm.train_set) + 5 * len(dm.train_images)
    assert int(more.train_set.tensors[2].sum()) == int(dm.train_set.tensors[2].sum())
    assert len(more.val_set) == len(dm.val_set)
    # so do the turned copies of the training grasps
    from dlsr_torch.pipeline import rotated_negative_rectangles

    turned = CornellDataModule(str(tiny_root), split="image", n_folds=4, fold=0, seed=0, crop_size=12, rotated_negatives=3)
    turned.setup()
    n_turned = sum(rotated_negative_rectangles(ds[int(i)].positives, 3).shape[0] for i in turned.train_images)
    assert n_turned > 0 and len(turned.train_set) == len(dm.train_set) + n_turned
    assert int(turned.train_set.tensors[2].sum()) == int(dm.train_set.tensors[2].sum())
    assert len(turned.val_set) == len(dm.val_set)
    # and the symmetry copies of the training crops
    copied = CornellDataModule(str(tiny_root), split="image", n_folds=4, fold=0, seed=0, crop_size=12, augment=["mirror", "turn"])
    copied.setup()
    assert copied.augment == ["turn", "mirror"] and len(copied.train_set) == 4 * len(dm.train_set)
    assert torch.equal(copied.train_set.tensors[2], dm.train_set.tensors[2].repeat(4))
    assert torch.equal(copied.train_set.tensors[0][: len(dm.train_set)], dm.train_set.tensors[0])
    assert len(copied.val_set) == len(dm.val_set)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"split": "scene"}, "split must be 'image' or 'object'"),
        ({"fold": 5}, r"fold must be -1 .* \[0, n_folds=5\)"),
        ({"n_folds": 1}, "n_folds must be an integer >= 2"),
        ({"batch_size": 0}, "batch_size must be an integer >= 1"),
        ({"rotated_negatives": 4}, "rotated_negatives must be an integer in 0..3"),
        ({"augment": ["flip"]}, r"unknown augment \['flip'\]"),
    ],
)
def test_datamodule_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        CornellDataModule("nowhere", **kwargs)


def test_patch_norm_reaches_the_whitening_epoch(tiny_data, tmp_path):
    """With ``patch_norm`` the ZCA epoch whitens the normalized patches: the fitted ZCA is the
    one of the training crops' normalized patches (and not that of the plain ones)."""
    from dlsr_torch.patches import ZCAWhitening, extract_patches, normalize_patches

    model = tiny_model(patch_norm="standardize")
    make_trainer(tmp_path, 4, name="pn").fit(model, datamodule=tiny_data)
    feats, cfg = model.recognizer.features, model.config
    assert feats.standardizer.patch_norm == "standardize"
    crops, mask, _, _ = tiny_data.train_set.tensors
    x, m = extract_patches(crops, mask, cfg.patch_size)
    x, m = x.reshape(-1, cfg.n_features), m.reshape(-1, cfg.n_features)
    normed = feats.standardizer.transform(x, m)
    ref = ZCAWhitening(eps=cfg.zca_eps).fit(normed, m)
    torch.testing.assert_close(feats.whitening.whitening_, ref.whitening_, rtol=1e-6, atol=1e-8)
    from dlsr_torch.patches import standardize

    unnormed = standardize(x, feats.standardizer.mean_features().to(x.dtype), feats.standardizer.std_features().to(x.dtype), m)
    torch.testing.assert_close(normalize_patches(unnormed, m, cfg.n_channels, "standardize", cfg.patch_norm_eps), normed)
    assert (ZCAWhitening(eps=cfg.zca_eps).fit(unnormed, m).whitening_ - ref.whitening_).abs().max() > 1e-2


def test_a_run_over_many_training_images_compiles_its_coders(tiny_data, tmp_path, monkeypatch):
    """As ``dlsr-grasp train``: over ``COMPILE_MIN_IMAGES`` training images or more (lowered to
    4 here; this data module trains on 6) the steps run in ``_compile.compiling(True)``, so the
    batched coders that leave compiling to the library (OMP here, in the SVM epoch and in
    validation) run their compiled kernels; ``DLSR_COMPILE=0`` keeps them eager."""
    from dlsr_torch import _compile
    from dlsr_torch.coding.omp import _omp_codes

    calls = []

    def recording(*args):  # stands in for the compiled kernel: the same codes, counted
        calls.append(1)
        return _omp_codes(*args)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"omp_codes": recording})
    monkeypatch.setattr(_compile, "COMPILE_MIN_IMAGES", 4)
    assert len(tiny_data.train_images) >= 4
    monkeypatch.delenv("DLSR_COMPILE", raising=False)
    compiled = tiny_model(coder="omp")
    make_trainer(tmp_path, 4, name="compiled").fit(compiled, datamodule=tiny_data)
    assert compiled._compile is True and calls
    n = len(calls)
    assert not _compile.default_compile(torch.device("cpu"))  # nothing outlives the steps
    monkeypatch.setenv("DLSR_COMPILE", "0")
    eager = tiny_model(coder="omp")
    make_trainer(tmp_path, 4, name="eager").fit(eager, datamodule=tiny_data)
    assert eager._compile is False and len(calls) == n
    torch.testing.assert_close(eager.recognizer.svm.coef_, compiled.recognizer.svm.coef_)


def test_training_crops_of_one_class_are_refused_at_setup(tiny_root, tmp_path):
    """Training images with grasps only (no cneg rectangle, no made negatives) are refused when
    the data are set up, not in the SVM epoch after the standardizer, ZCA and dictionary ran."""
    import shutil

    root = tmp_path / "cornell"
    shutil.copytree(tiny_root, root)
    for f in root.rglob("*cneg.txt"):
        f.write_text("")
    dm = CornellDataModule(str(root), split="image", n_folds=4, fold=0, seed=0, crop_size=12, batch_size=32)
    with pytest.raises(ConfigError, match=r"fold 0 \(6 images\) give grasps only .*both classes"):
        dm.setup("fit")
    made = CornellDataModule(str(root), split="image", n_folds=4, fold=0, seed=0, crop_size=12, batch_size=32, random_negatives=2)
    made.setup("fit")  # random non-grasps make the second class
    assert not bool(made.train_set.tensors[2].all())
