"""Tests of the grasp-rectangle formats: the one conversion, angle wrapping, rectangularity."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dlsr_torch.errors import ShapeError
from dlsr_torch.geometry import centre_to_corners, corners_to_centre, rectangularity_error, wrap_angle


def random_centre_form(n: int, dtype=torch.float64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=dtype) * 600
    theta = (torch.rand(n, generator=g, dtype=dtype) - 0.5) * 4 * math.pi
    wh = torch.rand(n, 2, generator=g, dtype=dtype) * 80 + 1
    return torch.cat([xy, theta[:, None], wh], dim=1)


def test_smoke_shapes_and_dtype():
    rects = random_centre_form(7)
    corners = centre_to_corners(rects)
    assert corners.shape == (7, 4, 2) and corners.dtype == torch.float64
    back = corners_to_centre(corners.float())
    assert back.shape == (7, 5) and back.dtype == torch.float32


def test_centre_corners_round_trip():
    rects = random_centre_form(500)
    back = corners_to_centre(centre_to_corners(rects))
    expected = rects.clone()
    expected[:, 2] = wrap_angle(rects[:, 2])
    torch.testing.assert_close(back, expected, atol=1e-9, rtol=0)


def test_corners_centre_round_trip_in_convention_order():
    rects = random_centre_form(200, seed=1)
    rects[:, 2] = wrap_angle(rects[:, 2])
    corners = centre_to_corners(rects)
    torch.testing.assert_close(centre_to_corners(corners_to_centre(corners)), corners, atol=1e-9, rtol=0)


def test_round_trip_of_a_turned_rectangle_relabels_corners_by_two():
    # theta outside [-pi/2, pi/2): the same grasp comes back turned by pi, p0 <-> p2, p1 <-> p3.
    rects = torch.tensor([[50.0, 60.0, 2.5, 30.0, 10.0]], dtype=torch.float64)
    corners = centre_to_corners(rects)
    back = centre_to_corners(corners_to_centre(corners))
    torch.testing.assert_close(back, torch.roll(corners, 2, dims=1), atol=1e-9, rtol=0)


def test_other_orientation_same_centre_form_and_corner_set():
    # p1 -> p2 along -v: the same rectangle labelled going round the other way from p1.
    corners = centre_to_corners(random_centre_form(50, seed=2))
    p0, p1, p2, p3 = corners.unbind(dim=1)
    h_vec = p2 - p1
    other = torch.stack([p0, p1, p1 - h_vec, p0 - h_vec], dim=1)  # mirrored across the plate edge
    assert (corners_to_centre(other)[:, 2:] - corners_to_centre(corners)[:, 2:]).abs().max() < 1e-9
    # Going back puts p1 -> p2 along +v: the same corner set as `other` (up to order).
    back = centre_to_corners(corners_to_centre(other))
    d = torch.cdist(back, other)  # (N, 4, 4)
    assert d.amin(dim=2).max() < 1e-9


def test_axis_aligned_corner_order_y_down():
    corners = centre_to_corners(torch.tensor([[10.0, 20.0, 0.0, 4.0, 2.0]], dtype=torch.float64))[0]
    # theta = 0: p0 top-left (y down), p1 top-right, p2 bottom-right, p3 bottom-left.
    expected = torch.tensor([[8.0, 19.0], [12.0, 19.0], [12.0, 21.0], [8.0, 21.0]], dtype=torch.float64)
    torch.testing.assert_close(corners, expected)


def test_angle_sign_towards_plus_y():
    # theta = +pi/2: the plate edge p0 -> p1 points along +y (down the image).
    corners = centre_to_corners(torch.tensor([[0.0, 0.0, math.pi / 2, 4.0, 2.0]], dtype=torch.float64))[0]
    e01 = corners[1] - corners[0]
    torch.testing.assert_close(e01, torch.tensor([0.0, 4.0], dtype=torch.float64), atol=1e-12, rtol=0)
    # ... and +pi/2 wraps to -pi/2 (same grasp).
    assert corners_to_centre(corners[None])[0, 2].item() == pytest.approx(-math.pi / 2, abs=1e-12)


def test_cornell_style_first_rectangle():
    # The first rectangle of pcd0100cpos.txt: plate edge from (253, 319.7) to (309, 324).
    corners = torch.tensor([[[253, 319.7], [309, 324], [307, 350], [251, 345.7]]], dtype=torch.float64)
    x, y, theta, w, h = corners_to_centre(corners)[0].tolist()
    assert (x, y) == pytest.approx((280.0, 334.85))
    assert theta == pytest.approx(math.atan2(4.3, 56))
    assert w == pytest.approx(math.hypot(56, 4.3)) and h == pytest.approx(math.hypot(2, 26))


def test_integer_corners_become_float64():
    corners = torch.tensor([[[0, 0], [4, 0], [4, 2], [0, 2]]])
    assert corners_to_centre(corners).dtype == torch.float64
    assert rectangularity_error(corners).item() == 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_wrap_angle_range_and_period(dtype):
    theta = torch.linspace(-20, 20, 40001, dtype=dtype)
    edges = torch.tensor([-math.pi / 2, math.pi / 2, -3 * math.pi / 2, 0.0], dtype=dtype)
    theta = torch.cat([theta, edges, torch.nextafter(edges, edges - 1), torch.nextafter(edges, edges + 1)])
    w = wrap_angle(theta)
    half = torch.tensor(math.pi / 2, dtype=dtype)
    assert bool((w >= -half).all()) and bool((w < half).all())
    # Same grasp: differs from theta by a multiple of pi.
    k = (theta - w) / math.pi
    assert (k - k.round()).abs().max() < (1e-4 if dtype == torch.float32 else 1e-12)


def test_wrap_angle_just_below_minus_half_pi_stays_in_range():
    # remainder(-tiny, pi) rounds to pi: this used to come out as +pi/2.
    x = torch.tensor([-math.pi / 2], dtype=torch.float64)
    w = wrap_angle(torch.nextafter(x, x - 1))
    assert w.item() < math.pi / 2 and w.item() == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_wrap_angle_low_precision_stays_in_range_read_in_float64(dtype):
    """float32(-pi/2) is below -pi/2: read in float64 (corners_to_centre of the corners) it
    wrapped to +pi/2, the rectangle turned by pi. Wrapped angles stay at or above -pi/2."""
    theta = torch.tensor([math.pi / 2, -math.pi / 2, 3 * math.pi / 2, 0.3], dtype=dtype)
    w = wrap_angle(theta)
    assert bool((w.double() >= -math.pi / 2).all()) and bool((w.double() < math.pi / 2).all())
    assert w[:3].double().sub(-math.pi / 2).abs().max() < 2e-2  # one ulp of the dtype above -pi/2
    # the corners of a 90 degree rectangle give its angle back, not the turned one
    rect = torch.tensor([[50.0, 60.0, float(wrap_angle(torch.tensor([math.pi / 2]))[0]), 20.0, 10.0]])
    back = corners_to_centre(centre_to_corners(rect.double()))
    assert back[0, 2].item() == pytest.approx(rect[0, 2].item(), abs=1e-6)


def test_wrap_angle_turn_by_pi_same_grasp():
    theta = torch.linspace(-1.5, 1.5, 101, dtype=torch.float64)
    torch.testing.assert_close(wrap_angle(theta + math.pi), wrap_angle(theta), atol=1e-12, rtol=0)


def test_rectangularity_error_zero_for_rectangles():
    corners = centre_to_corners(random_centre_form(300, seed=3))
    assert rectangularity_error(corners).max() < 1e-12
    reverse = corners[:, [0, 3, 2, 1]]
    assert rectangularity_error(reverse).max() < 1e-12


def test_rectangularity_error_large_for_skewed_quads():
    parallelogram = torch.tensor([[[0.0, 0.0], [4.0, 0.0], [6.0, 2.0], [2.0, 2.0]]], dtype=torch.float64)
    trapezoid = torch.tensor([[[0.0, 0.0], [4.0, 0.0], [3.0, 2.0], [1.0, 2.0]]], dtype=torch.float64)
    assert rectangularity_error(parallelogram).item() > 0.5
    assert rectangularity_error(trapezoid).item() > 0.3


def test_rectangularity_error_scale_invariant():
    quad = torch.tensor([[[0.0, 0.0], [4.0, 0.1], [4.2, 2.0], [0.0, 2.0]]], dtype=torch.float64)
    torch.testing.assert_close(rectangularity_error(quad * 37.5), rectangularity_error(quad))


@pytest.mark.parametrize(
    "fn,arg",
    [
        (corners_to_centre, torch.zeros(3, 3, 2)),
        (corners_to_centre, torch.zeros(4, 2)),
        (centre_to_corners, torch.zeros(3, 4)),
        (rectangularity_error, torch.zeros(3, 4, 3)),
    ],
)
def test_shape_errors(fn, arg):
    with pytest.raises(ShapeError, match="must have shape"):
        fn(arg)


def test_float32_matches_float64():
    rects = random_centre_form(100, seed=4)
    c64 = centre_to_corners(rects)
    c32 = centre_to_corners(rects.float())
    assert (c32.double() - c64).abs().max() < 1e-3  # pixel coordinates up to ~650
    back = corners_to_centre(c32).double()
    assert np.allclose(back[:, [0, 1, 3, 4]].numpy(), rects[:, [0, 1, 3, 4]].numpy(), atol=1e-3)


def test_wrap_angle_names_a_non_tensor():
    with pytest.raises(TypeError, match="theta must be a torch.Tensor of angles in radians, got float"):
        wrap_angle(3.0)
