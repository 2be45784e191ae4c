import copy

import pytest
import torch

from dlsr_torch.detection.mining import detector_crops, detector_negative_crops, fit_with_hard_negatives, hard_negative_crops
from dlsr_torch.errors import ConfigError
from dlsr_torch.pipeline import GraspRecognizer, labelled_crops

from tests.detection.conftest import COARSE, TINY


def test_mined_negatives_are_the_best_scoring_non_grasps(tiny_model, tiny_dataset):
    s = tiny_dataset[0]
    g = torch.Generator().manual_seed(0)
    crops, mask, n_fp = hard_negative_crops(tiny_model, s, n_candidates=60, per_image=5, generator=g)
    assert crops.shape == (5, 8, 24, 24) and mask.shape == (5, 24, 24)
    scores = tiny_model.decision_function(crops, mask)
    assert bool((scores[:-1] >= scores[1:]).all())
    assert n_fp == int((scores > 0).sum())
    # the same draws, all scored: the kept five are the top five
    from dlsr_torch.pipeline import random_negative_rectangles, rectangle_crops

    cand = random_negative_rectangles(s.positives, 60, image_size=tuple(s.depth.shape), generator=torch.Generator().manual_seed(0), radius=60.0)
    all_scores = tiny_model.decision_function(*rectangle_crops(s, cand))
    torch.testing.assert_close(scores, torch.sort(all_scores, descending=True).values[:5])


def test_mining_lowers_the_scores_of_what_it_mined(tiny_dataset):
    samples = [tiny_dataset[i] for i in range(6)]
    crops, mask, labels, _ = labelled_crops(samples)
    model = GraspRecognizer(TINY).fit(crops, mask, labels)
    before = copy.deepcopy(model)
    g = torch.Generator().manual_seed(0)
    mined = [hard_negative_crops(before, s, n_candidates=100, per_image=10, generator=g) for s in samples]
    info = fit_with_hard_negatives(model, crops, mask, labels, samples, rounds=1, n_candidates=100, per_image=10, seed=0)
    assert info["rounds"] == 1 and info["mined"] == [sum(c.shape[0] for c, _, _ in mined)]
    assert info["n_train"] == labels.shape[0] + info["mined"][0]
    # the dictionary is kept (unsupervised); only the SVM moved
    assert torch.equal(model.features.dictionary, before.features.dictionary)
    mc = torch.cat([c for c, _, _ in mined])
    mm = torch.cat([m for _, m, _ in mined])
    assert float(model.decision_function(mc, mm).mean()) < float(before.decision_function(mc, mm).mean())
    # the labelled rectangles are still recognised about as well
    acc_before = float((before.predict(crops, mask) == labels).double().mean())
    acc_after = float((model.predict(crops, mask) == labels).double().mean())
    assert acc_after >= acc_before - 0.1


def test_mining_parameter_errors(tiny_model, tiny_dataset):
    with pytest.raises(ConfigError, match="per_image"):
        fit_with_hard_negatives(tiny_model, None, None, None, [], per_image=0)
    with pytest.raises(ConfigError, match="rounds"):
        fit_with_hard_negatives(tiny_model, None, None, None, [], rounds=-1)
    with pytest.raises(ConfigError, match="source"):
        fit_with_hard_negatives(tiny_model, None, None, None, [], source="gt")
    with pytest.raises(ConfigError, match="must be fitted"):
        fit_with_hard_negatives(GraspRecognizer(TINY), None, None, None, [], features=(torch.zeros(1, 2), torch.zeros(1)))
    with pytest.raises(ConfigError, match="positives_per_image needs source='detector'"):
        fit_with_hard_negatives(tiny_model, None, None, None, [], positives_per_image=3)
    with pytest.raises(ConfigError, match="positives_per_image must be"):
        fit_with_hard_negatives(tiny_model, None, None, None, [], source="detector", positives_per_image=-1)


def test_detector_negatives_are_its_best_false_positives(tiny_model, tiny_dataset):
    from dlsr_torch.detection.fast import FastDetector
    from dlsr_torch.geometry import rectangle_metric_batch
    from dlsr_torch.pipeline import rectangle_crops

    s = tiny_dataset[0]
    det = FastDetector(tiny_model, top_k=30, precision="float32", **COARSE)
    crops, mask, n_fp = detector_negative_crops(det, s, per_image=4)
    ranked = det.detect(s)
    wrong = ~rectangle_metric_batch(ranked.corners.double(), s.positives.double())
    assert 0 < crops.shape[0] <= 4 and crops.shape[1:] == (8, 24, 24)
    first = ranked.corners[wrong][: crops.shape[0]]  # the detector's best non-grasps, in its order
    ref_crops, ref_mask = rectangle_crops(s, first.to(s.positives.dtype))
    torch.testing.assert_close(crops, ref_crops)
    assert torch.equal(mask, ref_mask)
    assert n_fp == int((ranked.scores[wrong][: crops.shape[0]] > 0).sum())


def test_detector_mining_continues_from_random_mining(tiny_dataset):
    samples = [tiny_dataset[i] for i in range(4)]
    crops, mask, labels, _ = labelled_crops(samples)
    model = GraspRecognizer(TINY).fit(crops, mask, labels)
    first = fit_with_hard_negatives(model, crops, mask, labels, samples, rounds=1, n_candidates=50, per_image=3, seed=0)
    feats, y = first["features"]
    assert feats.shape[0] == y.shape[0] == first["n_train"] == labels.shape[0] + first["mined"][0]
    kwargs = {**COARSE, "precision": "float32"}
    before = copy.deepcopy(model)
    second = fit_with_hard_negatives(model, None, None, None, samples, per_image=5, source="detector", detector_kwargs=kwargs,
                                     features=first["features"])
    assert second["source"] == "detector" and second["rounds"] == 1
    assert second["n_train"] == first["n_train"] + second["mined"][0] and second["mined"][0] > 0
    new_feats, new_y = second["features"][0][first["n_train"]:], second["features"][1][first["n_train"]:]
    assert int(new_y.sum()) == 0  # all labelled non-grasps
    # the refitted SVM scores what the detector mined lower than the model that mined it
    assert float(model.svm.decision_function(new_feats.double()).mean()) < float(before.svm.decision_function(new_feats.double()).mean())


def test_detector_crops_label_its_best_candidates_by_the_metric(tiny_model, tiny_dataset):
    from dlsr_torch.detection.fast import FastDetector
    from dlsr_torch.geometry import rectangle_metric_batch
    from dlsr_torch.pipeline import rectangle_crops

    s = tiny_dataset[0]
    det = FastDetector(tiny_model, top_k=60, precision="float32", **COARSE)
    crops, mask, labels, n_fp = detector_crops(det, s, negatives=4, positives=3)
    ranked = det.detect(s)
    correct = rectangle_metric_batch(ranked.corners.double(), s.positives.double())
    n_neg, n_pos = min(4, int((~correct).sum())), min(3, int(correct.sum()))
    assert n_pos > 0, "the coarse grid has correct candidates on this image"
    assert labels.tolist() == [False] * n_neg + [True] * n_pos
    # negatives first, then positives, each in the detector's order
    want = torch.cat([ranked.corners[~correct][:n_neg], ranked.corners[correct][:n_pos]])
    ref_crops, ref_mask = rectangle_crops(s, want.to(s.positives.dtype))
    torch.testing.assert_close(crops, ref_crops)
    assert torch.equal(mask, ref_mask)
    assert n_fp == int((ranked.scores[~correct][:n_neg] > 0).sum())
    # negatives only: the old function's crops
    only, only_mask, fp = detector_negative_crops(det, s, per_image=4)
    torch.testing.assert_close(only, crops[:n_neg])
    assert fp == n_fp
    # a detector for another camera: its crops' normals are that camera's, as its maps' were
    from dlsr_torch.channels import CameraIntrinsics

    h, w = s.depth.shape
    cam = CameraIntrinsics(fx=250.0, fy=250.0, cx=w / 2, cy=h / 2, width=w, height=h)
    other = FastDetector(tiny_model, top_k=60, precision="float32", intrinsics=cam, **COARSE)
    got, _, _, _ = detector_crops(other, s, negatives=4, positives=0)
    kept = other.detect(s).corners.double()
    kept = kept[~rectangle_metric_batch(kept, s.positives.double())][:4].to(s.positives.dtype)
    torch.testing.assert_close(got, rectangle_crops(s, kept, intrinsics=cam)[0])


def test_detector_positives_are_added_as_positives(tiny_dataset):
    samples = [tiny_dataset[i] for i in range(4)]
    crops, mask, labels, _ = labelled_crops(samples)
    model = GraspRecognizer(TINY).fit(crops, mask, labels)
    kwargs = {**COARSE, "precision": "float32"}
    before = copy.deepcopy(model)
    info = fit_with_hard_negatives(model, crops, mask, labels, samples, per_image=3, source="detector", detector_kwargs=kwargs,
                                   positives_per_image=2)
    n0 = labels.shape[0]
    new_y = info["features"][1][n0:]
    assert info["mined_positives"][0] == int(new_y.sum()) > 0
    assert info["mined"][0] == int((new_y == 0).sum()) > 0
    assert info["n_train"] == n0 + info["mined"][0] + info["mined_positives"][0]
    new_feats = info["features"][0][n0:]
    pos = new_y.bool()
    # the refit raises the mined positives' scores and lowers the mined negatives' scores
    after_s, before_s = model.svm.decision_function(new_feats.double()), before.svm.decision_function(new_feats.double())
    assert float((after_s - before_s)[pos].mean()) > float((after_s - before_s)[~pos].mean())


def test_mined_crops_get_the_models_symmetry_copies(tiny_model, tiny_dataset):
    from dlsr_torch.crops import symmetry_copies
    from dlsr_torch.detection.fast import FastDetector
    from dlsr_torch.geometry import corners_to_centre

    s = tiny_dataset[0]
    g0, g1 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    plain, plain_mask, fp = hard_negative_crops(tiny_model, s, n_candidates=60, per_image=5, generator=g0)
    copied, copied_mask, fp4 = hard_negative_crops(tiny_model, s, n_candidates=60, per_image=5, generator=g1, augment=["turn"])
    assert fp4 == fp and torch.equal(copied[:5], plain) and torch.equal(copied[5:], plain.flip(-2, -1))
    det = FastDetector(tiny_model, top_k=60, precision="float32", **COARSE)
    crops, mask, labels, n_fp = detector_crops(det, s, negatives=4, positives=3)
    ac, am, al, an = detector_crops(det, s, negatives=4, positives=3, augment=["turn", "mirror"])
    assert an == n_fp and torch.equal(al, labels.repeat(4)) and ac.shape[0] == 4 * crops.shape[0]
    ranked = det.detect(s)
    assert torch.equal(ac[: crops.shape[0]], crops)
    # the mirror copies reflect the normals along each candidate's own plate edge
    from dlsr_torch.geometry import rectangle_metric_batch

    correct = rectangle_metric_batch(ranked.corners.double(), s.positives.double())
    kept = torch.cat([ranked.corners[~correct][:4], ranked.corners[correct][:3]])
    want, _, _ = symmetry_copies(crops, mask, corners_to_centre(kept.double())[:, 2], ["turn", "mirror"])
    torch.testing.assert_close(ac, want)


def test_mining_records_count_rectangles_not_copies(tiny_dataset):
    samples = [tiny_dataset[i] for i in range(3)]
    cfg = TINY.replace(augment=["turn", "mirror"])
    crops, mask, labels, _ = labelled_crops(samples, augment=cfg.augment)
    model = GraspRecognizer(cfg).fit(crops, mask, labels)
    info = fit_with_hard_negatives(model, crops, mask, labels, samples, rounds=1, n_candidates=60, per_image=4, seed=0)
    n_new = info["n_train"] - labels.shape[0]
    assert info["mined"] == [n_new // 4] and n_new == 4 * info["mined"][0] > 0


def test_cascade_mining_keeps_the_models_best_of_the_proposals_best(tiny_dataset):
    """proposals=, rescore_top=R: the proposal model ranks the random candidates, the model
    scores its best R and the kept ones are the model's best of those, the same draws."""
    from dlsr_torch.detection.cascade import fit_proposal_model
    from dlsr_torch.pipeline import random_negative_rectangles, rectangle_crops

    samples = [tiny_dataset[i] for i in range(4)]
    crops, mask, labels, _ = labelled_crops(samples)
    model = GraspRecognizer(TINY.replace(coder="lars", alpha=0.3)).fit(crops, mask, labels)
    # a proposal model that ranks against the model (its head fitted on flipped labels), so the
    # cascade's picks must differ from the model's own best of all the candidates
    prop = fit_proposal_model(model, crops, mask, ~labels)
    s = tiny_dataset[0]
    got, got_mask, n_fp = hard_negative_crops(model, s, n_candidates=60, per_image=5, generator=torch.Generator().manual_seed(0),
                                              proposals=prop, rescore_top=6)
    cand = random_negative_rectangles(s.positives, 60, image_size=tuple(s.depth.shape), generator=torch.Generator().manual_seed(0), radius=60.0)
    c, m = rectangle_crops(s, cand)
    first = torch.sort(prop.decision_function(c, m), descending=True, stable=True).indices[:6]
    scores = model.decision_function(c[first], m[first])
    want = torch.sort(scores, descending=True).values[:5]
    torch.testing.assert_close(model.decision_function(got, got_mask), want)
    assert n_fp == int((want > 0).sum())
    # other rectangles than the model's best of all 60
    assert not torch.allclose(want, torch.sort(model.decision_function(c, m), descending=True).values[:5])
    # fit_with_hard_negatives mines the same way, and reuses the scored features for the refit
    before = copy.deepcopy(model)
    info = fit_with_hard_negatives(model, crops, mask, labels, samples, n_candidates=60, per_image=5, seed=0, proposals=prop,
                                   rescore_top=6)
    g = torch.Generator().manual_seed(0)
    mined = [hard_negative_crops(before, x, n_candidates=60, per_image=5, generator=g, proposals=prop, rescore_top=6) for x in samples]
    feats, y = info["features"]
    assert info["mined"] == [sum(x[0].shape[0] for x in mined)] and y.shape[0] == labels.shape[0] + info["mined"][0]
    mc, mm = torch.cat([x[0] for x in mined]), torch.cat([x[1] for x in mined])
    torch.testing.assert_close(feats[labels.shape[0]:], before.features(mc, mm))
    with pytest.raises(ConfigError, match="rescore_top must be"):
        hard_negative_crops(model, s, n_candidates=60, per_image=5, generator=g, proposals=prop, rescore_top=4)
    with pytest.raises(ConfigError, match="give proposals"):
        hard_negative_crops(model, s, n_candidates=60, per_image=5, generator=g, rescore_top=6)
    with pytest.raises(ConfigError, match="detector_kwargs"):
        fit_with_hard_negatives(model, crops, mask, labels, samples, per_image=5, source="detector", proposals=prop, rescore_top=6)
    with pytest.raises(ConfigError, match="crop_size"):
        hard_negative_crops(model, s, per_image=5, generator=g, proposals=GraspRecognizer(TINY.replace(crop_size=30)), rescore_top=6)
