import math

import pytest
import torch

from dlsr_torch.detection.prior import SizePrior, keep_learned_sizes
from dlsr_torch.errors import ConfigError
from dlsr_torch.geometry import centre_to_corners


def _corners(rows):
    return centre_to_corners(torch.tensor(rows, dtype=torch.float64))


def test_prior_is_the_smoothed_log_ratio_of_the_training_sizes():
    # 3 grasps of about 60 x 20 and 1 of 30 x 30 on a 3-size grid
    pos = [_corners([[100, 100, 0.3, 58, 21], [50, 60, 1.0, 61, 19]]), _corners([[10, 10, 0, 62, 18], [0, 0, 0, 31, 29]])]
    prior = SizePrior.fit(pos, sizes=(20, 30, 60), smoothing=1.0)
    counts = torch.ones(3, 3, dtype=torch.float64)
    counts[2, 0] += 3  # w ~ 60, h ~ 20
    counts[1, 1] += 1
    expect = (counts / counts.sum()).log() - math.log(1 / 9)
    torch.testing.assert_close(prior.log_ratio, expect)
    rects = torch.tensor([[5, 5, 0, 60, 20], [5, 5, 0, 20, 60], [5, 5, 2.0, 29, 31], [5, 5, 0, 10, 10]], dtype=torch.float64)
    got = prior(rects)
    torch.testing.assert_close(got, torch.stack([expect[2, 0], expect[0, 2], expect[1, 1], expect[0, 0]]))
    assert got[0] > got[2] > got[1]  # the labelled shape first; w and h are not interchangeable
    # the weight scales it, 0 removes it; a round trip through a dict keeps it
    assert torch.equal(prior.with_weight(0.5)(rects), 0.5 * got)
    assert bool((prior.with_weight(0)(rects) == 0).all())
    back = SizePrior.from_dict(prior.to_dict())
    assert back.sizes == prior.sizes and torch.equal(back(rects), got)


def test_prior_errors():
    with pytest.raises(ConfigError, match="at least one labelled grasp"):
        SizePrior.fit([torch.zeros(0, 4, 2)])
    with pytest.raises(ConfigError, match="smoothing"):
        SizePrior.fit([_corners([[0, 0, 0, 20, 20]])], smoothing=0)
    with pytest.raises(ConfigError, match="weight"):
        SizePrior.fit([_corners([[0, 0, 0, 20, 20]])], weight=-1)
    with pytest.raises(ConfigError, match="not a size prior"):
        SizePrior.from_dict({"sizes": [10]})


def test_detectors_add_the_prior_to_their_scores(tiny_model, tiny_dataset):
    from dlsr_torch.detection.exact import ExactDetector
    from dlsr_torch.detection.fast import FastDetector
    from tests.detection.conftest import COARSE

    sample = tiny_dataset[5]
    prior = SizePrior.fit([tiny_dataset.rectangles(i)[0] for i in range(5)], sizes=COARSE["sizes"], weight=2.0)
    for cls in (ExactDetector, FastDetector):
        plain = cls(tiny_model, top_k=1000, **COARSE).detect(sample)
        with_prior = cls(tiny_model, top_k=1000, size_prior=prior, **COARSE).detect(sample)
        # same candidates; each score moved by exactly its prior
        key = lambda d: {tuple(r.tolist()): float(s) for r, s in zip(d.rects, d.scores)}  # noqa: E731
        a, b = key(plain), key(with_prior)
        assert a.keys() == b.keys()
        for r, s in a.items():
            assert b[r] == pytest.approx(s + float(prior(torch.tensor([r], dtype=torch.float64))[0]), abs=1e-6)


def test_detectors_refuse_sides_the_prior_was_not_fitted_for(tiny_model):
    from dlsr_torch.detection.exact import ExactDetector
    from dlsr_torch.detection.fast import FastDetector

    prior = SizePrior.fit([_corners([[0, 0, 0, 30, 20]])], sizes=range(10, 91, 10))
    prior.check_sizes([5, 10, 50, 90, 95])  # within half a step of 10..90: the end values are right
    for bad in ([4.9, 20], [20, 95.5], [5000]):
        with pytest.raises(ConfigError, match=f"{bad[-1] if bad[-1] > 90 else bad[0]:g} px lie outside the size prior"):
            prior.check_sizes(bad)
    one = SizePrior.fit([_corners([[0, 0, 0, 40, 40]])], sizes=[40])
    one.check_sizes([20, 60])
    with pytest.raises(ConfigError, match="61 px"):
        one.check_sizes([61])
    for cls in (ExactDetector, FastDetector):
        with pytest.raises(ConfigError, match="5000 px lie outside"):
            cls(tiny_model, sizes=[20, 5000], size_prior=prior)
        cls(tiny_model, sizes=[20, 5000])  # no prior: any side
        cls(tiny_model, sizes=[20, 90], size_prior=prior)


def test_prior_from_dataset_reads_the_labels_either_way(tiny_dataset):
    want = SizePrior.fit([tiny_dataset.rectangles(i)[0] for i in (1, 3, 4)])
    got = SizePrior.from_dataset(tiny_dataset, [1, 3, 4])
    assert torch.equal(got.log_ratio, want.log_ratio)

    class Samples:  # a dataset without parsed labels: the samples' positives are read
        def __init__(self, ds):
            self.ds = ds

        def __len__(self):
            return len(self.ds)

        def __getitem__(self, i):
            return self.ds[i]

    assert torch.equal(SizePrior.from_dataset(Samples(tiny_dataset), [1, 3, 4]).log_ratio, want.log_ratio)
    everything = SizePrior.fit([tiny_dataset.rectangles(i)[0] for i in range(len(tiny_dataset))], weight=0.5)
    assert torch.equal(SizePrior.from_dataset(tiny_dataset, weight=0.5).log_ratio, everything.log_ratio)


def test_prior_keeps_the_raw_counts_that_say_which_sizes_are_learned():
    pos = [_corners([[100, 100, 0.3, 58, 21], [50, 60, 1.0, 61, 19]]), _corners([[0, 0, 0, 31, 29]])]
    prior = SizePrior.fit(pos, sizes=(20, 30, 60), smoothing=0.5)
    want = torch.zeros(3, 3, dtype=torch.float64)
    want[2, 0], want[1, 1] = 2, 1  # without the smoothing
    assert torch.equal(prior.counts, want)
    rects = torch.tensor([[5, 5, 0, 60, 20], [5, 5, 0, 20, 60], [5, 5, 2.0, 29, 31], [5, 5, 0, 20, 20]], dtype=torch.float64)
    assert prior.seen(rects).tolist() == [True, False, True, False]  # w and h are not interchangeable
    kept, n_out = keep_learned_sizes(rects.float(), prior)
    assert n_out == 2 and torch.equal(kept, rects.float()[[0, 2]])
    for back in (SizePrior.from_dict(prior.to_dict()), prior.with_weight(0.0)):
        assert torch.equal(back.counts, want) and back.seen(rects).tolist() == [True, False, True, False]
    # a prior saved before the counts were kept still ranks, but cannot tell the learned sizes
    old = {k: v for k, v in prior.to_dict().items() if k != "counts"}
    legacy = SizePrior.from_dict(old)
    assert legacy.counts is None and torch.equal(legacy(rects), prior(rects))
    with pytest.raises(ConfigError, match="holds no grasp counts"):
        legacy.seen(rects)
    with pytest.raises(ConfigError, match="counts must be finite and >= 0"):
        SizePrior(prior.sizes, prior.log_ratio, 1.0, -want)
    with pytest.raises(ConfigError, match="learned_sizes left no candidate"):
        keep_learned_sizes(rects[[1, 3]].float(), prior)


def test_learned_sizes_leave_out_the_unlearned_candidates_and_their_maps(tiny_model, tiny_dataset):
    from dlsr_torch.detection.exact import ExactDetector
    from dlsr_torch.detection.fast import FastDetector
    from tests.detection.conftest import COARSE

    sample = tiny_dataset[5]
    # training grasps of one shape only, 40 x 20: the 20 px squares and their 0.83 px maps go
    prior = SizePrior.fit([_corners([[50, 50, 0.2, 41, 19], [80, 60, 1.3, 38, 22]])], sizes=COARSE["sizes"])
    key = lambda d: {tuple(r.tolist()): float(s) for r, s in zip(d.rects, d.scores)}  # noqa: E731
    runs = {}
    for cls in (ExactDetector, FastDetector):
        full = cls(tiny_model, top_k=10000, size_prior=prior, **COARSE).detect(sample)
        learned = cls(tiny_model, top_k=10000, size_prior=prior, learned_sizes=True, **COARSE).detect(sample)
        assert full.info["skipped_sizes"] == 0 and full.n_candidates == 4 * learned.n_candidates
        assert learned.info["skipped_sizes"] == full.n_candidates - learned.n_candidates
        assert {(r[3], r[4]) for r in learned.rects.tolist()} == {(40.0, 20.0)}
        a, b = key(full), key(learned)
        for r, s in b.items():  # the kept candidates' scores are those of the whole grid
            assert s == pytest.approx(a[r], abs=1e-6)
        runs[cls.__name__] = (full, learned)
    assert set(key(runs["ExactDetector"][1])) == set(key(runs["FastDetector"][1]))  # one candidate set for both
    full, learned = runs["FastDetector"]
    assert learned.info["n_maps"] == full.info["n_maps"] // 2  # the 20 px long side's maps are not built
    assert learned.info["gflop"] < full.info["gflop"]


def test_learned_sizes_need_a_prior_with_counts(tiny_model):
    from dlsr_torch.detection.exact import ExactDetector
    from dlsr_torch.detection.fast import FastDetector

    prior = SizePrior.fit([_corners([[0, 0, 0, 30, 20]])])
    legacy = SizePrior(prior.sizes, prior.log_ratio)
    for cls in (ExactDetector, FastDetector):
        with pytest.raises(ConfigError, match="learned_sizes=True scores only"):
            cls(tiny_model, learned_sizes=True)
        with pytest.raises(ConfigError, match="saved before they were kept"):
            cls(tiny_model, learned_sizes=True, size_prior=legacy)
        with pytest.raises(ConfigError, match="learned_sizes must be True or False"):
            cls(tiny_model, learned_sizes=1, size_prior=prior)
        cls(tiny_model, learned_sizes=True, size_prior=prior.with_weight(0.0))  # the counts without the ranking term


def test_cross_validation_refuses_learned_sizes_without_a_prior_before_any_work(tiny_dataset):
    from dlsr_torch.evaluation.detection import detection_cross_validation
    from tests.detection.conftest import TINY

    with pytest.raises(ConfigError, match="learned_sizes scores the"):
        detection_cross_validation(tiny_dataset, TINY, n_folds=2, detector_kwargs={"learned_sizes": True}, size_prior=0.0, progress=False)


def test_fit_leaves_out_grasps_without_a_size_and_refuses_sizes_that_are_not_whole_pixels():
    from dlsr_torch.errors import DroppedRectangleWarning
    from dlsr_torch.geometry import centre_to_corners

    good = centre_to_corners(torch.tensor([[100.0, 100.0, 0.2, 40.0, 20.0]], dtype=torch.float64))
    nan = torch.full((1, 4, 2), float("nan"), dtype=torch.float64)
    flat = centre_to_corners(torch.tensor([[100.0, 100.0, 0.2, 40.0, 0.0]], dtype=torch.float64))
    with pytest.warns(DroppedRectangleWarning, match="left out 2 grasp"):
        p = SizePrior.fit([torch.cat([good, nan]), flat])
    assert p.counts.sum() == 1 and p.counts[3, 1] == 1  # only the 40 x 20 px grasp, in its own bin
    with pytest.warns(DroppedRectangleWarning), pytest.raises(ConfigError, match="at least one labelled grasp"):
        SizePrior.fit([nan])
    for sizes in ((20, 20.5, 30), (20, 20.0), (0, 10), (True, 10), ()):
        with pytest.raises(ConfigError, match="distinct whole pixel lengths"):
            SizePrior.fit([good], sizes=sizes)
    assert SizePrior.fit([good], sizes=(30.0, 10, 20)).sizes == (10, 20, 30)
