import warnings

import pytest
import torch

from dlsr_torch.data import generate_scene
from dlsr_torch.detection.region import SearchRegion, SearchRegionWarning, fit_table_surface, search_region
from dlsr_torch.errors import DTypeError, ShapeError


@pytest.mark.parametrize("seed", [0, 1])
def test_region_covers_objects_not_image(seed):
    sc = generate_scene(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SearchRegionWarning)
        r = search_region(sc.depth, sc.depth_mask)
    assert isinstance(r, SearchRegion) and not r.fallback and r.reason == ""
    x0, y0, x1, y1 = r.box
    c = sc.positives.mean(dim=1)
    assert bool(((c[:, 0] >= x0) & (c[:, 0] < x1) & (c[:, 1] >= y0) & (c[:, 1] < y1)).all())
    h, w = sc.depth.shape
    assert (x1 - x0) * (y1 - y0) < 0.9 * h * w
    obj = sc.labels >= 0
    # the foreground is mostly the objects, and covers most of them
    assert float((r.mask & obj).sum()) / float(r.mask.sum()) > 0.95
    assert float((r.mask & obj).sum()) / float(obj.sum()) > 0.8
    assert bool(r.centre_mask[r.mask].all()) and int(r.centre_mask.sum()) > int(r.mask.sum())
    assert r.plane.shape == (4,) and r.plane.dtype == torch.float64
    assert abs(float(r.plane[:3].norm()) - 1) < 1e-9 and float(r.plane[3]) > 0


def test_region_float32_float64_agree():
    sc = generate_scene(3)
    a = search_region(sc.depth, sc.depth_mask)
    b = search_region(sc.depth.double(), sc.depth_mask)
    assert a.box == b.box


def test_region_ignores_bogus_near_pixels():
    sc = generate_scene(0)
    depth = sc.depth.clone()
    depth[:33, 0] = 0.03  # as in the real Cornell d.tiff files
    a = search_region(sc.depth, sc.depth_mask)
    b = search_region(depth, sc.depth_mask)
    assert a.box == b.box


def test_fallback_on_flat_table():
    sc = generate_scene(0)
    with pytest.warns(SearchRegionWarning, match="fewer than min_pixels"):
        r = search_region(sc.table_depth, torch.ones_like(sc.depth_mask))
    h, w = sc.depth.shape
    assert r.fallback and "foreground" in r.reason
    assert r.box == (w // 4, h // 4, w - w // 4, h - h // 4)
    assert r.centre_mask is None


def test_no_depth_error_names_image():
    sc = generate_scene(0)
    with pytest.raises(ValueError, match="image 0042 has no valid depth"):
        search_region(sc.depth, torch.zeros_like(sc.depth_mask), image_id="0042")
    with pytest.raises(ValueError, match="no valid depth"):
        search_region(torch.full_like(sc.depth, 0.03), sc.depth_mask)


def test_input_errors():
    sc = generate_scene(0)
    with pytest.raises(ShapeError, match="depth must have shape"):
        search_region(sc.depth[None], sc.depth_mask)
    with pytest.raises(ShapeError, match="same shape"):
        search_region(sc.depth, sc.depth_mask[:10])
    with pytest.raises(DTypeError, match="depth_mask must be a bool"):
        search_region(sc.depth, sc.depth_mask.float())
    with pytest.raises(DTypeError, match="depth must be float32"):
        search_region(sc.depth.int(), sc.depth_mask)
    with pytest.raises(ValueError, match="opening must be an odd"):
        search_region(sc.depth, sc.depth_mask, opening=4)
    with pytest.raises(ValueError, match="min_height"):
        search_region(sc.depth, sc.depth_mask, min_height=0)


def test_surface_fit_recovers_planted_quadratic_with_outliers():
    g = torch.Generator().manual_seed(0)
    n = 5000
    u, v = torch.rand(n, generator=g, dtype=torch.float64) - 0.5, torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    design = torch.stack([torch.ones_like(u), u, v, u * u, u * v, v * v], dim=1)
    coef = torch.tensor([0.8, 0.02, -0.1, 0.03, 0.01, -0.02], dtype=torch.float64)
    z = design @ coef + 0.001 * torch.randn(n, generator=g, dtype=torch.float64)
    out = torch.rand(n, generator=g) < 0.3
    z[out] -= 0.05 + 0.1 * torch.rand(int(out.sum()), generator=g, dtype=torch.float64)  # objects nearer
    est, inl = fit_table_surface(design, z)
    assert torch.allclose(est, coef, atol=2e-3)
    assert float((inl == ~out).double().mean()) > 0.99
