"""Tests of the exact rotated-rectangle IoU against shapely and closed-form cases."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dlsr_torch.errors import DTypeError, ShapeError
from dlsr_torch.geometry import (
    RectangleIoU,
    centre_to_corners,
    polygon_area,
    rectangle_iou,
    rectangle_iou_matrix,
    rectangularity_error,
)

F64 = torch.float64


def box(x0, y0, x1, y1, dtype=F64) -> torch.Tensor:
    """Axis-aligned rectangle ``(4, 2)``, corners in the formats' order."""
    return torch.tensor([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=dtype)


def rect(x, y, theta, w, h, dtype=F64) -> torch.Tensor:
    return centre_to_corners(torch.tensor([[x, y, theta, w, h]], dtype=dtype))[0]


def random_rects(n: int, seed: int, spread: float = 20.0, dtype=F64, offset: float = 0.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=F64) * spread + offset
    theta = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 2 * math.pi
    wh = torch.rand(n, 2, generator=g, dtype=F64) * 15 + 0.5
    corners = centre_to_corners(torch.cat([xy, theta[:, None], wh], dim=1))
    flip = torch.rand(n, generator=g) < 0.5  # half of them clockwise, as in the Cornell files
    corners = torch.where(flip[:, None, None], corners[:, [0, 3, 2, 1]], corners)
    return corners.to(dtype)


def shapely_iou(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    shapely = pytest.importorskip("shapely")
    pa = shapely.polygons(a.double().numpy())
    pb = shapely.polygons(b.double().numpy())
    inter = shapely.area(shapely.intersection(pa, pb))
    return inter / (shapely.area(pa) + shapely.area(pb) - inter)


def exact_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """Exact Jaccard index of two convex quadrilaterals ``(4, 2)``: Sutherland-Hodgman clipping
    in rational arithmetic on the exact values of the float corners. A per-pair loop, used as an
    oracle where shapely (GEOS) is not robust, e.g. for nearly collinear edges."""

    def ccw(poly):
        return poly if signed_area(poly) > 0 else poly[::-1]

    def signed_area(poly):
        return sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1])) / 2

    pa = ccw([(Fraction(float(x)), Fraction(float(y))) for x, y in a.tolist()])
    pb = ccw([(Fraction(float(x)), Fraction(float(y))) for x, y in b.tolist()])
    out = pa
    for s, e in zip(pb, pb[1:] + pb[:1]):
        def side(p):
            return (e[0] - s[0]) * (p[1] - s[1]) - (e[1] - s[1]) * (p[0] - s[0])

        clipped = []
        for p, q in zip(out, out[1:] + out[:1]):
            dp, dq = side(p), side(q)
            if dp >= 0:
                clipped.append(p)
            if (dp >= 0) != (dq >= 0):
                t = dp / (dp - dq)
                clipped.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        out = clipped
        if not out:
            return 0.0
    inter = signed_area(out) if len(out) >= 3 else Fraction(0)
    return float(inter / (signed_area(pa) + signed_area(pb) - inter))


# --- smoke, shapes, dtypes ---------------------------------------------------------------------


def test_smoke_shape_dtype():
    a, b = random_rects(10, 0), random_rects(10, 1)
    iou = rectangle_iou(a, b)
    assert iou.shape == (10,) and iou.dtype == F64
    assert rectangle_iou(a.float(), b.float()).dtype == torch.float32
    m = rectangle_iou_matrix(a, b[:3])
    assert m.shape == (10, 3) and m.dtype == F64


def test_empty_inputs():
    e = torch.zeros(0, 4, 2, dtype=F64)
    assert rectangle_iou(e, e).shape == (0,)
    assert rectangle_iou_matrix(e, random_rects(3, 0)).shape == (0, 3)
    assert rectangle_iou_matrix(random_rects(3, 0), e).shape == (3, 0)


# --- reference: shapely ------------------------------------------------------------------------


@pytest.mark.parametrize("spread", [3.0, 20.0])
def test_matches_shapely_random_pairs(spread):
    a, b = random_rects(3000, 10, spread), random_rects(3000, 11, spread)
    ref = shapely_iou(a, b)
    assert (ref > 0).mean() > 0.2  # the test must exercise overlaps
    np.testing.assert_allclose(rectangle_iou(a, b).numpy(), ref, atol=1e-6, rtol=0)


def test_matches_shapely_pixel_coordinates_float32():
    # Cornell-like: corners near (300, 300) px, stored as float32; compare on the same corners.
    a = random_rects(2000, 12, spread=30.0, offset=300.0, dtype=torch.float32)
    b = random_rects(2000, 13, spread=30.0, offset=300.0, dtype=torch.float32)
    np.testing.assert_allclose(rectangle_iou(a, b).double().numpy(), shapely_iou(a, b), atol=2e-5, rtol=0)


def test_matrix_matches_shapely_and_elementwise():
    a, b = random_rects(60, 14), random_rects(40, 15)
    m = rectangle_iou_matrix(a, b)
    i, j = torch.meshgrid(torch.arange(60), torch.arange(40), indexing="ij")
    ref = shapely_iou(a[i.flatten()], b[j.flatten()]).reshape(60, 40)
    np.testing.assert_allclose(m.numpy(), ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(m.flatten(), rectangle_iou(a[i.flatten()], b[j.flatten()]))


def test_matrix_far_apart_pairs_are_zero():
    a = random_rects(5, 16)
    far = random_rects(4, 17, offset=1e4)
    assert rectangle_iou_matrix(a, far).abs().max() == 0


def test_chunking_does_not_change_the_result():
    a, b = random_rects(500, 18, 5.0), random_rects(500, 19, 5.0)
    torch.testing.assert_close(rectangle_iou(a, b, chunk_size=7), rectangle_iou(a, b), rtol=0, atol=0)
    torch.testing.assert_close(rectangle_iou_matrix(a[:50], b[:30], chunk_size=11), rectangle_iou_matrix(a[:50], b[:30]))


def test_float32_matches_float64():
    a, b = random_rects(2000, 20, 5.0), random_rects(2000, 21, 5.0)
    i64 = rectangle_iou(a, b)
    i32 = rectangle_iou(a.float(), b.float())
    assert (i32.double() - i64).abs().max() < 1e-4


# --- explicit cases ----------------------------------------------------------------------------

CASES = {
    "identical": (box(0, 0, 4, 2), box(0, 0, 4, 2), 1.0),
    "touching_edge": (box(0, 0, 1, 1), box(1, 0, 2, 1), 0.0),
    "touching_corner": (box(0, 0, 1, 1), box(1, 1, 2, 2), 0.0),
    "disjoint": (box(0, 0, 1, 1), box(5, 5, 6, 7), 0.0),
    "nested": (box(0, 0, 4, 4), box(1, 1, 2, 2), 1.0 / 16),
    "nested_sharing_an_edge": (box(0, 0, 4, 4), box(0, 0, 4, 1), 0.25),
    "one_corner_inside": (box(0, 0, 2, 2), box(1, 1, 3, 3), 1.0 / 7),
    "half_shifted": (box(0, 0, 2, 1), box(1, 0, 3, 1), 1.0 / 3),
    "cross": (box(-3, -1, 3, 1), box(-1, -3, 1, 3), 4.0 / 20),
    # A square and the same square turned by 45 degrees meet in a regular octagon (8 vertices)
    # of inradius 1, area 8 tan(pi/8).
    "octagon": (
        box(-1, -1, 1, 1),
        rect(0, 0, math.pi / 4, 2, 2),
        8 * math.tan(math.pi / 8) / (8 - 8 * math.tan(math.pi / 8)),
    ),
    "near_squares_8_vertices": (
        rect(0.1, -0.2, 0.3, 3.0, 2.5),
        rect(0, 0, 0.3 + math.pi / 4, 2.8, 2.6),
        None,  # shapely decides
    ),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_explicit_cases(name, dtype):
    a, b, expected = CASES[name]
    a, b = a.to(dtype)[None], b.to(dtype)[None]
    if expected is None:
        expected = float(shapely_iou(a, b)[0])
    tol = 1e-12 if dtype == F64 else 1e-6
    assert rectangle_iou(a, b).item() == pytest.approx(expected, abs=tol)
    assert rectangle_iou(b, a).item() == pytest.approx(expected, abs=tol)
    assert rectangle_iou_matrix(a, b).item() == pytest.approx(expected, abs=tol)


def test_octagon_intersection_really_has_8_vertices():
    shapely = pytest.importorskip("shapely")
    a, b = CASES["near_squares_8_vertices"][:2]
    inter = shapely.intersection(shapely.polygons(a.numpy()), shapely.polygons(b.numpy()))
    assert len(shapely.get_coordinates(inter)) - 1 == 8


def test_clockwise_and_counter_clockwise_agree():
    a, b = random_rects(300, 22, 5.0), random_rects(300, 23, 5.0)
    ref = rectangle_iou(a, b)
    torch.testing.assert_close(rectangle_iou(a[:, [0, 3, 2, 1]], b), ref)
    torch.testing.assert_close(rectangle_iou(a.flip(1), b.flip(1)), ref)
    torch.testing.assert_close(rectangle_iou(torch.roll(a, 1, dims=1), b), ref)


def test_convex_non_rectangular_quads_match_shapely():
    # The kernel is exact for any convex quadrilateral, not only rectangles.
    a = random_rects(500, 24, 5.0)
    g = torch.Generator().manual_seed(0)
    a = a + 0.1 * torch.randn(a.shape, generator=g, dtype=F64)
    b = random_rects(500, 25, 5.0)
    assert rectangularity_error(a).min() > 1e-3
    np.testing.assert_allclose(rectangle_iou(a, b).numpy(), shapely_iou(a, b), atol=1e-6, rtol=0)


def test_polygon_area():
    sq = box(0, 0, 3, 2)
    assert polygon_area(sq).item() == 6.0
    assert polygon_area(sq.flip(0), signed=True).item() == -6.0
    assert polygon_area(sq, signed=True).item() == 6.0
    hexagon = torch.stack([torch.cos(torch.arange(6) * math.pi / 3), torch.sin(torch.arange(6) * math.pi / 3)], -1)
    assert polygon_area(hexagon.double()[None]).item() == pytest.approx(3 * math.sqrt(3) / 2)
    assert polygon_area(torch.zeros(2, 3, 5, 2)).shape == (2, 3)


# --- properties (hypothesis) ------------------------------------------------------------------

coord = st.floats(-50, 50)
angle = st.floats(-4, 4)
side = st.floats(0.5, 30)
rect_params = st.tuples(coord, coord, angle, side, side)
PROPS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def as_corners(*params) -> torch.Tensor:
    return centre_to_corners(torch.tensor(params, dtype=F64))


@PROPS
@given(rect_params, rect_params)
@example(p=(4.0, 0.0, 4.0, 2.0, 1.0), q=(4.0, 0.0, 4.0, 1.0, 1.0))  # nested, 2 collinear edges
@example(p=(4.0, 0.0, 4.0, 1.0, 1.0), q=(4.0, 0.0, 4.0, 3.0, 1.0))  # (GEOS returns 0 for these)
def test_property_symmetric_bounded_and_exact(p, q):
    a, b = as_corners(p, q).split(1)
    ab, ba = rectangle_iou(a, b).item(), rectangle_iou(b, a).item()
    assert ab == pytest.approx(ba, abs=1e-12)
    assert 0.0 <= ab <= 1.0
    assert ab == pytest.approx(exact_iou(a[0], b[0]), abs=1e-9)


@PROPS
@given(rect_params, side, side, st.floats(-3, 3), st.floats(-3, 3), st.sampled_from([0.0, 1e-12, 1e-9, 1e-6, 1e-3]))
def test_property_nearly_aligned_pairs_are_exact(p, w2, h2, dx, dy, dtheta):
    # Same or nearly the same angle: nearly collinear or parallel edges, the ill-conditioned case.
    x, y, theta, w, h = p
    a, b = as_corners(p, (x + dx, y + dy, theta + dtheta, w2, h2)).split(1)
    assert rectangle_iou(a, b).item() == pytest.approx(exact_iou(a[0], b[0]), abs=1e-9)
    # float32: a corner within the inside tolerance (8 eps * size) of an edge counts as on it,
    # which for thin rectangles turned by ~1e-6 rad moves the Jaccard index by up to ~1e-5.
    a32, b32 = a.float(), b.float()
    assert rectangle_iou(a32, b32).item() == pytest.approx(exact_iou(a32[0], b32[0]), abs=1e-4)


@PROPS
@given(rect_params)
def test_property_self_iou_is_one_and_turn_by_pi_is_the_same_grasp(p):
    a = as_corners(p)
    assert rectangle_iou(a, a).item() == pytest.approx(1.0, abs=1e-12)
    x, y, theta, w, h = p
    turned = as_corners((x, y, theta + math.pi, w, h))
    assert rectangle_iou(a, turned).item() == pytest.approx(1.0, abs=1e-9)
    assert rectangle_iou(a, torch.roll(a, 2, dims=1)).item() == pytest.approx(1.0, abs=1e-12)


@PROPS
@given(rect_params, rect_params, st.floats(-1000, 1000), st.floats(-1000, 1000), angle)
def test_property_rigid_motion_invariance(p, q, tx, ty, phi):
    a, b = as_corners(p, q).split(1)
    ref = rectangle_iou(a, b).item()
    shift = torch.tensor([tx, ty], dtype=F64)
    assert rectangle_iou(a + shift, b + shift).item() == pytest.approx(ref, abs=1e-9)
    rot = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=F64)
    assert rectangle_iou(a @ rot.T, b @ rot.T).item() == pytest.approx(ref, abs=1e-9)


# --- errors ------------------------------------------------------------------------------------


def test_nan_corners_name_argument_and_indices():
    a, b = random_rects(5, 0), random_rects(5, 1)
    a[2, 1, 0] = float("nan")
    a[4, 0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"a has non-finite .*indices \[2, 4\]"):
        rectangle_iou(a, b)
    with pytest.raises(ValueError, match=r"b has non-finite .*indices \[2, 4\]"):
        rectangle_iou_matrix(b, a)


def test_inf_corners_rejected():
    a, b = random_rects(3, 0), random_rects(3, 1)
    b[0, 3, 1] = float("inf")
    with pytest.raises(ValueError, match=r"b has non-finite .*indices \[0\]"):
        rectangle_iou(a, b)


def test_zero_area_rejected():
    a, b = random_rects(4, 0), random_rects(4, 1)
    a[1] = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])  # collinear
    a[3] = 5.0  # all corners at one point
    with pytest.raises(ValueError, match=r"a has zero-area .*indices \[1, 3\]"):
        rectangle_iou(a, b)


def test_non_convex_rejected():
    a, b = random_rects(3, 0), random_rects(3, 1)
    b[2] = torch.tensor([[0.0, 0.0], [2.0, 1.0], [4.0, 0.0], [2.0, 3.0]])  # a dart
    with pytest.raises(ValueError, match=r"b has quadrilaterals that are not convex at indices \[2\]"):
        rectangle_iou(a, b)
    crossed = box(0, 0, 4, 2)[[0, 2, 1, 3]]  # corners not in order round the shape
    with pytest.raises(ValueError, match="zero-area|not convex"):
        rectangle_iou(crossed[None], crossed[None])


def test_shape_errors():
    a = random_rects(3, 0)
    with pytest.raises(ShapeError, match="a must have shape"):
        rectangle_iou(a[:, :3], a)
    with pytest.raises(ShapeError, match="b must have shape"):
        rectangle_iou_matrix(a, a[0])
    with pytest.raises(ShapeError, match="same number of rectangles"):
        rectangle_iou(a, a[:2])
    with pytest.raises(ShapeError, match="vertices must have shape"):
        polygon_area(torch.zeros(4, 3))


def test_dtype_errors():
    a = random_rects(3, 0)
    with pytest.raises(DTypeError, match="a must be float32 or float64"):
        rectangle_iou(a.long(), a.long())
    with pytest.raises(DTypeError, match="b has dtype torch.float32"):
        rectangle_iou(a, a.float())
    with pytest.raises(DTypeError, match="vertices must be float32"):
        polygon_area(a.int())


def test_bad_chunk_size():
    a = random_rects(3, 0)
    with pytest.raises(ValueError, match="chunk_size"):
        rectangle_iou(a, a, chunk_size=0)


# --- module, devices, scale --------------------------------------------------------------------


def test_module_matches_function():
    a, b = random_rects(20, 0, 5.0), random_rects(20, 1, 5.0)
    torch.testing.assert_close(RectangleIoU()(a, b), rectangle_iou(a, b))
    torch.testing.assert_close(RectangleIoU(pairwise=True, chunk_size=5)(a, b[:7]), rectangle_iou_matrix(a, b[:7]))
    assert "pairwise=True" in repr(RectangleIoU(pairwise=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    a, b = random_rects(5000, 0, 5.0), random_rects(5000, 1, 5.0)
    for dtype in (torch.float32, F64):
        cpu = rectangle_iou(a.to(dtype), b.to(dtype))
        gpu = rectangle_iou(a.to(dtype).cuda(), b.to(dtype).cuda())
        assert gpu.device.type == "cuda"
        torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=0)
    m = rectangle_iou_matrix(a[:100].cuda(), b[:50].cuda())
    torch.testing.assert_close(m.cpu(), rectangle_iou_matrix(a[:100], b[:50]))


@pytest.mark.slow
def test_a_million_pairs():
    a = random_rects(1_000_000, 0, 20.0, dtype=torch.float32)
    b = random_rects(1_000_000, 1, 20.0, dtype=torch.float32)
    iou = rectangle_iou(a, b)
    assert iou.shape == (1_000_000,) and bool(torch.isfinite(iou).all())
    idx = torch.arange(0, 1_000_000, 997)
    np.testing.assert_allclose(iou[idx].double().numpy(), shapely_iou(a[idx], b[idx]), atol=1e-5, rtol=0)


# --- real data: the Cornell subset ---------------------------------------------------------------


def cornell_positives(root) -> list[torch.Tensor]:
    """Positive rectangles ``(M, 4, 2)`` per image; rectangles with NaN corners are dropped."""
    out = []
    for path in sorted(root.glob("*/pcd*cpos.txt")):
        corners = np.loadtxt(path, dtype=np.float64).reshape(-1, 4, 2)
        out.append(torch.from_numpy(corners[np.isfinite(corners).all(axis=(1, 2))]))
    return out


def test_cornell_rectangles_self_iou_and_rectangularity(cornell_root):
    per_image = cornell_positives(cornell_root)
    rects = torch.cat(per_image)
    assert len(per_image) > 0 and rects.shape[0] > 100
    assert rectangularity_error(rects).max() < 0.05  # hand-labelled: a few percent at most
    torch.testing.assert_close(rectangle_iou(rects, rects), torch.ones(rects.shape[0], dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(rectangle_iou(rects.float(), rects.float()), torch.ones(rects.shape[0]), atol=1e-6, rtol=0)


def test_cornell_rectangles_pairwise_match_shapely(cornell_root):
    # Rectangles of one image overlap in every way a labeller makes them: a real-data reference.
    for truths in cornell_positives(cornell_root)[:20]:
        m = rectangle_iou_matrix(truths, truths)
        i, j = torch.meshgrid(torch.arange(len(truths)), torch.arange(len(truths)), indexing="ij")
        ref = shapely_iou(truths[i.flatten()], truths[j.flatten()]).reshape(m.shape)
        np.testing.assert_allclose(m.numpy(), ref, atol=1e-6, rtol=0)
