import warnings

import pytest
import torch
import torch.nn.functional as F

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
    # min_pixels = 0 still falls back without any foreground (was an IndexError placing the box)
    with pytest.warns(SearchRegionWarning, match="0 foreground pixels"):
        r0 = search_region(sc.table_depth, torch.ones_like(sc.depth_mask), min_pixels=0)
    assert r0.fallback and r0.box == r.box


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


def test_fallback_on_constant_depth():
    """A depth file filled with one value is no scene: constant range is a sphere about the
    camera, and the table fit took its rim for objects (a region on the image's edge, no warning).
    It falls back, saying why; depths within the 1 mm spread are treated alike."""
    sc = generate_scene(0)
    h, w = sc.depth.shape
    for depth in (torch.full_like(sc.depth, 1.2035), 1.2 + 4e-4 * torch.rand(h, w, generator=torch.Generator().manual_seed(0))):
        with pytest.warns(SearchRegionWarning, match=r"the depth is 1\.2\d* m at every valid pixel"):
            r = search_region(depth.to(sc.depth.dtype), torch.ones_like(sc.depth_mask), rgb=sc.rgb)
        assert r.fallback and r.box == (w // 4, h // 4, w - w // 4, h - h // 4) and not bool(r.mask.any())
    # 2 mm of spread is a (flat) scene: fitted, not this fallback
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SearchRegionWarning)
        r = search_region(sc.table_depth, torch.ones_like(sc.depth_mask))
    assert "every valid pixel" not in r.reason


def test_flat_object_found_by_colour_only():
    # an object painted on the table (no height): invisible in depth, found with the RGB image
    sc = generate_scene(0)
    flat = sc.table_depth.clone()
    obj = sc.labels >= 0
    with pytest.warns(SearchRegionWarning, match="fewer than min_pixels"):
        depth_only = search_region(flat, sc.depth_mask)
    assert depth_only.fallback
    with warnings.catch_warnings():
        warnings.simplefilter("error", SearchRegionWarning)
        r = search_region(flat, sc.depth_mask, rgb=sc.rgb)
    assert not r.fallback
    # the object and a rim of a pixel or two where its edge blends with the table
    assert float((r.mask & obj).sum()) / float(obj.sum()) > 0.95
    assert float((r.mask & obj).sum()) / float(r.mask.sum()) > 0.75
    c = sc.positives.mean(dim=1).round().long()
    assert bool(r.centre_mask[c[:, 1], c[:, 0]].all())


def test_wall_behind_table_is_not_foreground():
    # a vertical wall rising from the table's far edge and reaching the image border is "above"
    # the extrapolated table surface, yet it is not an object on the table
    sc = generate_scene(1)
    depth, mask = sc.depth.clone(), sc.depth_mask.clone()
    h, w = depth.shape
    wall = torch.zeros_like(mask)
    wall[: h // 6, :] = True
    depth[wall] = sc.table_depth[h // 6 + 1].min() * 0.8  # much nearer than the table's far part
    mask[wall] = True
    with_wall = search_region(depth, mask, rgb=sc.rgb)
    assert not with_wall.fallback
    assert not bool((with_wall.mask & wall).any())
    assert with_wall.box[1] > h // 6  # the box starts below the wall
    no_filter = search_region(depth, mask, rgb=sc.rgb, min_support=0)
    assert bool((no_filter.mask & wall).any())  # the filter is what removes it


def test_drop_fragments_keeps_pieces_near_large_components():
    from dlsr_torch.detection.region import _drop_fragments

    fg = torch.zeros(200, 300, dtype=torch.bool)
    fg[50:80, 50:90] = True  # 1200 px: large
    fg[85:90, 95:100] = True  # 25 px, ~7 px from it: a piece of the same object
    fg[150:155, 250:255] = True  # 25 px, ~180 px away: a fragment
    out = _drop_fragments(fg, 150, 80.0)
    assert bool(out[50:80, 50:90].all()) and bool(out[85:90, 95:100].all())
    assert not bool(out[150:155, 250:255].any())
    assert int(out.sum()) == 1225
    assert torch.equal(_drop_fragments(fg, 150, 200.0), fg)  # within reach: kept
    assert torch.equal(_drop_fragments(fg, 0, 80.0), fg)  # the rule off
    small = torch.zeros_like(fg)
    small[10:15, 10:15] = small[150:155, 250:255] = True
    assert torch.equal(_drop_fragments(small, 150, 80.0), small)  # no large component: all kept
    # the distance is to a large component's nearest pixel, not to its centre
    bar = torch.zeros_like(fg)
    bar[20:22, 20:200] = True  # 360 px, a thin large component
    bar[26:31, 205:210] = True  # 25 px, ~7 px past the bar's end, ~90 px from its centre
    bar[120:125, 205:210] = True  # 25 px, ~100 px below the bar's end
    out = _drop_fragments(bar, 150, 80.0)
    assert bool(out[26:31, 205:210].all()) and not bool(out[120:125, 205:210].any())


def test_region_drops_a_speck_far_from_the_objects():
    # a small raised speck alone on the table, far from the objects, is not an object: it is
    # dropped by the fragment rule, and kept without it
    sc = generate_scene(0)
    obj = sc.labels >= 0
    h, w = sc.depth.shape
    ys, xs = torch.nonzero(obj, as_tuple=True)
    # the table pixel farthest from every object pixel, away from the image border
    yy, xx = torch.meshgrid(torch.arange(40, h - 40, 4), torch.arange(40, w - 40, 4), indexing="ij")
    d = ((yy.reshape(-1, 1) - ys[None]) ** 2 + (xx.reshape(-1, 1) - xs[None]) ** 2).min(dim=1).values
    k = int(d.argmax())
    y, x = int(yy.reshape(-1)[k]), int(xx.reshape(-1)[k])
    assert float(d[k]) ** 0.5 > 100
    depth = sc.depth.clone()
    depth[y - 4 : y + 4, x - 4 : x + 4] -= 0.03  # 64 px, 3 cm nearer than the table
    speck = torch.zeros_like(obj)
    speck[y - 4 : y + 4, x - 4 : x + 4] = True
    off = search_region(depth, sc.depth_mask, rgb=sc.rgb, min_fragment=0)
    assert bool((off.mask & speck).any())
    on = search_region(depth, sc.depth_mask, rgb=sc.rgb)
    assert not bool((on.mask & speck).any())
    assert torch.equal(on.mask, search_region(sc.depth, sc.depth_mask, rgb=sc.rgb).mask)


def test_region_parameter_errors():
    sc = generate_scene(0)
    with pytest.raises(ValueError, match="min_fragment"):
        search_region(sc.depth, sc.depth_mask, min_fragment=-1)
    with pytest.raises(ValueError, match="fragment_reach"):
        search_region(sc.depth, sc.depth_mask, fragment_reach=float("nan"))
    with pytest.raises(ValueError, match="min_support"):
        search_region(sc.depth, sc.depth_mask, min_support=1.5)
    with pytest.raises(ValueError, match="support_ring"):
        search_region(sc.depth, sc.depth_mask, support_ring=0)
    with pytest.raises(ValueError, match="colour_threshold"):
        search_region(sc.depth, sc.depth_mask, colour_threshold=0)
    with pytest.raises(ShapeError, match="rgb must have shape"):
        search_region(sc.depth, sc.depth_mask, rgb=sc.rgb[:, :10])


def test_real_cornell_region_holds_the_grasps_and_not_the_wall(cornell_root):
    # On the real images the wall behind the table and thin objects (pens, glasses) are what a
    # depth-only foreground got wrong: the box was the whole image on most of them.
    from dlsr_torch.data import CornellDataset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = CornellDataset(cornell_root)
        covered, areas, right_edge = [], [], []
        for i in range(0, len(ds), 4):
            s = ds[i]
            r = search_region(s.depth, s.depth_mask, rgb=s.rgb, image_id=s.image_id)
            c = s.positives.mean(dim=1).round().long()
            m = r.centre_mask if r.centre_mask is not None else torch.ones_like(s.depth_mask)
            covered.append(float(m[c[:, 1].clamp(0, m.shape[0] - 1), c[:, 0].clamp(0, m.shape[1] - 1)].double().mean()))
            areas.append(int(m.sum()) / m.numel())
            # the table's right edge (x ~ 520-590 px here) is no object: no grasp lies past x = 368
            if bool(r.mask[:, 480:].any()):
                right_edge.append(s.image_id)
    assert sum(covered) / len(covered) > 0.97
    assert sorted(areas)[len(areas) // 2] < 0.15  # the median centre area: a small part of the image
    assert right_edge == []  # 14 of these 20 images had slivers there with a 20 px band and no fragment rule


def test_dilate_and_erode_are_the_square_max_and_min_filters():
    import torch.nn.functional as F

    from dlsr_torch.detection.region import _channel_norm, _dilate, _erode

    g = torch.Generator().manual_seed(0)
    m = torch.rand(37, 53, generator=g) < 0.03
    for r in (0, 1, 2, 5, 10):
        k = 2 * r + 1
        want = F.max_pool2d(m[None, None].float(), k, stride=1, padding=r)[0, 0] > 0  # the border is background
        assert torch.equal(_dilate(m, r), want), r
        full = ~(torch.rand(37, 53, generator=g) < 0.03)
        # erosion: pixels past the border count as foreground, so a full mask stays full
        want = -F.max_pool2d(-full[None, None].float(), k, stride=1, padding=r)[0, 0] > 0
        assert torch.equal(_erode(full, r), want), r
    x = torch.randn(3, 5, 7, dtype=torch.float64, generator=g)
    torch.testing.assert_close(_channel_norm(x), x.norm(dim=0))


def test_table_hull_from_row_ends_is_the_hull_of_all_pixels():
    """_table_hull takes the hull of each row's two end pixels of the largest part: the same
    filled polygon as the hull of all its pixels, on ragged, holed and concave parts."""
    import cv2
    import numpy as np

    from dlsr_torch.detection.region import _dilate, _erode, _table_hull

    g = torch.Generator().manual_seed(0)
    for trial in range(6):
        blob = F.avg_pool2d(torch.rand(1, 1, 60, 80, generator=g), 9, stride=1, padding=4)[0, 0] > 0.5
        blob[20:40, 30:50] = True  # a big part, with a notch and a hole
        blob[25:30, 30:38] = False
        blob[32:35, 40:44] = False
        opened = (_dilate(_erode(blob, 2), 2) & blob).numpy().astype("uint8")
        n, labels, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
        big = 1 + int(np.argmax(stats[1:, 4]))
        ys, xs = np.nonzero(labels == big)
        want = np.zeros(blob.shape, dtype=np.uint8)
        cv2.fillConvexPoly(want, cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32)), 1)
        got = _table_hull(blob)
        assert got.dtype == torch.bool and torch.equal(got, torch.from_numpy(want.astype(bool))), trial
    assert not bool(_table_hull(torch.zeros(10, 12, dtype=torch.bool)).any())


def test_detectors_check_their_region_settings_when_built(tiny_model):
    from dlsr_torch.detection.exact import ExactDetector
    from dlsr_torch.detection.fast import FastDetector
    from dlsr_torch.errors import ConfigError

    for cls in (ExactDetector, FastDetector):
        assert cls(tiny_model, region_kwargs={"margin": 5}).region_kwargs == {"margin": 5}
        with pytest.raises(ConfigError, match=r"unknown search_region setting\(s\) \['min_heigth'\]"):
            cls(tiny_model, region_kwargs={"min_heigth": 0.02})
        with pytest.raises(ConfigError, match=r"unknown search_region setting\(s\) \['depth'\]"):
            cls(tiny_model, region_kwargs={"depth": None})  # the detector passes the image itself
        with pytest.raises(ConfigError, match="must be a dict"):
            cls(tiny_model, region_kwargs=[("margin", 5)])
