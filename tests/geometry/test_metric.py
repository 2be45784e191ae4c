"""Tests of the rectangle metric (Jiang, Moseson, Saxena 2011), with pairs built exactly at its
25 % Jaccard and 30 degree edges."""

from __future__ import annotations

import math

import pytest
import torch

from dlsr_torch.errors import ConfigError, DTypeError, ShapeError
from dlsr_torch.geometry import (
    RectangleMetric,
    angle_difference,
    centre_to_corners,
    corners_to_centre,
    rectangle_iou,
    rectangle_iou_matrix,
    rectangle_metric,
    rectangle_metric_batch,
    rectangle_metric_matrix,
)
from dlsr_torch.geometry.metric import ANGLE_TOL, IOU_TOL

F64 = torch.float64
DEG = math.pi / 180


def rect(x, y, theta, w, h, dtype=F64) -> torch.Tensor:
    return centre_to_corners(torch.tensor([[x, y, theta, w, h]], dtype=F64))[0].to(dtype)


def box(x0, y0, x1, y1) -> torch.Tensor:
    return torch.tensor([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=F64)


def rigid(corners: torch.Tensor, phi: float, shift=(0.0, 0.0)) -> torch.Tensor:
    rot = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=F64)
    return corners @ rot.T + torch.tensor(shift, dtype=F64)


# --- angle_difference --------------------------------------------------------------------------


def test_angle_difference_modulo_pi():
    a = torch.tensor([89 * DEG, 0.0, 0.0, 0.3, -1.2, 3.0], dtype=F64)
    b = torch.tensor([-89 * DEG, math.pi, math.pi / 2, 0.3 + 2 * math.pi, 1.2, -3.0], dtype=F64)
    expected = torch.tensor([2 * DEG, 0.0, math.pi / 2, 0.0, math.pi - 2.4, 2 * math.pi - 6.0], dtype=F64)
    torch.testing.assert_close(angle_difference(a, b), expected, atol=1e-12, rtol=0)


def test_angle_difference_range_symmetry_broadcast():
    g = torch.Generator().manual_seed(0)
    a = (torch.rand(200, 1, generator=g, dtype=F64) - 0.5) * 20
    b = (torch.rand(1, 50, generator=g, dtype=F64) - 0.5) * 20
    d = angle_difference(a, b)
    assert d.shape == (200, 50)
    assert bool((d >= 0).all()) and bool((d <= math.pi / 2).all())
    torch.testing.assert_close(d, angle_difference(b, a))
    torch.testing.assert_close(angle_difference(a + math.pi, b), d, atol=1e-12, rtol=0)


def test_angle_difference_dtype():
    assert angle_difference(torch.zeros(3), torch.ones(3)).dtype == torch.float32
    with pytest.raises(DTypeError, match="theta_a must be float32 or float64"):
        angle_difference(torch.zeros(3, dtype=torch.long), torch.zeros(3))
    with pytest.raises(DTypeError, match="theta_b has dtype"):
        angle_difference(torch.zeros(3), torch.zeros(3, dtype=F64))


# --- the 25 % Jaccard edge ---------------------------------------------------------------------


def iou_edge_pair(s: float, phi: float = 0.0):
    """A = [0, 2.5] x [0, 1], B = [1.5 - s, 4 - s] x [0, 1]: Jaccard (1 + s) / (4 - s), exactly
    1/4 at s = 0 (dyadic coordinates), both at the same angle; then turned by phi."""
    a, b = box(0, 0, 2.5, 1), box(1.5 - s, 0, 4 - s, 1)
    return rigid(a, phi, (123.25, 45.5)), rigid(b, phi, (123.25, 45.5))


def test_iou_edge_pair_is_what_it_claims():
    a, b = iou_edge_pair(0.0)
    assert rectangle_iou(a[None], b[None]).item() == 0.25
    a, b = iou_edge_pair(1e-6)
    assert rectangle_iou(a[None], b[None]).item() == pytest.approx((1 + 1e-6) / (4 - 1e-6), abs=1e-15)


@pytest.mark.parametrize("phi", [0.0, 0.4, -2.0, math.pi / 3])
def test_exactly_25_percent_is_not_correct(phi):
    a, b = iou_edge_pair(0.0, phi)
    assert rectangle_metric(a, b[None]) is False  # Jaccard must EXCEED 25 %


@pytest.mark.parametrize("phi", [0.0, 0.4, -2.0, math.pi / 3])
def test_just_above_25_percent_is_correct(phi):
    a, b = iou_edge_pair(1e-6, phi)  # J = 0.25 + 3.1e-7
    assert rectangle_metric(a, b[None]) is True
    a, b = iou_edge_pair(1e-7, phi)  # J = 0.25 + 3.1e-8, still far above IOU_TOL
    assert rectangle_metric(a, b[None]) is True


@pytest.mark.parametrize("phi", [0.0, 0.4, -2.0])
def test_just_below_25_percent_is_not_correct(phi):
    a, b = iou_edge_pair(-1e-6, phi)
    assert rectangle_metric(a, b[None]) is False


# --- the 30 degree edge ------------------------------------------------------------------------


def angle_edge_pair(delta: float, base: float = 0.2):
    """Same centre and size, plate edges at ``base`` and ``base + delta``; Jaccard ~0.6 at 30 deg."""
    truth = rect(100.0, 80.0, base, 40.0, 20.0)
    pred = rect(100.0, 80.0, base + delta, 40.0, 20.0)
    return pred, truth


def test_angle_edge_pairs_overlap_enough():
    pred, truth = angle_edge_pair(30 * DEG + 1e-6)
    assert rectangle_iou(pred[None], truth[None]).item() > 0.5


@pytest.mark.parametrize("base", [0.2, -1.5, 1.4])
@pytest.mark.parametrize("sign", [1, -1])
def test_exactly_30_degrees_is_correct(base, sign):
    pred, truth = angle_edge_pair(sign * 30 * DEG, base)
    assert rectangle_metric(pred, truth[None]) is True  # at most 30 degrees, inclusive


@pytest.mark.parametrize("base", [0.2, -1.5, 1.4])
@pytest.mark.parametrize("sign", [1, -1])
def test_just_inside_and_outside_30_degrees(base, sign):
    pred, truth = angle_edge_pair(sign * (30 * DEG - 1e-7), base)
    assert rectangle_metric(pred, truth[None]) is True
    pred, truth = angle_edge_pair(sign * (30 * DEG + 1e-7), base)
    assert rectangle_metric(pred, truth[None]) is False


def test_angle_is_modulo_pi():
    # Turned by pi: same grasp. 29 deg + pi: within 30 deg. (The pair straddles the +-pi/2 wrap
    # for base = 1.4.)
    for base in (0.2, 1.4):
        pred, truth = angle_edge_pair(math.pi, base)
        assert rectangle_metric(pred, truth[None]) is True
        pred, truth = angle_edge_pair(math.pi + 29 * DEG, base)
        assert rectangle_metric(pred, truth[None]) is True
        pred, truth = angle_edge_pair(math.pi - 31 * DEG, base)
        assert rectangle_metric(pred, truth[None]) is False


def test_uses_the_plate_edge_angle_not_the_long_side():
    # A square-ish truth whose plate edge p0 -> p1 is the SHORT side: the same shape labelled with
    # the other edge first is a grasp turned by 90 degrees, so it is not correct.
    truth = rect(0, 0, 0.0, 10.0, 12.0)
    relabelled = torch.roll(truth, -1, dims=0)  # p1 p2 p3 p0: plate edge now along +y
    assert rectangle_iou(truth[None], relabelled[None]).item() == pytest.approx(1.0)
    assert rectangle_metric(relabelled, truth[None]) is False
    assert rectangle_metric(torch.roll(truth, 2, dims=0), truth[None]) is True


# --- any truth, both conditions for the same truth ---------------------------------------------


def test_both_conditions_must_hold_for_the_same_truth():
    pred = rect(0, 0, 0.0, 40.0, 20.0)
    good_iou_bad_angle = rect(0, 0, 60 * DEG, 40.0, 20.0)
    good_angle_bad_iou = rect(35, 0, 0.0, 40.0, 20.0)
    truths = torch.stack([good_iou_bad_angle, good_angle_bad_iou])
    assert rectangle_iou(pred[None], good_iou_bad_angle[None]).item() > 0.25
    assert rectangle_iou(pred[None], good_angle_bad_iou[None]).item() < 0.25
    assert rectangle_metric(pred, truths) is False
    both = rect(5, 2, 10 * DEG, 40.0, 20.0)
    assert rectangle_metric(pred, torch.cat([truths, both[None]])) is True


def test_thresholds_are_used():
    pred, truth = angle_edge_pair(20 * DEG)
    assert rectangle_metric(pred, truth[None]) is True
    assert rectangle_metric(pred, truth[None], angle_threshold_deg=15.0) is False
    iou = rectangle_iou(pred[None], truth[None]).item()
    assert rectangle_metric(pred, truth[None], iou_threshold=iou - 1e-6) is True
    assert rectangle_metric(pred, truth[None], iou_threshold=iou + 1e-6) is False


def test_tolerances_are_tiny():
    assert 0 < ANGLE_TOL <= 1e-8 and 0 < IOU_TOL <= 1e-8


# --- batch, module, empty, dtype ---------------------------------------------------------------


def random_rects(n: int, seed: int, spread: float = 30.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=F64) * spread
    theta = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 2 * math.pi
    wh = torch.rand(n, 2, generator=g, dtype=F64) * 20 + 5
    return centre_to_corners(torch.cat([xy, theta[:, None], wh], dim=1))


def test_batch_matches_single_and_module():
    preds, truths = random_rects(80, 0), random_rects(5, 1)
    batch = rectangle_metric_batch(preds, truths)
    assert batch.shape == (80,) and batch.dtype == torch.bool
    assert 0 < int(batch.sum()) < 80  # the random case exercises both verdicts
    single = torch.tensor([rectangle_metric(p, truths) for p in preds])
    assert torch.equal(batch, single)
    module = RectangleMetric()
    assert torch.equal(module(preds, truths), batch)
    assert "angle_threshold_deg=30.0, iou_threshold=0.25" in repr(module)
    strict = RectangleMetric(angle_threshold_deg=10.0, iou_threshold=0.5)
    assert torch.equal(strict(preds, truths), rectangle_metric_batch(preds, truths, 10.0, 0.5))


def test_float32_gives_the_float64_verdicts():
    preds, truths = random_rects(300, 2), random_rects(6, 3)
    v64 = rectangle_metric_batch(preds, truths)
    v32 = rectangle_metric_batch(preds.float(), truths.float())
    # float32 rounding of the corners moves a pair by ~1e-6; only pairs that near an edge may flip.
    assert (v64 != v32).sum() <= 1


def test_empty_truths_is_false():
    pred = rect(0, 0, 0.0, 4.0, 2.0)
    none = torch.zeros(0, 4, 2, dtype=F64)
    assert rectangle_metric(pred, none) is False
    assert torch.equal(rectangle_metric_batch(random_rects(3, 0), none), torch.zeros(3, dtype=torch.bool))
    assert rectangle_metric_batch(none, random_rects(3, 0)).shape == (0,)


def test_self_is_correct():
    r = random_rects(50, 4)
    assert bool(rectangle_metric_batch(r, r).all())


def test_errors():
    good = random_rects(3, 0)
    bad = good.clone()
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"truths has non-finite .*indices \[1\]"):
        rectangle_metric(good[0], bad)
    with pytest.raises(ValueError, match=r"preds has non-finite .*indices \[1\]"):
        rectangle_metric_batch(bad, good)
    with pytest.raises(ValueError, match=r"pred has non-finite"):
        rectangle_metric(bad[1], good)
    flat = good.clone()
    flat[0] = 1.0
    with pytest.raises(ValueError, match=r"truths has zero-area .*indices \[0\]"):
        rectangle_metric(good[0], flat)
    with pytest.raises(ShapeError, match="pred must have shape"):
        rectangle_metric(good, good)
    with pytest.raises(ShapeError, match="truths must have shape"):
        rectangle_metric(good[0], good[0])
    with pytest.raises(ShapeError, match="preds must have shape"):
        rectangle_metric_batch(good[0], good)
    with pytest.raises(DTypeError, match="truths has dtype"):
        rectangle_metric(good[0], good.float())
    with pytest.raises(DTypeError, match="preds must be float32"):
        rectangle_metric_batch(good.long(), good.long())
    with pytest.raises(ConfigError, match="angle_threshold_deg"):
        rectangle_metric(good[0], good, angle_threshold_deg=100.0)
    with pytest.raises(ConfigError, match="iou_threshold"):
        RectangleMetric(iou_threshold=1.5)


def test_matrix_is_every_pair_and_matches_a_brute_force():
    g = torch.Generator().manual_seed(3)
    centre = torch.rand(120, 5, dtype=F64, generator=g) * torch.tensor([60, 60, 3, 60, 60], dtype=F64) + torch.tensor([0, 0, -1.5, 8, 8], dtype=F64)
    a = centre_to_corners(centre)
    b = a[:40] + torch.randn(40, 4, 2, dtype=F64, generator=g) * 0.3  # labelled rectangles are not exact rectangles
    m = rectangle_metric_matrix(a, b)
    assert m.shape == (120, 40) and 0 < int(m.sum()) < m.numel()
    # the definition, with no shortcut: angle and Jaccard index of every pair
    ca, cb = corners_to_centre(a), corners_to_centre(b)
    close = angle_difference(ca[:, 2, None], cb[None, :, 2]) <= 30 * DEG + ANGLE_TOL
    assert (m == (close & (rectangle_iou_matrix(a, b) > 0.25 + IOU_TOL))).all()
    for i in range(0, 120, 7):  # the verdict of each pair alone
        assert m[i].tolist() == [rectangle_metric(a[i], b[j : j + 1]) for j in range(40)]
    assert (m.any(dim=1) == rectangle_metric_batch(a, b)).all()
    assert (rectangle_metric_matrix(a, a) == rectangle_metric_matrix(a, a).T).all()
    assert rectangle_metric_matrix(a, b[:0]).shape == (120, 0)


def test_matrix_of_one_set_against_itself():
    # truths=None computes each pair once and mirrors it: the same verdicts as the set passed
    # twice, checked against the definition (angle and Jaccard index of every ordered pair)
    g = torch.Generator().manual_seed(5)
    centre = torch.rand(90, 5, dtype=F64, generator=g) * torch.tensor([40, 40, 3, 50, 50], dtype=F64) + torch.tensor([0, 0, -1.5, 8, 8], dtype=F64)
    a = centre_to_corners(centre)
    m = rectangle_metric_matrix(a)
    assert m.shape == (90, 90) and m.dtype == torch.bool
    assert m.diag().all() and (m == m.T).all() and 90 < int(m.sum()) < m.numel()
    ca = corners_to_centre(a)
    close = angle_difference(ca[:, 2, None], ca[None, :, 2]) <= 30 * DEG + ANGLE_TOL
    assert (m == (close & (rectangle_iou_matrix(a, a) > 0.25 + IOU_TOL))).all()
    assert (m == rectangle_metric_matrix(a, a)).all()
    assert (rectangle_metric_matrix(a.float()) == m).all()
    assert rectangle_metric_matrix(a[:0]).shape == (0, 0)
    with pytest.raises(ValueError, match="preds"):
        rectangle_metric_matrix(torch.full((2, 4, 2), float("nan"), dtype=F64))


def test_matrix_area_ratio_edge():
    # a 20 x 10 rectangle centred in a 40 x 20 one: Jaccard exactly 1/4 (the area ratio), not correct;
    # a hair larger passes: the area-ratio shortcut of the matrix must not decide either
    truth = rect(50.0, 50.0, 0.0, 40.0, 20.0)[None]
    at = rectangle_metric_matrix(torch.stack([rect(50.0, 50.0, 0.0, 20.0, 10.0), rect(50.0, 50.0, 0.0, 20.0, 10.0001)]), truth)
    assert at[:, 0].tolist() == [False, True]
