import json

import pytest
import torch

from dlsr_torch.detection.types import Detections
from dlsr_torch.errors import ConfigError
from dlsr_torch.evaluation.detection import detection_cross_validation, detection_success, evaluate_detection
from dlsr_torch.geometry import centre_to_corners

from tests.detection.conftest import COARSE, TINY, tiny_dataset, tiny_model  # noqa: F401 (fixtures)


def _det(rects):
    rects = torch.tensor(rects, dtype=torch.float64)
    return Detections(rects=rects, corners=centre_to_corners(rects), scores=torch.zeros(len(rects)), n_candidates=len(rects))


def test_detection_success_hand_made():
    truth = centre_to_corners(torch.tensor([[100.0, 100.0, 0.0, 40.0, 20.0]], dtype=torch.float64))
    assert detection_success(_det([[100.0, 100.0, 0.0, 40.0, 20.0]]), truth)
    assert detection_success(_det([[100.0, 100.0, 0.0, 40.0, 20.0]]).corners[0], truth)  # bare corners
    assert not detection_success(_det([[100.0, 100.0, 0.7853981633974483, 40.0, 20.0]]), truth)  # 45 degrees off
    assert not detection_success(_det([[300.0, 300.0, 0.0, 40.0, 20.0]]), truth)  # no overlap
    # only the top-1 counts
    assert not detection_success(_det([[300.0, 300.0, 0.0, 40.0, 20.0], [100.0, 100.0, 0.0, 40.0, 20.0]]), truth)
    assert not detection_success(_det([[100.0, 100.0, 0.0, 40.0, 20.0]]), truth[:0])  # no positives


def test_evaluate_detection_keys(tiny_model, tiny_dataset):
    res = evaluate_detection(tiny_model, tiny_dataset, "exact", indices=[5, 6], progress=False, **COARSE)
    assert set(res) == {"task", "detector", "n_images", "accuracy", "seconds_per_image", "per_image"}
    assert res["task"] == "detection" and res["detector"] == "exact" and res["n_images"] == 2
    assert res["accuracy"] == sum(p["success"] for p in res["per_image"]) / 2
    assert [p["image_id"] for p in res["per_image"]] == [tiny_dataset[5].image_id, tiny_dataset[6].image_id]
    for p in res["per_image"]:
        assert set(p) == {"image_id", "success", "score", "top1", "seconds"} and len(p["top1"]) == 4
    with pytest.raises(ConfigError, match="detector must be one of"):
        evaluate_detection(tiny_model, tiny_dataset, "slow", indices=[5])


def test_a_compiled_detector_is_warmed_up_outside_the_timer(tiny_model, tiny_dataset, monkeypatch):
    from types import SimpleNamespace

    from dlsr_torch.evaluation import detection as evaluation

    real = evaluation.make_detector(tiny_model, "fast", compile=False, **COARSE)
    clock, calls = [0.0], []

    class Compiling:  # the real detector's results on a fake clock: 50 s to build its kernels, 100 s for the
        compile = True  # first detection (what warm_up left: oneDNN plans, say), 1 s after

        def warm_up(self):
            calls.append("warm_up")
            clock[0] += 50.0

        def detect(self, sample):
            calls.append(sample.image_id)
            clock[0] += 100.0 if len(calls) == 2 else 1.0
            return real.detect(sample)

    monkeypatch.setattr(evaluation, "make_detector", lambda *a, **k: Compiling())
    monkeypatch.setattr(evaluation, "time", SimpleNamespace(perf_counter=lambda: clock[0]))
    res = evaluate_detection(tiny_model, tiny_dataset, "fast", indices=[5, 6], progress=False, compile=True)
    ids = [tiny_dataset[5].image_id, tiny_dataset[6].image_id]
    assert calls == ["warm_up", ids[0], *ids] and [p["image_id"] for p in res["per_image"]] == ids
    assert res["warmup_seconds"] == 150.0 and [p["seconds"] for p in res["per_image"]] == [1.0, 1.0]
    assert res["seconds_per_image"] == 1.0
    monkeypatch.undo()  # the real, uncompiled detector: nothing to warm up
    assert "warmup_seconds" not in evaluate_detection(tiny_model, tiny_dataset, "fast", indices=[5], progress=False, compile=False, **COARSE)


def test_images_without_grasps_count_as_misses_and_are_counted(tiny_model, tiny_dataset):
    import dataclasses

    from dlsr_torch.errors import DataWarning

    s = tiny_dataset[5]
    samples = [dataclasses.replace(s, positives=s.positives[:0]), tiny_dataset[6]]
    with pytest.warns(DataWarning, match=rf"1 of 2 image\(s\) have no grasp rectangle and count as misses \({s.image_id}\)"):
        res = evaluate_detection(tiny_model, samples, "fast", progress=False, **COARSE)
    assert res["per_image"][0]["success"] is False and res["n_images"] == 2


@pytest.mark.slow  # 4 dictionary fits + 8 detections: ~2 min on a loaded 2-core machine
def test_detection_cv_resume_equals_uninterrupted(tiny_dataset, tmp_path):
    kw = dict(split="image", n_folds=2, detector="exact", seed=0, progress=False, max_test_images=2, detector_kwargs=COARSE)
    full = detection_cross_validation(tiny_dataset, TINY, **kw)
    assert full["complete"] and len(full["folds"]) == 2 and full["task"] == "detection"
    accs = [f["accuracy"] for f in full["folds"]]
    assert full["accuracy_mean"] == pytest.approx(sum(accs) / 2)
    assert all(f["n_test_images"] == 2 for f in full["folds"])
    ckpt = tmp_path / "cv.json"
    part = detection_cross_validation(tiny_dataset, TINY, checkpoint=ckpt, stop_after=1, **kw)
    assert not part["complete"] and len(json.loads(ckpt.read_text())["folds"]) == 1
    resumed = detection_cross_validation(tiny_dataset, TINY, checkpoint=ckpt, **kw)
    strip = lambda r: [{k: v for k, v in f.items() if k not in ("seconds", "seconds_per_image")} for f in r["folds"]]  # noqa: E731
    assert strip(resumed) == strip(full)
    assert resumed["accuracy_mean"] == full["accuracy_mean"]
    with pytest.raises(ConfigError, match="belongs to another run"):
        detection_cross_validation(tiny_dataset, TINY.replace(C=0.5), checkpoint=ckpt, **kw)
    with pytest.raises(ConfigError, match="belongs to another run"):  # mining is part of the run
        detection_cross_validation(tiny_dataset, TINY, checkpoint=ckpt, hard_negatives=3, **kw)


def test_detection_cv_errors_and_no_work(tiny_dataset, tmp_path):
    with pytest.raises(ConfigError, match="detector must be one of"):
        detection_cross_validation(tiny_dataset, TINY, detector="slow", progress=False)
    with pytest.raises(ConfigError, match="split must be"):
        detection_cross_validation(tiny_dataset, TINY, split="pixel", detector="exact", progress=False)
    with pytest.raises(ValueError, match="max_test_images"):
        detection_cross_validation(tiny_dataset, TINY, detector="exact", max_test_images=0, progress=False)
    res = detection_cross_validation(tiny_dataset, TINY, n_folds=2, detector="exact", stop_after=0, progress=False)
    assert not res["complete"] and res["folds"] == [] and res["accuracy_mean"] != res["accuracy_mean"]  # NaN


def test_detection_cv_with_hard_negatives_runs_one_fold(tiny_dataset, tmp_path):
    kw = dict(split="image", n_folds=2, detector="fast", seed=0, progress=False, max_test_images=1, detector_kwargs=COARSE)
    res = detection_cross_validation(tiny_dataset, TINY, stop_after=1, hard_negatives=3, checkpoint=tmp_path / "c.json", **kw)
    assert len(res["folds"]) == 1 and res["folds"][0]["n_test_images"] == 1
    # the fold's other test images are named, not silently skipped
    from dlsr_torch.evaluation.recognition import _folds

    test_ids = [tiny_dataset.image_ids[i] for i in _folds("image", list(range(len(tiny_dataset))), None, 2, 0)[0][1].tolist()]
    assert [p["image_id"] for p in res["folds"][0]["per_image"]] + res["folds"][0]["test_images_left_out"] == test_ids
    assert json.loads((tmp_path / "c.json").read_text())["hard_negatives"] == 3
    assert res["folds"][0]["mined"]["random"]["mined"][0] > 0 and "detector" not in res["folds"][0]["mined"]
    # then the fold detector's own false positives: a run of its own (checkpoint key), both sources recorded
    both = detection_cross_validation(tiny_dataset, TINY, stop_after=1, hard_negatives=3, detector_negatives=2,
                                      checkpoint=tmp_path / "d.json", **kw)
    mined = both["folds"][0]["mined"]
    assert mined["random"]["n_train"] + mined["detector"]["mined"][0] == mined["detector"]["n_train"]
    assert 0 < mined["detector"]["mined"][0] <= 2 * both["folds"][0]["n_train_images"]
    assert json.loads((tmp_path / "d.json").read_text())["detector_negatives"] == 2
    with pytest.raises(ConfigError, match="belongs to another run"):
        detection_cross_validation(tiny_dataset, TINY, stop_after=1, hard_negatives=3, checkpoint=tmp_path / "d.json", **kw)
    # and its correct candidates as positives: another run again, resuming the old checkpoint is refused
    with pytest.raises(ConfigError, match="belongs to another run"):
        detection_cross_validation(tiny_dataset, TINY, stop_after=1, hard_negatives=3, detector_negatives=2, detector_positives=2,
                                   checkpoint=tmp_path / "d.json", **kw)
    pos = detection_cross_validation(tiny_dataset, TINY, stop_after=1, hard_negatives=3, detector_negatives=2, detector_positives=2,
                                     checkpoint=tmp_path / "p.json", **kw)
    det = pos["folds"][0]["mined"]["detector"]
    assert 0 < det["mined_positives"][0] <= 2 * pos["folds"][0]["n_train_images"]
    assert det["n_train"] == mined["random"]["n_train"] + det["mined"][0] + det["mined_positives"][0]
    assert json.loads((tmp_path / "p.json").read_text())["detector_positives"] == 2
    with pytest.raises(ConfigError, match="detector_positives needs detector_negatives"):
        detection_cross_validation(tiny_dataset, TINY, detector_positives=2, **kw)


def test_detection_cv_with_consensus_records_both_top1s(tiny_dataset, tmp_path):
    kw = dict(split="image", n_folds=2, detector="fast", seed=0, progress=False, max_test_images=2, detector_kwargs=COARSE,
              stop_after=1)
    res = detection_cross_validation(tiny_dataset, TINY, consensus=50, checkpoint=tmp_path / "c.json", **kw)
    fold = res["folds"][0]
    assert fold["accuracy"] == sum(p["success"] for p in fold["per_image"]) / 2
    assert fold["accuracy_score_top1"] == sum(p["success_score_top1"] for p in fold["per_image"]) / 2
    # each image's seconds are kept, so a subset's time can be read back (bench_table2 --test-images)
    assert fold["seconds_per_image"] == pytest.approx(sum(p["seconds"] for p in fold["per_image"]) / 2)
    saved = json.loads((tmp_path / "c.json").read_text())
    assert saved["consensus"] == 50 and saved["consensus_temperature"] == 1.0
    with pytest.raises(ConfigError, match="belongs to another run"):  # consensus is part of the run
        detection_cross_validation(tiny_dataset, TINY, checkpoint=tmp_path / "c.json", **kw)
    # a checkpoint written before consensus existed resumes as consensus = 0
    plain = detection_cross_validation(tiny_dataset, TINY, checkpoint=tmp_path / "p.json", **kw)
    old = json.loads((tmp_path / "p.json").read_text())
    del old["consensus"], old["consensus_temperature"]
    (tmp_path / "p.json").write_text(json.dumps(old))
    again = detection_cross_validation(tiny_dataset, TINY, checkpoint=tmp_path / "p.json", **{**kw, "stop_after": 0})
    assert again["folds"] == plain["folds"] and "accuracy_score_top1" not in plain["folds"][0]
    # the same models: the highest-score top-1 of the consensus run is the plain run's top-1
    assert [p["success_score_top1"] for p in fold["per_image"]] == [p["success"] for p in plain["folds"][0]["per_image"]]
    with pytest.raises(ConfigError, match="temperature"):
        detection_cross_validation(tiny_dataset, TINY, consensus=5, consensus_temperature=-1.0, **kw)


def test_evaluate_detection_with_consensus(tiny_model, tiny_dataset):
    res = evaluate_detection(tiny_model, tiny_dataset, "fast", indices=[5, 6], progress=False, consensus=40, **COARSE)
    plain = evaluate_detection(tiny_model, tiny_dataset, "fast", indices=[5, 6], progress=False, **COARSE)
    assert res["accuracy_score_top1"] == plain["accuracy"]
    assert [p["success_score_top1"] for p in res["per_image"]] == [p["success"] for p in plain["per_image"]]


def test_detection_ranking_is_the_cli_ranking(tiny_model, tiny_dataset):
    from dlsr_torch.detection.consensus import DEFAULT_CONSENSUS_TOP
    from dlsr_torch.detection.prior import SizePrior
    from dlsr_torch.evaluation.detection import detection_ranking

    train = [0, 1, 2, 3]
    rank = detection_ranking(tiny_dataset, train, sizes=COARSE["sizes"])
    assert set(rank) == {"size_prior", "consensus"} and rank["consensus"] == DEFAULT_CONSENSUS_TOP
    # the prior of the training images' grasps alone, on the grid's sides
    want = SizePrior.from_dataset(tiny_dataset, train, sizes=COARSE["sizes"])
    assert rank["size_prior"].sizes == tuple(COARSE["sizes"]) and torch.equal(rank["size_prior"].log_ratio, want.log_ratio)
    other = SizePrior.from_dataset(tiny_dataset, [4, 5, 6, 7], sizes=COARSE["sizes"])
    assert not torch.equal(rank["size_prior"].log_ratio, other.log_ratio)  # the labels it reads matter
    assert detection_ranking(tiny_dataset, train, size_prior=0, consensus=0) == {}
    assert set(detection_ranking(tiny_dataset, train, size_prior=2.0, consensus=0)) == {"size_prior"}
    # a detector built from it ranks as one built by hand
    got = evaluate_detection(tiny_model, tiny_dataset, "fast", indices=[5], progress=False, **COARSE, **rank)
    ref = evaluate_detection(tiny_model, tiny_dataset, "fast", indices=[5], progress=False, **COARSE, size_prior=want,
                             consensus=DEFAULT_CONSENSUS_TOP)
    assert got["per_image"][0]["top1"] == ref["per_image"][0]["top1"]
    with pytest.raises(ConfigError, match="consensus"):
        detection_ranking(tiny_dataset, train, consensus=-1)
    with pytest.raises(ConfigError, match="size_prior"):
        detection_ranking(tiny_dataset, train, size_prior=-1.0)


def test_detection_cv_runs_a_lars_model_as_a_cascade(tiny_dataset, tmp_path):
    """proposals=N: each fold's LARS model gets a proposal model (ST at lambda, its own SVM)
    and re-scores its best N; N is part of the run, and must cover the consensus."""
    from dlsr_torch.evaluation.detection import fit_detection_model
    from dlsr_torch.evaluation.recognition import crops_of_dataset

    lars = TINY.replace(coder="lars", alpha=0.3)
    data = crops_of_dataset(tiny_dataset, size=lars.crop_size, progress=False).subset(torch.arange(4))
    model, kwargs, _ = fit_detection_model(tiny_dataset, lars, data, range(4), detector_kwargs=COARSE, proposals=30)
    prop = kwargs["proposals"]
    assert model.features.coder.name == "lars" and prop.features.coder.name == "st" and kwargs["rescore_top"] == 30
    assert torch.equal(prop.features.dictionary, model.features.dictionary)
    _, plain, _ = fit_detection_model(tiny_dataset, TINY, data, range(4), detector_kwargs=COARSE, proposals=30)
    assert "proposals" not in plain and "rescore_top" not in plain  # KMT has a matmul path: no cascade
    kw = dict(split="image", n_folds=2, detector="fast", seed=0, progress=False, max_test_images=1, detector_kwargs=COARSE,
              stop_after=1, consensus=20)
    res = detection_cross_validation(tiny_dataset, lars, proposals=30, checkpoint=tmp_path / "c.json", **kw)
    assert len(res["folds"]) == 1 and 0.0 <= res["folds"][0]["accuracy"] <= 1.0
    assert json.loads((tmp_path / "c.json").read_text())["proposals"] == 30
    with pytest.raises(ConfigError, match="belongs to another run"):
        detection_cross_validation(tiny_dataset, lars, proposals=40, checkpoint=tmp_path / "c.json", **kw)
    with pytest.raises(ConfigError, match="fewer candidates than the consensus"):
        detection_cross_validation(tiny_dataset, lars, proposals=10, **kw)
    with pytest.raises(ConfigError, match="exact detector"):
        detection_cross_validation(tiny_dataset, lars, proposals=30, **{**kw, "detector": "exact"})


def test_detection_cv_mines_a_lars_model_through_its_cascade(tiny_dataset, monkeypatch):
    """mine_top=R: the fold's proposal model is fitted before the mining, ranks each training
    image's random candidates, and the model scores its best R: the same model as mining by hand
    with fit_with_hard_negatives(proposals=, rescore_top=R)."""
    from dlsr_torch.detection.cascade import fit_proposal_model
    from dlsr_torch.detection.mining import fit_with_hard_negatives
    from dlsr_torch.evaluation.detection import fit_detection_model
    from dlsr_torch.evaluation.recognition import crops_of_dataset
    from dlsr_torch.pipeline import GraspRecognizer

    from dlsr_torch.pipeline import DLSRFeatures

    lars = TINY.replace(coder="lars", alpha=0.3)
    data = crops_of_dataset(tiny_dataset, size=lars.crop_size, progress=False).subset(torch.arange(4))
    coded, forward = [], DLSRFeatures.forward
    monkeypatch.setattr(DLSRFeatures, "forward", lambda self, c, m: coded.append((self.coder.name, c.shape[0])) or forward(self, c, m))
    model, kwargs, mined = fit_detection_model(tiny_dataset, lars, data, range(4), detector_kwargs=COARSE, proposals=30,
                                               hard_negatives=3, mine_top=6, size_prior=0.0)
    monkeypatch.undo()
    assert mined["random"]["mined"] == [12] and kwargs["rescore_top"] == 30
    # LARS coded the training crops, then 6 candidates per training image; ST ranked 300 of each
    assert [n for name, n in coded if name == "lars"] == [data.crops.shape[0]] + [6] * 4
    assert [n for name, n in coded if name == "st"] == [data.crops.shape[0]] + [300] * 4
    by_hand = GraspRecognizer(lars.replace(seed=0))
    by_hand.features.fit(data.crops, data.mask)
    feats = by_hand.features(data.crops, data.mask)
    by_hand.fit_head(feats, data.labels)
    prop = fit_proposal_model(by_hand, data.crops, data.mask, data.labels)
    torch.testing.assert_close(kwargs["proposals"].svm.coef_, prop.svm.coef_)
    fit_with_hard_negatives(by_hand, None, None, None, [tiny_dataset[i] for i in range(4)], per_image=3, seed=0,
                            features=(feats, data.labels.clone()), proposals=prop, rescore_top=6)
    torch.testing.assert_close(model.svm.coef_, by_hand.svm.coef_)
    kw = dict(split="image", n_folds=2, detector="fast", seed=0, progress=False, max_test_images=1, detector_kwargs=COARSE)
    with pytest.raises(ConfigError, match="needs proposals"):
        detection_cross_validation(tiny_dataset, lars, hard_negatives=3, mine_top=6, **kw)
    with pytest.raises(ConfigError, match="fewer candidates than the hard_negatives"):
        detection_cross_validation(tiny_dataset, lars, proposals=30, hard_negatives=8, mine_top=6, **kw)
    with pytest.raises(ConfigError, match="mine_top must be"):
        detection_cross_validation(tiny_dataset, lars, proposals=30, hard_negatives=3, mine_top=-1, **kw)


def test_mining_reads_a_sequence_of_samples_one_at_a_time(tiny_model, tiny_dataset):
    # detection CV hands the mining a Subset of the dataset: it must read each image when it
    # gets to it, not copy them all into a list first (~2.4 MB per 640 x 480 image)
    import copy
    import gc
    import weakref

    from torch.utils.data import Subset

    from dlsr_torch.detection.mining import fit_with_hard_negatives
    from dlsr_torch.pipeline import labelled_crops

    class Tracked:
        def __init__(self):
            self.refs, self.most_alive = [], 0

        def __len__(self):
            return len(tiny_dataset)

        def __getitem__(self, i):
            gc.collect()
            self.most_alive = max(self.most_alive, sum(r() is not None for r in self.refs))
            sample = copy.copy(tiny_dataset[i])
            self.refs.append(weakref.ref(sample))
            return sample

    data = Tracked()
    crops, mask, labels, _ = labelled_crops(tiny_dataset[i] for i in range(4))
    fit_with_hard_negatives(copy.deepcopy(tiny_model), crops, mask, labels, Subset(data, [0, 1, 2, 3]), per_image=2)
    assert len(data.refs) == 4  # every image read once
    assert data.most_alive <= 1  # and at most the one before still held while the next is read


@pytest.mark.parametrize("weight", [-1.0, float("nan"), float("inf"), True])
def test_detection_cv_refuses_a_bad_size_prior_before_any_work(tiny_dataset, weight, monkeypatch):
    from dlsr_torch.evaluation import recognition

    monkeypatch.setattr(recognition, "crops_of_dataset", lambda *a, **k: pytest.fail("crops were cut before the check"))
    with pytest.raises(ConfigError, match="size_prior must be a finite number >= 0"):
        detection_cross_validation(tiny_dataset, TINY, n_folds=2, progress=False, size_prior=weight, detector_kwargs=COARSE)


def test_mining_for_the_exact_detector_passes_the_fast_detector_its_own_options(tiny_dataset):
    """The mining detector is the fast one: an exact-only option in detector_kwargs (share_crops,
    chunk_size) stays with the test detector instead of failing the mining's FastDetector."""
    from dlsr_torch.evaluation.detection import fit_detection_model
    from dlsr_torch.evaluation.recognition import crops_of_dataset

    idx = [0, 1, 2]
    data = crops_of_dataset(tiny_dataset, size=TINY.crop_size, progress=False).subset(idx)
    kw = {**COARSE, "share_crops": True, "chunk_size": 512}
    model, out, mined = fit_detection_model(tiny_dataset, TINY, data, idx, detector_kwargs=kw, detector_negatives=2)
    assert mined["detector"]["source"] == "detector" and mined["detector"]["rounds"] == 1 and sum(mined["detector"]["mined"]) > 0
    assert out["share_crops"] is True and out["chunk_size"] == 512  # the test detector still gets them
