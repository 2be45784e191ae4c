import math

import pytest
import torch

from dlsr_torch.detection.consensus import consensus_order, rank_with_consensus, score_top1_corners
from dlsr_torch.detection.exact import ExactDetector
from dlsr_torch.detection.fast import FastDetector
from dlsr_torch.errors import ConfigError, ShapeError
from dlsr_torch.geometry import centre_to_corners, rectangle_metric_matrix

from tests.detection.conftest import COARSE, tiny_dataset, tiny_model  # noqa: F401 (fixtures)

# a small square with the best score, alone; three larger rectangles that agree with each other
# (same angle, overlapping), scored a little lower; and a far one
RECTS = torch.tensor([
    [100.0, 100.0, 0.0, 20.0, 20.0],
    [100.0, 100.0, 0.0, 54.0, 33.0],
    [104.0, 100.0, 0.0, 52.0, 32.0],
    [100.0, 103.0, 0.2, 56.0, 34.0],
    [300.0, 300.0, 0.0, 40.0, 20.0],
], dtype=torch.float64)
SCORES = torch.tensor([2.0, 1.8, 1.7, 1.6, 1.9], dtype=torch.float64)
ORDER = torch.sort(SCORES, descending=True, stable=True).indices  # 0, 4, 1, 2, 3


def _agree():
    c = centre_to_corners(RECTS)
    return rectangle_metric_matrix(c)


def test_the_hand_made_case_agrees_as_described():
    m = _agree()
    assert m.diag().all() and (m == m.T).all()
    # the square is inside the 54 x 33 rectangle but its Jaccard index is 400 / 1782 < 0.25
    assert not m[0, 1:].any() and not m[4, :4].any()
    assert m[1:4, 1:4].all()


def test_utility_is_the_weighted_share_of_agreeing_candidates():
    new, utility = consensus_order(ORDER, SCORES, RECTS, n=5, temperature=1.0)
    q = torch.exp(SCORES - SCORES.max())
    q = q / q.sum()
    expected = _agree().double() @ q
    assert torch.allclose(utility, expected[new], atol=1e-12)
    assert new.tolist()[:3] == [1, 2, 3]  # the cluster, in score order (equal utilities keep it)
    assert sorted(new.tolist()) == list(range(5)) and (utility[:-1] >= utility[1:]).all()
    assert 0 < utility.min() and utility.max() <= 1


def test_temperature_limits():
    # T -> 0: the highest score alone carries the weight, so it stays the top-1
    new, utility = consensus_order(ORDER, SCORES, RECTS, n=5, temperature=1e-3)
    assert int(new[0]) == 0 and utility[0] == pytest.approx(1.0)
    # T = inf: a vote; the cluster has 3 of 5 votes, the others 1
    new, utility = consensus_order(ORDER, SCORES, RECTS, n=5, temperature=math.inf)
    assert set(new[:3].tolist()) == {1, 2, 3} and torch.allclose(utility, torch.tensor([0.6, 0.6, 0.6, 0.2, 0.2], dtype=torch.float64))



def test_equal_votes_keep_the_detectors_order():
    # T = inf on 300 grid candidates: candidates with the same vote count stay in the detector's
    # order (summing k copies of 1/n in floating point differs in its last bits with where the
    # agreeing candidates sit; that noise must not pick the top-1)
    from dlsr_torch.detection.candidates import candidate_grid

    grid = candidate_grid((100, 100, 141, 141), stride=10).double()
    moved_ties = 0
    for seed in range(12):
        gen = torch.Generator().manual_seed(seed)
        rects = grid[torch.randperm(grid.shape[0], generator=gen)[:300]]
        scores = torch.randn(300, dtype=torch.float64, generator=gen)
        order = torch.sort(scores, descending=True, stable=True).indices
        new, utility = consensus_order(order, scores, rects, n=300, temperature=math.inf)
        votes = rectangle_metric_matrix(centre_to_corners(rects[order]), None).sum(1)  # by detector rank
        rank_of = torch.empty(300, dtype=torch.int64)
        rank_of[order] = torch.arange(300)
        ranks = rank_of[new]
        expected = torch.sort(votes, descending=True, stable=True).indices
        assert ranks.tolist() == expected.tolist()
        assert torch.equal(utility, votes[expected].double() / 300)
        moved_ties += int((votes[1:] == votes[:-1]).sum())
    assert moved_ties > 0  # the seeds do hold equal votes

def test_only_the_best_n_take_part_and_the_rest_keep_their_order():
    # n = 2: the square and the far rectangle, which agree with nobody: score order unchanged
    new, utility = consensus_order(ORDER, SCORES, RECTS, n=2, temperature=1.0)
    assert new.tolist() == ORDER.tolist() and utility.shape == (2,)
    # n = 3 lets one cluster member in: still alone among the three
    new, _ = consensus_order(ORDER, SCORES, RECTS, n=3, temperature=1.0)
    assert new.tolist() == ORDER.tolist()
    # n = 4: two cluster members agree, they outvote the square
    new, _ = consensus_order(ORDER, SCORES, RECTS, n=4, temperature=1.0)
    assert new[:2].tolist() == [1, 2] and new[4:].tolist() == [3]
    # n larger than M is all of them
    assert consensus_order(ORDER, SCORES, RECTS, n=50)[0].tolist() == consensus_order(ORDER, SCORES, RECTS, n=5)[0].tolist()


def test_rank_with_consensus_record():
    order, rec = rank_with_consensus(ORDER, SCORES, RECTS, n=0, temperature=1.0, top_k=3)
    assert rec is None and order is ORDER
    order, rec = rank_with_consensus(ORDER, SCORES, RECTS, n=5, temperature=1.0, top_k=3)
    assert rec["n"] == 5 and rec["moved"] and len(rec["utility"]) == 3
    assert rec["score_top1"] == RECTS[0].tolist() and int(order[0]) == 1


def test_bad_arguments():
    for n in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="consensus must be an integer"):
            consensus_order(ORDER, SCORES, RECTS, n=n)
    for t in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ConfigError, match="temperature"):
            consensus_order(ORDER, SCORES, RECTS, temperature=t)
    with pytest.raises(ConfigError, match="n >= 1"):
        consensus_order(ORDER, SCORES, RECTS, n=0)
    with pytest.raises(ValueError, match="NaN scores"):
        consensus_order(ORDER, torch.tensor([float("nan"), 1, 1, 1, 1], dtype=torch.float64), RECTS)
    with pytest.raises(ShapeError, match="rects"):
        consensus_order(ORDER, SCORES, RECTS[:3])

@pytest.mark.parametrize("cls", [ExactDetector, FastDetector])
def test_detectors_rerank_their_own_ranking(cls, tiny_model, tiny_dataset):
    sample = tiny_dataset[5]
    plain = cls(tiny_model, top_k=400, **COARSE).detect(sample)
    det = cls(tiny_model, top_k=3, consensus=300, **COARSE).detect(sample)
    rec = det.info["consensus"]
    assert rec["score_top1"] == plain.rects[0].double().tolist()
    assert torch.allclose(score_top1_corners(det), plain.corners[0].double())
    assert torch.equal(score_top1_corners(plain), plain.corners[0].double())  # no consensus: its own top-1
    # the same re-ranking as consensus_order on the plain detector's ranking
    n = rec["n"]
    rects = plain.rects.double()
    order = torch.arange(rects.shape[0])
    new, utility = consensus_order(order, plain.scores.double(), rects, n=n, temperature=1.0)
    assert torch.allclose(det.rects.double(), rects[new[:3]]) and rec["utility"] == pytest.approx(utility[:3].tolist())
    assert torch.allclose(det.scores.double(), plain.scores.double()[new[:3]])  # scores stay the detector's
    assert rec["moved"] == bool(int(new[0]) != 0)
    with pytest.raises(ConfigError, match="temperature"):
        cls(tiny_model, consensus=10, consensus_temperature=0.0)
