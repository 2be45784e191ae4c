import pytest
import torch

from dlsr_torch.detection.candidates import candidate_grid
from dlsr_torch.crops import crop_rectangles
from dlsr_torch.detection.exact import ExactDetector, exact_scores, rank_candidates
from dlsr_torch.detection.region import search_region
from dlsr_torch.detection.types import Detections
from dlsr_torch.errors import ConfigError, NotFittedError
from dlsr_torch.geometry import wrap_angle
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig

from tests.detection.conftest import COARSE


def test_exact_scores_equal_recognizer(tiny_model, tiny_dataset):
    sample = tiny_dataset[5]
    det = ExactDetector(tiny_model, top_k=4, chunk_size=37, **COARSE)  # chunks that do not divide M
    d = det.detect(sample)
    assert isinstance(d, Detections)
    region = search_region(sample.depth, sample.depth_mask, rgb=sample.rgb)
    grid = candidate_grid(region, **COARSE)
    assert d.n_candidates == grid.shape[0] == d.info["n_candidates"]
    assert d.info["box"] == list(region.box) and d.info["fallback"] is False
    assert d.rects.shape == (4, 5) and d.corners.shape == (4, 4, 2) and d.scores.shape == (4,)
    assert bool((d.scores[:-1] >= d.scores[1:]).all())
    ref = tiny_model.score_rectangles(sample, d.corners)
    assert torch.allclose(d.scores, ref, atol=1e-5, rtol=1e-5)
    # the top-k are the best of all candidates, scored one by one through the recognizer
    g = grid.clone()
    g[:, 2] = wrap_angle(g[:, 2])
    from dlsr_torch.geometry import centre_to_corners

    all_scores = tiny_model.score_rectangles(sample, centre_to_corners(g.double()))
    assert torch.allclose(d.scores, torch.sort(all_scores, descending=True).values[:4], atol=1e-5, rtol=1e-5)
    idx = torch.tensor(d.info["candidate_index"])
    assert torch.equal(d.rects, g[idx])
    # every candidate's score is the recognizer's on its own corners, the 90 degree ones included
    # (float32 wrapped -pi/2 and its corners had been cropped at opposite orientations)
    every = ExactDetector(tiny_model, top_k=grid.shape[0], **COARSE).detect(sample)
    assert bool((every.rects[:, 2].abs() > 1.5).any())
    torch.testing.assert_close(every.scores, tiny_model.score_rectangles(sample, every.corners), atol=1e-5, rtol=1e-5)
    # the same result whatever the chunking
    d2 = ExactDetector(tiny_model, top_k=4, chunk_size=4096, **COARSE).detect_arrays(sample.rgb, sample.depth, sample.depth_mask)
    assert torch.equal(d2.rects, d.rects) and torch.allclose(d2.scores, d.scores, atol=1e-9)


@pytest.mark.parametrize("coder,patch_norm", [("n", "none"), ("n", "standardize"), ("st", "center"), ("momp", "none"), ("lars", "standardize")])
def test_shared_crops_equal_each_candidate_scored_alone(coder, patch_norm, tiny_dataset):
    """share_crops scores a centre and angle's (w, h) from the crops of their long sides, coding
    again only the patches a band's edge cuts: the same scores as cropping every candidate.
    Sizes 10..50 give bands whose edges fall between crop pixels (24 * 30 / 50 = 14.4), and the
    image has missing depth, so some patches are partial before any band cuts them."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.pipeline import labelled_crops

    from tests.detection.conftest import TINY

    crops, mask, labels, _ = labelled_crops(tiny_dataset[i] for i in range(3))
    model = GraspRecognizer(TINY.replace(coder=coder, patch_norm=patch_norm, tau=0.05, alpha=0.5, n_nonzero_coefs=3)).fit(crops, mask, labels)
    sample = tiny_dataset[6]
    depth_mask = sample.depth_mask.clone()
    depth_mask[100:140, 120:200] = False  # a hole in the depth inside the search region
    region = search_region(sample.depth, sample.depth_mask, rgb=sample.rgb)
    grid = candidate_grid(region, sizes=(10, 20, 30, 50), angles_deg=(0, 45), stride=20)
    grid[:, 2] = wrap_angle(grid[:, 2])
    grid = grid[:600]
    channels, cmask = rgbd_to_channels(sample.rgb, sample.depth, depth_mask)
    assert not bool(cmask.all())
    det = ExactDetector(model, chunk_size=200, sizes=(10, 20, 30, 50), angles_deg=(0, 45), stride=20)
    want, n_alone = exact_scores(model, channels, cmask, grid, share=False, chunk_size=200)
    got, n_shared = exact_scores(model, channels, cmask, grid, chunk_size=200)
    direct = model.decision_function(*crop_rectangles(channels, cmask, grid, None, size=model.config.crop_size))
    # the per-candidate path is the model's own scores of its crops
    torch.testing.assert_close(want, direct.double(), rtol=1e-6, atol=1e-6 * float(want.abs().max()))
    assert got.dtype == torch.float64 and got.shape == want.shape
    assert n_alone == 361 * grid.shape[0] and n_shared < 0.8 * n_alone
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    # and through detect(): the same ranking either way
    a = ExactDetector(model, top_k=5, **COARSE).detect(sample)
    b = ExactDetector(model, top_k=5, share_crops=False, **COARSE).detect(sample)
    assert a.info["shared_crops"] and not b.info["shared_crops"]
    assert b.info["n_codes"] == 361 * b.n_candidates and 0 < a.info["gflop"] < b.info["gflop"]
    assert torch.equal(a.rects, b.rects)
    torch.testing.assert_close(a.scores, b.scores, rtol=1e-5, atol=1e-6)
    # any set of candidates in any order (the fast detector's rescore_top best): scattered, shuffled
    from dlsr_torch.detection.exact import shared_crop_scores

    pick = torch.randperm(grid.shape[0], generator=torch.Generator().manual_seed(3))[:150]
    some, n_some = shared_crop_scores(model, channels, cmask, grid[pick], chunk_size=64)
    torch.testing.assert_close(some, want[pick], rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    assert n_some < 361 * pick.numel()


def test_rank_ties_by_index():
    scores = torch.tensor([1.0, 3.0, 3.0, 2.0, 3.0], dtype=torch.float64)
    assert rank_candidates(scores, 4).tolist() == [1, 2, 4, 3]
    assert rank_candidates(scores, 10).tolist() == [1, 2, 4, 3, 0]
    # a NaN would sort first and become the top-1: refused, counted
    from dlsr_torch.errors import NumericalError

    with pytest.raises(NumericalError, match="1 of 5 candidate scores are NaN"):
        rank_candidates(torch.tensor([1.0, float("nan"), 3.0, 2.0, 0.0]), 2)


def test_errors(tiny_model):
    with pytest.raises(NotFittedError, match="not fitted"):
        ExactDetector(GraspRecognizer(PipelineConfig(n_components=4)))
    other = GraspRecognizer(PipelineConfig(n_channels=4, n_components=4))
    other.features.dictionary = torch.ones(4, other.config.n_features)
    other.svm.fit(torch.randn(6, 32, dtype=torch.float64), torch.tensor([True, False] * 3))
    with pytest.raises(ConfigError, match="trained for 4 channels"):
        ExactDetector(other)
    with pytest.raises(ConfigError, match="crop_size=32"):
        ExactDetector(tiny_model, crop_size=32)
    with pytest.raises(TypeError, match="GraspRecognizer"):
        ExactDetector(object())
    with pytest.raises(ValueError, match="top_k"):
        ExactDetector(tiny_model, top_k=0)


def test_shares_crops_only_for_dlsr_features(tiny_model):
    from types import SimpleNamespace

    from dlsr_torch.detection.exact import shares_crops

    assert shares_crops(tiny_model) and not shares_crops(tiny_model, share=False)
    # features without per-patch shares (another feature network): each candidate alone
    assert not shares_crops(SimpleNamespace(features=torch.nn.Identity()))


def test_compile_runs_the_models_omp_compiled_with_the_same_detections(tiny_dataset, monkeypatch):
    """``ExactDetector(compile=True)`` codes through the compiled OMP kernel in ``warm_up`` and in
    every detection (here a stand-in that counts its calls and returns the eager codes), with the
    eager detector's detections; ``compile=None`` follows ``DLSR_COMPILE``; a bad value is refused."""
    from dlsr_torch import _compile
    from dlsr_torch.coding.omp import _omp_codes
    from dlsr_torch.pipeline import labelled_crops

    from tests.detection.conftest import TINY

    crops, mask, labels, _ = labelled_crops(tiny_dataset[i] for i in range(4))
    model = GraspRecognizer(TINY.replace(coder="omp", n_nonzero_coefs=3)).fit(crops, mask, labels)
    calls = []

    def recording(*args):
        calls.append(1)
        return _omp_codes(*args)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"omp_codes": recording})
    eager = ExactDetector(model, compile=False, **COARSE)
    assert eager.warm_up() >= 0.0 and not calls  # nothing to build
    want = eager.detect(tiny_dataset[5])
    assert not calls and want.info["compile"] is False
    det = ExactDetector(model, compile=True, **COARSE)
    det.warm_up()
    assert calls
    n = len(calls)
    got = det.detect(tiny_dataset[5])
    assert len(calls) > n and got.info["compile"] is True
    assert torch.equal(got.rects, want.rects)
    torch.testing.assert_close(got.scores, want.scores, atol=1e-5, rtol=0)
    monkeypatch.setenv("DLSR_COMPILE", "1")
    assert ExactDetector(model, **COARSE).compile is True
    monkeypatch.setenv("DLSR_COMPILE", "0")
    assert ExactDetector(model, **COARSE).compile is False
    with pytest.raises(ConfigError, match="compile must be"):
        ExactDetector(model, compile="yes")


def test_scorers_wrap_angles_and_refuse_what_cannot_be_cropped(tiny_model, tiny_dataset):
    """candidate_grid's 90-165 degrees are the grasps of -90 to -15: every scorer gives them the
    wrapped rectangle's score (not the crop turned by pi), and all three refuse a w or h <= 0
    (the shared crops would otherwise score the L x L square of a 0-wide candidate)."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.detection.candidates import scorable_candidates
    from dlsr_torch.detection.fast import FastDetector

    s = tiny_dataset[5]
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
    region = search_region(s.depth, s.depth_mask, rgb=s.rgb)
    rects = candidate_grid(region, stride=40, sizes=(30, 40), angles_deg=(0, 105, 120, 165))
    assert bool((rects[:, 2] >= torch.pi / 2).any())
    wrapped = rects.clone()
    wrapped[:, 2] = wrap_angle(rects[:, 2])
    assert torch.equal(scorable_candidates(wrapped), wrapped)  # in range: untouched
    assert torch.equal(scorable_candidates(rects), wrapped)
    det = FastDetector(tiny_model, stride=40, sizes=(30, 40), angles_deg=(0, 105, 120, 165))
    score = {
        "fast": lambda r: det.score_candidates(ch, mk, r)[0],
        "shared": lambda r: exact_scores(tiny_model, ch, mk, r)[0],
        "alone": lambda r: exact_scores(tiny_model, ch, mk, r, share=False)[0],
    }
    for name, fn in score.items():
        a, b = fn(rects), fn(wrapped)
        assert torch.equal(a, b), name
        assert b.std() > 0.01, name  # the turned crop would score otherwise: the check can fail
    turned = wrapped.clone()
    turned[:, 2] += torch.pi  # the same rectangles, the crop turned: what was scored before
    assert not torch.allclose(_turned_scores(tiny_model, ch, mk, turned), score["alone"](wrapped), atol=1e-3)
    bad = torch.cat([wrapped[:1], torch.tensor([[200.0, 150.0, 0.3, 0.0, 20.0]])])
    for name, fn in score.items():
        with pytest.raises(ValueError, match=r"rects\[1\] = .* non-finite values or w, h <= 0"):
            fn(bad)


def _turned_scores(model, ch, mk, rects):
    """The recognition scores of ``rects`` cropped as given (no wrapping): turned by pi from
    the wrapped rectangles' crops."""
    crops, crop_mask = crop_rectangles(ch, mk, rects, None, size=model.config.crop_size)
    return model.decision_function(crops, crop_mask).double()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_detectors_return_float64_rectangles_for_models_of_any_float_dtype(tiny_model, tiny_dataset, dtype):
    """Both detectors give float64 rects, corners and scores; a bfloat16 model's per-patch
    shares (the exact detector's shared crops) are weighted in float64, not mixed with it."""
    import copy

    from dlsr_torch.detection.fast import FastDetector

    model = copy.deepcopy(tiny_model).to(dtype)
    s = tiny_dataset[5]
    for det in (ExactDetector(model, **COARSE), FastDetector(model, **COARSE)):
        out = det.detect(s)
        assert out.rects.dtype == out.corners.dtype == out.scores.dtype == torch.float64, type(det).__name__
        assert bool(torch.isfinite(out.scores).all())
