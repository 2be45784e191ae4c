"""The fast convolutional detector against the exact pipeline (float64): exact scores for
on-lattice square candidates, close rankings for general ones, the ST / KMT / OMP paths, errors."""

import copy
import math

import pytest
import torch

from dlsr_torch import _compile
from dlsr_torch.channels import rgbd_to_channels
from dlsr_torch.coding.natural import Coder
from dlsr_torch.crops import crop_rectangles
from dlsr_torch.detection.exact import ExactDetector
from dlsr_torch.detection.fast import FastDetector, lattice_centres
from dlsr_torch.detection.region import search_region
from dlsr_torch.errors import ConfigError, DTypeError, NotFittedError, ShapeError
from dlsr_torch.pipeline import GraspRecognizer

from tests.detection.conftest import COARSE, TINY


def _variant(model, coder: str | None = None):
    """A float64 copy of the model, optionally with another coder (the SVM is kept: the fast
    detector must reproduce whatever the pipeline computes)."""
    m = copy.deepcopy(model).double()
    if coder is not None:
        m.features.coder = Coder(coder, n_nonzero_coefs=3, tau=0.1)
    return m


@pytest.fixture(scope="module")
def image(tiny_dataset):
    s = tiny_dataset[5]  # not a training image
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask, dtype=torch.float64)
    return s, ch, mk, search_region(s.depth, s.depth_mask, rgb=s.rgb).box


def _lattice_squares(box, big: float, theta: float, n: int, seed: int = 0):
    """``n`` squares of side ``big`` whose centres lie exactly on the lattice of their map."""
    x0, y0, x1, y1 = box
    g = torch.Generator().manual_seed(seed)
    s = big / 24
    cx = x0 + torch.rand(n, generator=g, dtype=torch.float64) * (x1 - x0)
    cy = y0 + torch.rand(n, generator=g, dtype=torch.float64) * (y1 - y0)
    cos, sin = math.cos(theta), math.sin(theta)
    a = torch.round((cx * cos + cy * sin) / s - 0.5) + 0.5  # half-integer lattice coordinates
    b = torch.round((-cx * sin + cy * cos) / s - 0.5) + 0.5
    x, y = (a * cos - b * sin) * s, (a * sin + b * cos) * s
    return torch.stack([x, y, torch.full_like(x, theta), torch.full_like(x, big), torch.full_like(x, big)], dim=1)


def _exact(model, ch, mk, rects):
    crops, cm = crop_rectangles(ch, mk, rects, size=24)
    return model.decision_function(crops, cm)


@pytest.mark.parametrize("coder", [None, "st", "omp"])  # None: the tiny model's natural KMT
def test_on_lattice_squares_equal_exact_scores(tiny_model, image, coder):
    model = _variant(tiny_model, coder)
    _, ch, mk, box = image
    det = FastDetector(model, dtype=torch.float64)
    assert det.coder_name == (coder or "kmt")
    rects = torch.cat([_lattice_squares(box, 24.0, 0.3, 12, 0), _lattice_squares(box, 40.0, -1.0, 12, 1), _lattice_squares(box, 60.0, 0.0, 12, 2)])
    scores, info = det.score_candidates(ch, mk, rects)
    torch.testing.assert_close(info["snapped"], rects, rtol=0, atol=1e-9)  # already on the lattice
    ref = _exact(model, ch, mk, rects)
    assert scores.shape == (36,) and scores.dtype == torch.float64
    torch.testing.assert_close(scores, ref, rtol=0, atol=1e-4)
    assert info["n_maps"] == 3 and info["gflop"] > 0


def test_squares_next_to_holes_and_borders_are_exact(tiny_model, image):
    """Missing depth and the image border mask samples in both pipelines alike."""
    model = _variant(tiny_model)
    _, ch, mk, _ = image
    mk = mk.clone()
    mk[:, 100:140, 150:200] = False  # a hole
    rects = torch.cat([_lattice_squares((130, 80, 220, 160), 30.0, 0.5, 10, 3), _lattice_squares((0, 0, 40, 240), 48.0, 0.0, 10, 4)])
    crops, cm = crop_rectangles(ch, mk, rects, size=24)
    assert (~cm).any(dim=(1, 2)).float().mean() > 0.5  # most crops do see masked pixels
    scores, _ = FastDetector(model, dtype=torch.float64).score_candidates(ch, mk, rects)
    torch.testing.assert_close(scores, model.decision_function(crops, cm), rtol=0, atol=1e-4)


def test_general_candidates_rank_like_exact(tiny_model, image):
    """Off-lattice centres and w != h (the two documented approximations) on 300 candidates."""
    model = _variant(tiny_model)
    _, ch, mk, (x0, y0, x1, y1) = image
    g = torch.Generator().manual_seed(7)
    n = 300
    rects = torch.stack([
        x0 + torch.rand(n, generator=g, dtype=torch.float64) * (x1 - x0),
        y0 + torch.rand(n, generator=g, dtype=torch.float64) * (y1 - y0),
        torch.randint(-6, 6, (n,), generator=g).double() * math.radians(15),
        torch.randint(1, 7, (n,), generator=g).double() * 10,
        torch.randint(1, 7, (n,), generator=g).double() * 10,
    ], dim=1)
    scores, info = FastDetector(model, dtype=torch.float64).score_candidates(ch, mk, rects)
    big = torch.maximum(rects[:, 3], rects[:, 4])
    shift = (info["snapped"][:, :2] - rects[:, :2]).norm(dim=1)
    assert bool((shift <= big / 48 * math.sqrt(2) + 1e-9).all())  # <= L/(2S) along u and v
    ref = _exact(model, ch, mk, rects)

    def rank(v):
        return v.argsort().argsort().double()

    spearman = torch.corrcoef(torch.stack([rank(scores), rank(ref)]))[0, 1].item()
    top = 30
    overlap = len(set(scores.argsort(descending=True)[:top].tolist()) & set(ref.argsort(descending=True)[:top].tolist())) / top
    sq = rects[:, 3] == rects[:, 4]
    spearman_sq = torch.corrcoef(torch.stack([rank(scores[sq]), rank(ref[sq])]))[0, 1].item()
    # measured on this seeded model and image: 0.64, 0.50, 0.98 (0.92, 0.90, 0.99 on an earlier
    # version of the synthetic scenes): the band approximation (w != h) costs most of the gap,
    # centre snapping alone (squares) keeps the ranking almost intact
    assert spearman > 0.5, spearman
    assert overlap >= 0.3, overlap
    assert spearman_sq > 0.95, spearman_sq


def test_lattice_centres_snap_within_half_spacing():
    g = torch.Generator().manual_seed(0)
    rects = torch.stack([torch.rand(500, generator=g) * 300, torch.rand(500, generator=g) * 200, torch.rand(500, generator=g) * 3 - 1.5,
                         torch.randint(1, 10, (500,), generator=g).float() * 10, torch.randint(1, 10, (500,), generator=g).float() * 10], dim=1)
    col, row, snapped = lattice_centres(rects)
    th = rects[:, 2].double()
    d = snapped[:, :2] - rects[:, :2].double()
    du = d[:, 0] * torch.cos(th) + d[:, 1] * torch.sin(th)
    dv = -d[:, 0] * torch.sin(th) + d[:, 1] * torch.cos(th)
    half = torch.maximum(rects[:, 3], rects[:, 4]).double() / 48
    assert bool((du.abs() <= half + 1e-9).all() and (dv.abs() <= half + 1e-9).all())
    assert col.dtype == torch.int64 and row.shape == (500,)
    col2, row2, snapped2 = lattice_centres(snapped)  # idempotent
    assert torch.equal(col2, col) and torch.equal(row2, row)


def test_detect_matches_exact_detector_grid(tiny_model, image):
    sample = image[0]
    fast = FastDetector(tiny_model, top_k=3, **COARSE)
    exact = ExactDetector(tiny_model, top_k=3, **COARSE)
    got, ref = fast.detect(sample), exact.detect(sample)
    assert got.n_candidates == ref.n_candidates > 0
    assert got.rects.shape == (3, 5) and got.corners.shape == (3, 4, 2) and got.scores.shape == (3,)
    assert bool((got.scores[:-1] >= got.scores[1:]).all())
    assert got.info["box"] == ref.info["box"] and got.info["detector"] == "fast"
    assert got.info["gflop"] > 0 and got.info["n_maps"] == 4 and got.seconds > 0
    assert float(got.rects[:, 2].abs().max()) <= math.pi / 2  # wrapped as the exact detector's
    # rescoring the best candidates exactly: their scores are the recognition scores
    again = FastDetector(tiny_model, top_k=3, rescore_top=10, **COARSE).detect(sample)
    assert again.info["rescored"] == 10
    torch.testing.assert_close(again.scores, tiny_model.score_rectangles(sample, again.corners).double(), rtol=1e-5, atol=1e-5)
    # with another camera the re-scoring uses its normals too, as the maps do
    from dlsr_torch.channels import CameraIntrinsics
    from dlsr_torch.pipeline import rectangle_crops

    h, w = sample.depth.shape
    cam = CameraIntrinsics(fx=250.0, fy=250.0, cx=w / 2 - 10, cy=h / 2 + 5, width=w, height=h)
    other = FastDetector(tiny_model, top_k=3, rescore_top=10, intrinsics=cam, **COARSE).detect(sample)
    crops, cmask = rectangle_crops(sample, other.corners, size=tiny_model.config.crop_size, intrinsics=cam)
    torch.testing.assert_close(other.scores, tiny_model.decision_function(crops, cmask).double(), rtol=1e-5, atol=1e-5)
    # forward is detect_arrays
    fwd = fast(sample.rgb, sample.depth, sample.depth_mask)
    torch.testing.assert_close(fwd.scores, got.scores)
    assert "coder=kmt" in repr(fast)


@pytest.mark.parametrize("coder", ["lars", "momp"])
def test_cascade_ranks_with_proposals_and_rescores_with_the_model(tiny_dataset, tiny_model, image, coder, tmp_path):
    """A coder without a matmul path: the proposal model (same weights up to the SVM, ST at
    lambda or unmasked OMP with gamma) ranks the grid; its best ``rescore_top`` get the model's
    own scores, and the result is the model's best among them."""
    from dlsr_torch.detection.cascade import fit_proposal_model
    from dlsr_torch.export import export_onnx
    from dlsr_torch.pipeline import labelled_crops

    crops, mask, labels, _ = labelled_crops(tiny_dataset[i] for i in range(4))
    model = copy.deepcopy(tiny_model)
    model.features.coder = Coder(coder, alpha=0.3, n_nonzero_coefs=3)
    model.fit_head(model.features(crops, mask), labels)
    proposals = fit_proposal_model(model, crops, mask, labels)
    assert proposals.features.coder.name == ("st" if coder == "lars" else "omp") and proposals.config.coder == proposals.features.coder.name
    assert (proposals.features.coder.tau, proposals.features.coder.n_nonzero_coefs) == ((0.3, 5) if coder == "lars" else (0.0, 3))
    assert torch.equal(proposals.features.dictionary, model.features.dictionary)
    assert not torch.equal(proposals.svm.coef_, model.svm.coef_)  # its own head
    assert model.features.coder.name == coder  # the model is not changed
    sample = image[0]
    det = FastDetector(model, top_k=3, rescore_top=12, proposals=proposals, **COARSE)
    assert det.coder_name == proposals.features.coder.name and f"proposals for {coder}" in repr(det)
    got = det.detect(sample)
    assert got.info["rescored"] == 12 and got.info["proposals"] == det.coder_name
    torch.testing.assert_close(got.scores, model.score_rectangles(sample, got.corners).double(), rtol=1e-5, atol=1e-5)
    # the model's best 3 among the proposal model's own best 12
    ranked = FastDetector(proposals, top_k=12, **COARSE).detect(sample)
    exact = model.score_rectangles(sample, ranked.corners).double()
    assert set(map(tuple, got.rects.tolist())) <= set(map(tuple, ranked.rects.tolist()))
    torch.testing.assert_close(got.scores, exact.sort(descending=True).values[:3], rtol=1e-5, atol=1e-5)
    with pytest.raises(ConfigError, match="rescore_top >= 1"):
        FastDetector(model, proposals=proposals, **COARSE)
    with pytest.raises(ConfigError, match="matmul path"):
        FastDetector(model, rescore_top=5, proposals=model, **COARSE)
    # the consensus and the returned top-k must see the model's scores only, not the proposals'
    with pytest.raises(ConfigError, match="rescore_top = 2 re-scores fewer candidates than consensus = 50"):
        FastDetector(model, top_k=2, rescore_top=2, consensus=50, proposals=proposals, **COARSE)
    with pytest.raises(ConfigError, match="rescore_top = 2 re-scores fewer candidates than top_k = 3"):
        FastDetector(model, top_k=3, rescore_top=2, proposals=proposals, **COARSE)
    with pytest.raises(ConfigError, match="no proposal model is needed"):
        fit_proposal_model(tiny_model, crops, mask, labels)
    with pytest.raises(ConfigError, match="not exportable"):  # its scorer is the proposal model's
        export_onnx(det, tmp_path / "cascade.onnx")


def test_float32_detector_close_to_float64(tiny_model, image):
    _, ch, mk, box = image
    rects = _lattice_squares(box, 30.0, 0.2, 20, 5)
    s64, _ = FastDetector(_variant(tiny_model), dtype=torch.float64).score_candidates(ch, mk, rects)
    s32, _ = FastDetector(tiny_model, precision="float32").score_candidates(ch.float(), mk, rects.float())
    torch.testing.assert_close(s32, s64, rtol=1e-3, atol=1e-3 * s64.abs().max().item())
    # KMT's norms in bf16, its correlations in float32: close to float32
    mixed, _ = FastDetector(tiny_model, precision="mixed").score_candidates(ch.float(), mk, rects.float())
    torch.testing.assert_close(mixed, s64, rtol=1e-2, atol=1e-2 * s64.abs().max().item())
    # split bfloat16 operands (the default on AMX CPUs): as close as float32's own tolerance here
    x3, _ = FastDetector(tiny_model, precision="bf16x3").score_candidates(ch.float(), mk, rects.float())
    torch.testing.assert_close(x3, s64, rtol=1e-3, atol=1e-3 * s64.abs().max().item())
    # bfloat16 products: off by a few per cent of the largest score, not more
    s16, _ = FastDetector(tiny_model, precision="bf16").score_candidates(ch.float(), mk, rects.float())
    assert float((s16 - s64).abs().max()) < 0.1 * s64.abs().max().item()


def test_samples_on_pixel_centres_next_to_holes_score_alike_in_every_path(tiny_model, image):
    """Maps at 0 and 90 degrees with a 1 px lattice sample pixel centres exactly; next to depth
    holes, float32 coordinates off by ~1e-5 px must not flip a sample's validity (the mask rule
    keeps MASK_TOLERANCE clear of float32 rounding): float32 and float64, with and without
    quarter-turn pairs, and the exact crops give the same scores."""
    _, ch, mk, box = image
    g = torch.Generator().manual_seed(3)
    holes = mk.clone()
    holes &= torch.rand(holes.shape, generator=g, dtype=torch.float64) > 0.05  # 5 % scattered missing depth
    rects = torch.cat([_lattice_squares(box, 24.0, theta, 30, seed) for seed, theta in ((1, 0.0), (2, -math.pi / 2))])
    model = _variant(tiny_model)
    exact = _exact(model, ch, holes, rects)
    for kw in (dict(), dict(quarter_turns=False)):
        s64, _ = FastDetector(model, dtype=torch.float64, **kw).score_candidates(ch, holes, rects)
        torch.testing.assert_close(s64, exact, rtol=0, atol=1e-9 * exact.abs().max().item())
        s32, _ = FastDetector(tiny_model, precision="float32", **kw).score_candidates(ch.float(), holes, rects.float())
        torch.testing.assert_close(s32.double(), exact, rtol=1e-3, atol=1e-3 * exact.abs().max().item())


def test_errors(tiny_model, image):
    with pytest.raises(NotFittedError, match="not fitted"):
        FastDetector(GraspRecognizer(TINY))
    four = copy.deepcopy(tiny_model)
    four.config = four.config.replace(n_channels=4)
    with pytest.raises(ConfigError, match="8"):
        FastDetector(four)
    with pytest.raises(DTypeError, match="float32 or torch.float64"):
        FastDetector(tiny_model, dtype=torch.float16)
    with pytest.raises(ConfigError, match="top_k"):
        FastDetector(tiny_model, top_k=0)
    with pytest.raises(ConfigError, match="rescore_top"):
        FastDetector(tiny_model, rescore_top=-1)
    det = FastDetector(tiny_model, **COARSE)
    sample, ch, mk, _ = image
    with pytest.raises(ShapeError, match="channels"):
        det.score_candidates(ch[:, :4], mk, torch.zeros(1, 5))
    with pytest.raises(ShapeError, match="rects"):
        det.score_candidates(ch, mk, torch.zeros(1, 4))
    no_depth = torch.zeros_like(sample.depth_mask)
    with pytest.raises(ValueError, match="no valid depth"):
        det.detect_arrays(sample.rgb, sample.depth, no_depth)
    with pytest.raises(ValueError, match="median valid depth of 7.*implausible in metres"):
        det.detect_arrays(sample.rgb, sample.depth * 1000, sample.depth_mask)  # millimetres
    with pytest.raises(TypeError, match="dict has no rgb, depth, depth_mask"):
        det.detect({"rgb": sample.rgb})
    with pytest.raises(TypeError, match="corners must be a torch.Tensor"):
        tiny_model.score_rectangles(sample, sample.positives.tolist())


def _grid(box, sizes, thetas, step=14.0):
    """Every (w, h) of ``sizes`` at every angle of ``thetas`` on centres ``step`` px apart in
    ``box``: float64, angles as given (no float32 rounding)."""
    x0, y0, x1, y1 = box
    xs = torch.arange(x0 + 5.0, x1 - 5.0, step, dtype=torch.float64)
    ys = torch.arange(y0 + 5.0, y1 - 5.0, step, dtype=torch.float64)
    cy, cx = torch.meshgrid(ys, xs, indexing="ij")
    out = [torch.stack([cx.flatten(), cy.flatten(), torch.full_like(cx.flatten(), th), torch.full_like(cx.flatten(), float(w)),
                        torch.full_like(cx.flatten(), float(h))], dim=1) for th in thetas for w in sizes for h in sizes]
    return torch.cat(out)


@pytest.mark.parametrize("coder", [None, "st", "omp"])
def test_quarter_turn_pairs_score_as_maps_on_their_own(tiny_model, image, coder):
    """A (θ, L) map and its (θ - 90°, L) partner scored from one set of samples (the partner's
    patches are the turned ones) give the scores of the two maps scored on their own."""
    _, ch, mk, box = image
    model = _variant(tiny_model, coder)
    thetas = [0.3, 0.3 - math.pi / 2, 1.1, 1.1 - math.pi / 2, 0.7, -0.4]  # two pairs and two maps without a partner
    rects = _grid(box, (20, 30), thetas)
    for min_spacing, n_pairs in ((0.0, 4), (2.0, 2)):  # min_spacing 2: L = 20 codes every 2nd position, unpaired
        kw = dict(dtype=torch.float64, min_spacing=min_spacing)
        paired, info = FastDetector(model, **kw).score_candidates(ch, mk, rects)
        alone, info_alone = FastDetector(model, quarter_turns=False, **kw).score_candidates(ch, mk, rects)
        assert info["n_pairs"] == n_pairs and info_alone["n_pairs"] == 0 and info["n_maps"] == info_alone["n_maps"] == 12
        torch.testing.assert_close(paired, alone, rtol=0, atol=1e-9 * alone.abs().max().item())
    # the paper's grid pairs every angle: 0/-90, 15/-75, ..., 75/-15 at every long side
    det = FastDetector(model)
    keys = torch.tensor([[math.radians(a if a < 90 else a - 180), float(L)] for a in range(0, 166, 15) for L in (10, 50)],
                        dtype=torch.float64)
    pairs = det._map_pairs(keys)
    assert len(pairs) == 12 and all(h is not None and keys[g, 1] == keys[h, 1] for g, h in pairs)
    # maps scored by the scorer's forward (generic coders) are never paired
    assert all(h is None for _, h in FastDetector(_variant(tiny_model, "lars"))._map_pairs(keys))
    with pytest.raises(ConfigError, match="quarter_turns"):
        FastDetector(model, quarter_turns=1)


def test_window_cover_is_the_dilation_of_the_window_origins():
    import torch.nn.functional as F

    from dlsr_torch.detection.fast import _window_cover

    g = torch.Generator().manual_seed(0)
    for h, w, n, p in ((50, 40, 19, 0.01), (7, 9, 19, 0.2), (100, 120, 5, 0.05), (30, 30, 1, 0.1)):
        starts = (torch.rand(h, w, generator=g) < p).int()
        want = F.max_pool2d(F.pad(starts[None, None].float(), (n - 1, 0, n - 1, 0)), n, stride=1)[0, 0] > 0
        assert torch.equal(_window_cover(starts, n), want), (h, w, n)


def test_map_keys_are_the_row_uniques_of_angle_and_long_side():
    from dlsr_torch.detection.fast import _map_keys

    g = torch.Generator().manual_seed(0)
    theta = torch.tensor([-1.309, 0.0, 0.2618, 1.309], dtype=torch.float64)[torch.randint(0, 4, (500,), generator=g)]
    big = torch.arange(10.0, 91.0, 10.0, dtype=torch.float64)[torch.randint(0, 9, (500,), generator=g)]
    want, want_group = torch.unique(torch.stack([theta, big], dim=1), dim=0, return_inverse=True)
    got, group = _map_keys(theta, big)
    assert torch.equal(got, want) and torch.equal(group, want_group)
    empty, empty_group = _map_keys(theta[:0], big[:0])
    assert empty.shape == (0, 2) and empty_group.shape == (0,)


def test_band_range_per_distinct_side_pair_is_the_per_candidate_rule():
    """_band_range finds the band's edges once per (extent, long side) pair and gathers them:
    the per-candidate float64 rule's ranges, on the grid's sides (ties included: L = 80 and
    extent 10 put a crop line exactly on the band's edge) and off it."""
    from dlsr_torch.detection.fast import _band_edges, _band_range

    g = torch.Generator().manual_seed(0)
    sides = torch.arange(10.0, 91.0, 10.0, dtype=torch.float64)
    for jitter in (0.0, 3.0):
        w = sides[torch.randint(0, 9, (3000,), generator=g)] + jitter * torch.rand(3000, generator=g, dtype=torch.float64)
        h = sides[torch.randint(0, 9, (3000,), generator=g)]
        big = torch.maximum(w, h)
        for extent in (w, h):
            any_in, first, last = _band_edges(extent, big, 24)
            lo, hi = _band_range(extent, big, 24, 6)
            assert torch.equal(lo, torch.where(any_in, (first - 5).clamp_min(0), 0))
            assert torch.equal(hi, torch.where(any_in, (last + 1).clamp_max(19), 0))
    lo, hi = _band_range(w[:0], big[:0], 24, 6)
    assert lo.shape == hi.shape == (0,)


def _lattice_bands(box, big: float, theta: float, n: int, seed: int):
    """On-lattice candidates of long side ``big`` with a padding band: half with ``h < big``
    (a band of rows), half with ``w < big`` (columns), short sides from 10 px (a band narrower
    than a patch, so patches lose lines on both sides) up."""
    r = _lattice_squares(box, big, theta, n, seed)
    short = torch.tensor([10.0, 20.0, big - 10.0])[torch.arange(n) % 3]
    r[0::2, 4] = short[0::2]
    r[1::2, 3] = short[1::2]
    return r


@pytest.mark.parametrize("coder", [None, "st", "omp"])
def test_exact_band_equals_exact_scores_for_rectangles(tiny_model, image, coder):
    """``exact_band``: patches on a padding band's edge are coded with their band entries masked,
    so on-lattice w != h candidates get the exact scores, in maps scored alone and in
    quarter-turn pairs (θ and θ - 90°), next to a hole; without it they do not."""
    model = _variant(tiny_model, coder)
    _, ch, mk, box = image
    mk = mk.clone()
    mk[:, 100:140, 150:200] = False  # a hole
    rects = torch.cat([_lattice_bands(box, 40.0, 0.3, 12, 0), _lattice_bands(box, 40.0, 0.3 - math.pi / 2, 12, 5),
                       _lattice_bands((130, 80, 220, 160), 60.0, -1.0, 12, 1), _lattice_bands(box, 30.0, 0.0, 9, 2)])
    ref = _exact(model, ch, mk, rects)
    det = FastDetector(model, dtype=torch.float64, exact_band=True)
    scores, info = det.score_candidates(ch, mk, rects)
    torch.testing.assert_close(info["snapped"], rects, rtol=0, atol=1e-9)
    assert info["n_pairs"] == 1  # the two 40 px maps are scored from one set of samples
    torch.testing.assert_close(scores, ref, rtol=0, atol=1e-4)
    approx, info0 = FastDetector(model, dtype=torch.float64).score_candidates(ch, mk, rects)
    assert (approx - ref).abs().max().item() > 1e-2  # the band approximation of the default
    assert info["n_positions"] > info0["n_positions"] and info["gflop"] > info0["gflop"]
    # squares need no band: the same scores either way
    sq = _lattice_squares(box, 40.0, 0.3, 8, 3)
    torch.testing.assert_close(det.score_candidates(ch, mk, sq)[0], FastDetector(model, dtype=torch.float64).score_candidates(ch, mk, sq)[0],
                               rtol=0, atol=1e-12)
    with pytest.raises(ConfigError, match="exact_band"):
        FastDetector(model, exact_band=1)


def _recording_compiler(monkeypatch):
    """Replaces torch.compile in the scorer (``scorer._compiled``) by eager calls that record
    what a compiled kernel's guards read: the kernel, and per argument its dtype, its sizes 0 and
    1 (torch.compile specializes those), whether it is a view and whether it spans its base's
    first axis (a guard of the coder's compiled graph), or the Python value."""
    from dlsr_torch.detection import scorer

    calls = []

    def signature(a):
        if isinstance(a, torch.Tensor):
            view = a._base is not None
            return ("tensor", a.dtype, tuple(d if d <= 1 else -1 for d in a.shape), view, view and a._base.shape[0] == a.shape[0])
        return a if a is None or isinstance(a, (bool, int, float, str)) else type(a).__name__

    def fake(key, fn):
        def run(*args):
            calls.append((key, tuple(signature(a) for a in args)))
            return fn(*args)

        return run

    monkeypatch.setattr(scorer, "_compiled", fake)
    return calls


@pytest.mark.parametrize("exact_band", [False, True])
def test_warm_up_builds_every_kernel_a_detection_runs(tiny_normed_model, tiny_dataset, monkeypatch, exact_band):
    """After ``warm_up`` a compiled detection calls no kernel that torch.compile would build
    anew: every (kernel, guard-relevant signature) it calls was called by the warm-up, and no
    kernel gets a first axis of size 0 or 1. One untimed detection did not do this: an image
    without depth holes never builds the partly valid patches' kernels, and a chunk with one
    such patch built a kernel of its own for its size-1 row (both seen inside timed Cornell
    detections, 4-16 s each)."""
    calls = _recording_compiler(monkeypatch)
    det = FastDetector(tiny_normed_model, compile=True, exact_band=exact_band, **COARSE)
    assert det.warm_up() > 0.0
    built = set(calls)
    keys = {k.split(":")[0] for k, _ in built}  # the coder's keys: fn:<coder>:<dtype>
    want = {"fn", "rows"} | ({"std_rows"} if tiny_normed_model.config.patch_norm == "standardize" else set())
    assert want | ({"rows_kept"} if exact_band else set()) <= keys, keys
    s = copy.copy(tiny_dataset[5])
    mask = s.depth_mask.clone()
    h, w = mask.shape
    mask[h // 3 : h // 3 + 9, :: 7] = False  # thin holes across the objects: partly valid patches everywhere
    s.depth_mask = mask
    calls.clear()
    det.detect(s)
    assert {k.split(":")[0] for k, _ in calls} >= want, calls  # the detection ran them ...
    assert set(calls) <= built, set(calls) - built  # ... each as the warm-up built it
    # and directly: 4225 positions (a full chunk of 4096, then a short one) of a block whose one
    # invalid sample leaves a single partly valid patch (a rebuild of one row)
    g = torch.Generator().manual_seed(1)
    st = tiny_normed_model.features.standardizer
    x = (torch.randn(1, 8, 70, 71, generator=g, dtype=torch.float64) * st.std_[None, :, None, None] + st.mean_[None, :, None, None]).float()
    valid = torch.ones(1, 1, 70, 71)
    valid[..., 0, 0] = 0.0
    pos = torch.arange(65 * 66)
    det.scorer.score_positions(x, valid, pos // 66, pos % 66, compiled=True)
    assert set(calls) <= built, set(calls) - built
    for key, sig in calls:
        for a in sig:
            assert not (isinstance(a, tuple) and a[0] == "tensor" and a[2] and a[2][0] in (0, 1)), (key, sig)
    assert FastDetector(tiny_normed_model, compile=False, **COARSE).warm_up() == 0.0


@pytest.mark.slow
def test_warm_up_leaves_nothing_to_compile(tiny_normed_model, tiny_dataset, monkeypatch):
    """The same with torch.compile itself: after ``warm_up``, detections of images with depth
    holes compile no frame (torch._dynamo's counter)."""
    from torch._dynamo.utils import counters

    from dlsr_torch.detection import scorer

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {})
    det = FastDetector(tiny_normed_model, compile=True, exact_band=True, **COARSE)
    det.warm_up()
    if "failed" in _compile._COMPILE_STATE:
        pytest.skip(f"torch.compile failed here: {_compile._COMPILE_STATE['failed']}")
    before = counters["frames"]["total"]
    for i, step in ((5, 7), (6, 5), (7, 11)):
        s = copy.copy(tiny_dataset[i])
        mask = s.depth_mask.clone()
        mask[40:49, ::step] = False
        s.depth_mask = mask
        det.detect(s)
    assert counters["frames"]["total"] == before


def test_rescoring_every_candidate_gives_the_exact_detectors_detections(tiny_model, tiny_dataset, image):
    """With ``rescore_top`` covering the whole grid the fast detector's ranking is the exact
    detector's: the same top-k rectangles, the same scores to float roundoff, consensus and
    size prior included (both read the same scores)."""
    from dlsr_torch.detection.prior import SizePrior

    sample = image[0]
    prior = SizePrior.fit([tiny_dataset[i].positives for i in range(4)], sizes=COARSE["sizes"])
    refs = []
    for kw in ({"consensus": 0, "size_prior": None}, {"consensus": 20, "size_prior": prior}):
        ref = ExactDetector(tiny_model, top_k=5, **kw, **COARSE).detect(sample)
        refs.append(ref)
        got = FastDetector(tiny_model, top_k=5, rescore_top=ref.n_candidates, compile=False, **kw, **COARSE).detect(sample)
        assert got.info["rescored"] == ref.n_candidates
        assert torch.equal(got.rects.float(), ref.rects.float())
        torch.testing.assert_close(got.scores, ref.scores.double(), rtol=1e-6, atol=1e-6)
    # without it the fast detector's scores are its maps' (snapped centres, band edges unmasked)
    alone = FastDetector(tiny_model, top_k=5, compile=False, consensus=0, size_prior=None, **COARSE).detect(sample)
    assert float((alone.scores - refs[0].scores).abs().max()) > 1e-3  # refs[0]: no consensus, no prior, as here


@pytest.mark.parametrize("coder", [None, "st"])  # None: the tiny model's natural KMT
def test_float32_matmul_backends_give_the_same_detections(tiny_model, image, coder):
    from dlsr_torch import _linalg

    if not _linalg.onednn_available():
        pytest.skip("torch build without oneDNN")
    model = copy.deepcopy(tiny_model)
    if coder is not None:
        model.features.coder = Coder(coder, tau=0.1)
    sample = image[0]
    runs, calls, real = {}, [], _linalg._onednn_linear

    def counted(*args):
        calls.append(args[0].shape[0])
        return real(*args)

    try:
        _linalg._onednn_linear = counted
        for backend in ("aten", "onednn"):
            with _linalg.using_float32_matmul(backend):
                fast = FastDetector(model, top_k=5, precision="float32", **COARSE).detect(sample)
                n_fast = len(calls)
                runs[backend] = fast, ExactDetector(model, top_k=5, **COARSE).detect(sample)
            assert (n_fast > 0 and len(calls) > n_fast) == (backend == "onednn")  # both detectors took it
    finally:
        _linalg._onednn_linear = real
    (fa, ea), (fo, eo) = runs["aten"], runs["onednn"]
    for a, o in ((fa, fo), (ea, eo)):  # the fast and the exact detector: the same top-5, scores to float32 roundoff
        assert torch.equal(a.rects, o.rects)
        assert (a.info["float32_matmul"], o.info["float32_matmul"]) == ("aten", "onednn")
        torch.testing.assert_close(a.scores, o.scores, rtol=1e-4, atol=1e-4)
