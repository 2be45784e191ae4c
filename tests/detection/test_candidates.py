import math

import pytest
import torch

from dlsr_torch.detection.candidates import (
    DEFAULT_ANGLES_DEG,
    DEFAULT_SIZES,
    candidate_grid,
    grid_centres,
    grid_shape,
    unravel_candidates,
)
from dlsr_torch.detection.region import SearchRegion
from dlsr_torch.errors import ConfigError, ShapeError


def test_paper_grid_counts_and_values():
    rects = candidate_grid((100, 50, 130, 70))
    assert rects.shape == (3 * 2 * 81 * 12, 5) and rects.dtype == torch.float32
    assert DEFAULT_SIZES == (10, 20, 30, 40, 50, 60, 70, 80, 90)
    assert DEFAULT_ANGLES_DEG == tuple(range(0, 166, 15)) and len(DEFAULT_ANGLES_DEG) == 12
    assert sorted(set(rects[:, 0].tolist())) == [100, 110, 120]
    assert sorted(set(rects[:, 1].tolist())) == [50, 60]
    assert torch.equal(torch.unique(rects[:, 3]), torch.tensor(DEFAULT_SIZES, dtype=torch.float32))
    assert torch.equal(torch.unique(rects[:, 4]), torch.tensor(DEFAULT_SIZES, dtype=torch.float32))
    want = torch.tensor([math.radians(a) for a in DEFAULT_ANGLES_DEG], dtype=torch.float32)
    assert torch.equal(torch.unique(rects[:, 2]), want)


def test_ordering_and_unravel():
    sizes, angles = (10, 20, 40), (0, 45)
    shape = grid_shape((0, 0, 30, 20), stride=10, sizes=sizes, angles_deg=angles)
    assert tuple(shape) == (6, 2, 3, 3) and shape.n_candidates == 108
    rects = candidate_grid((0, 0, 30, 20), stride=10, sizes=sizes, angles_deg=angles)
    centres = grid_centres((0, 0, 30, 20), stride=10)
    assert centres[:4].tolist() == [[0, 0], [10, 0], [20, 0], [0, 10]]  # row-major
    c, a, i, j = unravel_candidates(torch.arange(rects.shape[0]), shape)
    assert torch.equal(rects[:, :2], centres[c])
    assert torch.allclose(rects[:, 2], torch.tensor([math.radians(x) for x in angles])[a])
    assert torch.equal(rects[:, 3], torch.tensor(sizes, dtype=torch.float32)[i])
    assert torch.equal(rects[:, 4], torch.tensor(sizes, dtype=torch.float32)[j])
    assert torch.equal(rects.reshape(6, 2, 3, 3, 5)[4, 1, 2, 0], rects[((4 * 2 + 1) * 3 + 2) * 3 + 0])


def test_centre_mask_of_region_and_override():
    mask = torch.zeros(40, 50, dtype=torch.bool)
    mask[10, 20] = True
    mask[30, 40] = True
    region = SearchRegion(mask=mask, box=(0, 0, 50, 40), plane=torch.zeros(4), centre_mask=mask)
    rects = candidate_grid(region, sizes=(10,), angles_deg=(0,))
    assert rects[:, :2].tolist() == [[20, 10], [40, 30]]
    assert candidate_grid(region, sizes=(10,), angles_deg=(0,), centre_mask=torch.ones_like(mask)).shape[0] == 20
    assert candidate_grid((0, 0, 50, 40), sizes=(10,), angles_deg=(0,)).shape[0] == 20


def test_errors():
    with pytest.raises(ValueError, match="empty"):
        candidate_grid((10, 10, 10, 30))
    mask = torch.zeros(40, 50, dtype=torch.bool)
    mask[5, 5] = True  # not on the stride-10 lattice
    with pytest.raises(ValueError, match="candidate grid is empty"):
        candidate_grid((0, 0, 50, 40), centre_mask=mask)
    with pytest.raises(ValueError, match="stride must be a positive integer"):
        candidate_grid((0, 0, 50, 40), stride=0)
    with pytest.raises(ValueError, match="sizes must be"):
        candidate_grid((0, 0, 50, 40), sizes=())
    with pytest.raises(ValueError, match="angles_deg must be"):
        candidate_grid((0, 0, 50, 40), angles_deg=())
    # one orientation twice (θ and θ + 180° are one grasp) or one size twice: scored and counted twice
    with pytest.raises(ConfigError, match=r"orientation twice \(15 and 195 deg"):
        candidate_grid((0, 0, 50, 40), angles_deg=(0, 15, 195))
    with pytest.raises(ConfigError, match="orientation twice"):
        candidate_grid((0, 0, 50, 40), angles_deg=(0, 0))
    with pytest.raises(ConfigError, match="sizes lists a size twice"):
        candidate_grid((0, 0, 50, 40), sizes=(10, 20, 10))
    assert candidate_grid((0, 0, 50, 40), angles_deg=(0, 90, 179.5)).shape[0] > 0
    with pytest.raises(ShapeError, match="does not cover"):
        candidate_grid((0, 0, 50, 40), centre_mask=torch.ones(10, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="SearchRegion or a box"):
        candidate_grid((0, 0, 50))


def test_image_candidates_refuse_sides_longer_than_the_image():
    """A candidate side longer than the image's diagonal fits in it at no angle (its crop is all
    padding): refused before the search region is computed, naming the size and the image."""
    from dlsr_torch.data import generate_scene
    from dlsr_torch.detection.candidates import image_candidates

    sc = generate_scene(0)
    h, w = sc.depth.shape
    diag = math.hypot(h, w)
    with pytest.raises(ConfigError, match=rf"a side of {math.ceil(diag) + 1} px is longer than the diagonal of the {w} x {h} image"):
        image_candidates(sc.rgb, sc.depth, sc.depth_mask, sizes=(20, math.ceil(diag) + 1))
    _, rects, _ = image_candidates(sc.rgb, sc.depth, sc.depth_mask, sizes=(20, math.floor(diag)))
    assert float(rects[:, 3:].max()) == math.floor(diag)


def test_image_candidates_are_what_both_detectors_score(tiny_model, tiny_dataset):
    """Both detectors score the grid of :func:`image_candidates` (region from depth and colour,
    theta wrapped to [-pi/2, pi/2)), and a grid with no centre is the same clear error for both."""
    from dlsr_torch.detection.candidates import image_candidates
    from dlsr_torch.detection.exact import ExactDetector
    from dlsr_torch.detection.fast import FastDetector
    from dlsr_torch.detection.region import search_region
    from dlsr_torch.geometry import wrap_angle

    s = tiny_dataset[5]
    grid = {"sizes": (20, 40), "angles_deg": (0, 90, 150), "stride": 20}
    region, rects, skipped = image_candidates(s.rgb, s.depth, s.depth_mask, **grid)
    expected = candidate_grid(search_region(s.depth, s.depth_mask, rgb=s.rgb), **grid)
    assert skipped == 0 and torch.equal(rects[:, [0, 1, 3, 4]], expected[:, [0, 1, 3, 4]])
    assert torch.allclose(rects[:, 2], wrap_angle(expected[:, 2])) and float(rects[:, 2].max()) < math.pi / 2
    assert sorted({round(math.degrees(float(t))) for t in rects[:, 2]}) == [-90, -30, 0]  # 90 and 150 deg wrapped
    for det in (ExactDetector(tiny_model, top_k=rects.shape[0], consensus=0, size_prior=None, **grid),
                FastDetector(tiny_model, top_k=rects.shape[0], consensus=0, size_prior=None, compile=False, **grid)):
        out = det.detect(s)
        assert out.n_candidates == rects.shape[0] and out.info["box"] == list(region.box)
        found = {tuple(round(v, 3) for v in r) for r in out.rects.double().tolist()}
        assert found <= {tuple(round(v, 3) for v in r) for r in rects.double().tolist()}
    for cls, kw in ((ExactDetector, {}), (FastDetector, {"compile": False})):
        with pytest.raises(ConfigError, match="candidate grid is empty"):
            cls(tiny_model, **{**grid, "stride": 10000}, **kw).detect(s)
