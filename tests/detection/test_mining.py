import copy

import pytest
import torch

from dlsr_torch.detection.mining import fit_with_hard_negatives, hard_negative_crops
from dlsr_torch.errors import ConfigError
from dlsr_torch.pipeline import GraspRecognizer, labelled_crops

from tests.detection.conftest import TINY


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
