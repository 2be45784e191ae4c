r"""The rectangle metric for grasp detection (Jiang, Moseson, Saxena, ICRA 2011).

A predicted grasp rectangle is **correct** when at least one ground-truth rectangle ``g`` has

1. an angle difference ``|theta_pred - theta_g|`` (modulo ``pi``, since a rectangle turned by
   ``pi`` is the same grasp) of **at most** ``angle_threshold_deg`` (30 degrees), and
2. a Jaccard index ``|pred ∩ g| / |pred ∪ g|`` **strictly greater than** ``iou_threshold``
   (25 %).

Both conditions must hold for the *same* truth. The angle of a rectangle is that of its plate
edge ``p0 -> p1`` (:func:`dlsr_torch.geometry.formats.corners_to_centre`).

Edge semantics, exactly: a pair whose true angle difference is exactly 30 degrees passes, one
whose true Jaccard index is exactly 25 % fails. Rounding would otherwise decide such pairs at
random, so the comparisons carry fixed tolerances well above float64 rounding (~1e-15) and far
below any meaningful geometric difference:

* angle: ``difference <= radians(angle_threshold_deg) + ANGLE_TOL`` with ``ANGLE_TOL = 1e-9`` rad;
* Jaccard: ``J > iou_threshold + IOU_TOL`` with ``IOU_TOL = 1e-9``.

To make this independent of the input dtype, the metric evaluates angles and Jaccard indices in
float64 (float32 corners are converted exactly): a pair therefore gets the same verdict whether
its corners come as float32 or float64. The tolerances apply to the rectangles the corners
actually represent: float32 rounding of pixel coordinates moves a pair by ~1e-5, far more than
the tolerances, so "exactly at the edge" is only meaningful for float64 corners.

No truths (``M = 0``): nothing can be matched, so the prediction is **not** correct (``False``),
the convention that counts such a prediction as a miss.

Symbols: ``N`` predictions, ``M`` ground-truth rectangles.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dlsr_torch.errors import ConfigError, check_float, check_same_device, check_shape
from dlsr_torch.geometry.formats import corners_to_centre
from dlsr_torch.geometry.iou import _check_rectangles, _iou_matrix, polygon_area

__all__ = [
    "ANGLE_TOL",
    "IOU_TOL",
    "angle_difference",
    "rectangle_metric",
    "rectangle_metric_batch",
    "rectangle_metric_matrix",
    "RectangleMetric",
]

ANGLE_TOL = 1e-9  # radians; see the module docstring
IOU_TOL = 1e-9


def angle_difference(theta_a: torch.Tensor, theta_b: torch.Tensor) -> torch.Tensor:
    """Difference of grasp angles modulo ``pi``, in ``[0, pi/2]``, broadcasting.

    Grasp angles are defined modulo ``pi`` (:mod:`dlsr_torch.geometry.formats`), so 89 degrees
    and -89 degrees differ by 2 degrees, and 0 and ``pi`` by 0.

    Args:
        theta_a: float tensor of angles in radians, any shape.
        theta_b: float tensor broadcastable with ``theta_a``.

    Returns:
        The broadcast shape, values in ``[0, pi/2]``, dtype of the inputs.

    Raises:
        DTypeError: not float32/float64, or different dtypes.
    """
    if not isinstance(theta_a, torch.Tensor) or not isinstance(theta_b, torch.Tensor):
        raise TypeError("theta_a and theta_b must be torch.Tensors")
    check_float(("theta_a", theta_a), ("theta_b", theta_b))
    d = torch.remainder(theta_a - theta_b, math.pi)
    return torch.minimum(d, math.pi - d).clamp_min(0)


def _check_thresholds(angle_threshold_deg: float, iou_threshold: float) -> None:
    if not 0 <= angle_threshold_deg <= 90:
        raise ConfigError(f"angle_threshold_deg must be in [0, 90] (angles are modulo 180), got {angle_threshold_deg}")
    if not 0 <= iou_threshold < 1:
        raise ConfigError(f"iou_threshold must be in [0, 1), got {iou_threshold}")


def _metric_matrix(preds: torch.Tensor, truths: torch.Tensor | None, angle_threshold_deg: float, iou_threshold: float) -> torch.Tensor:
    """``(N, M)`` bool: prediction i is correct with respect to truth j. Inputs checked.
    ``truths`` None: ``preds`` against themselves, each pair's Jaccard index computed once (for
    ``i < j``) and mirrored, so the matrix is exactly symmetric, with a True diagonal."""
    symmetric = truths is None
    preds = preds.double()
    truths = preds if symmetric else truths.double()
    cp, ct = corners_to_centre(preds), corners_to_centre(truths)
    dtheta = angle_difference(cp[:, 2, None], ct[None, :, 2])
    close = dtheta <= math.radians(angle_threshold_deg) + ANGLE_TOL
    # the Jaccard index is at most min(area) / max(area): pairs of too different areas fail
    # without their intersection (a necessary condition only, so no verdict changes)
    area_p, area_t = polygon_area(preds), polygon_area(truths)
    possible = torch.minimum(area_p[:, None], area_t[None, :]) > iou_threshold * torch.maximum(area_p[:, None], area_t[None, :])
    where = close & possible
    if symmetric:
        where = torch.triu(where, diagonal=1)
    overlap = _iou_matrix(preds, truths, where=where) > iou_threshold + IOU_TOL
    if symmetric:
        overlap = overlap | overlap.T
        overlap.fill_diagonal_(True)
    return close & overlap


def rectangle_metric_batch(
    preds: torch.Tensor,
    truths: torch.Tensor,
    angle_threshold_deg: float = 30.0,
    iou_threshold: float = 0.25,
) -> torch.Tensor:
    """The rectangle metric for every prediction against one image's truths, ``-> (N,)`` bool.

    See the module docstring for the criterion and its exact edge semantics.

    Args:
        preds: ``(N, 4, 2)`` float32/float64 corners of the predicted rectangles.
        truths: ``(M, 4, 2)`` corners of the ground-truth rectangles (``M`` may be 0), same
            dtype and device.
        angle_threshold_deg: largest accepted angle difference, degrees (inclusive).
        iou_threshold: Jaccard index that must be exceeded (exclusive).

    Returns:
        ``(N,)`` bool tensor on the device of ``preds``; all False when ``M = 0``.

    Raises:
        ShapeError: wrong shapes. DTypeError: wrong dtypes. DeviceError: different devices.
        ValueError: NaN/inf, zero-area or non-convex rectangles (naming the argument and indices).
        ConfigError: thresholds out of range.
    """
    return rectangle_metric_matrix(preds, truths, angle_threshold_deg, iou_threshold).any(dim=1)


def rectangle_metric_matrix(
    preds: torch.Tensor,
    truths: torch.Tensor | None = None,
    angle_threshold_deg: float = 30.0,
    iou_threshold: float = 0.25,
) -> torch.Tensor:
    """The rectangle metric of every prediction against every truth, ``-> (N, M)`` bool.

    ``[i, j]`` is True when prediction ``i`` passes against truth ``j`` alone (the module
    docstring's criterion and edge semantics); :func:`rectangle_metric_batch` is its ``any`` over
    ``j``.

    Args:
        preds: ``(N, 4, 2)`` float32/float64 corners.
        truths: ``(M, 4, 2)`` corners, same dtype and device; None: ``preds`` against themselves
            (``(N, N)``, as the minimum-Bayes-risk consensus of :mod:`dlsr_torch.detection.consensus`
            needs). The metric is symmetric, so then each pair's Jaccard index is computed once,
            about half the work of passing ``preds`` twice, and the matrix is exactly symmetric
            (passing the same set twice can differ by rounding at the threshold).
        angle_threshold_deg, iou_threshold: as :func:`rectangle_metric_batch`.

    Raises:
        As :func:`rectangle_metric_batch`.
    """
    named = [("preds", preds)] + ([("truths", truths)] if truths is not None else [])
    for name, t in named:
        check_shape(t, name, (None, 4, 2))
    check_float(*named)
    _check_thresholds(angle_threshold_deg, iou_threshold)
    check_same_device(*named)
    for name, t in named:
        _check_rectangles(t, name)
    n_truths = preds.shape[0] if truths is None else truths.shape[0]
    if n_truths == 0 or preds.shape[0] == 0:
        return torch.zeros(preds.shape[0], n_truths, dtype=torch.bool, device=preds.device)
    return _metric_matrix(preds, truths, angle_threshold_deg, iou_threshold)


def rectangle_metric(
    pred: torch.Tensor,
    truths: torch.Tensor,
    angle_threshold_deg: float = 30.0,
    iou_threshold: float = 0.25,
) -> bool:
    """Is one predicted rectangle correct under the rectangle metric (Jiang et al. 2011)?

    True when some truth is within ``angle_threshold_deg`` (inclusive) in angle modulo ``pi``
    and has a Jaccard index above ``iou_threshold`` (exclusive) with ``pred``; see the module
    docstring for the tolerances at the edges. False when there are no truths.

    Args:
        pred: ``(4, 2)`` float32/float64 corners of the prediction.
        truths: ``(M, 4, 2)`` corners of the ground truth, same dtype and device.
        angle_threshold_deg: largest accepted angle difference, degrees.
        iou_threshold: Jaccard index that must be exceeded.

    Returns:
        A Python bool.

    Raises:
        As :func:`rectangle_metric_batch`.
    """
    check_shape(pred, "pred", (4, 2))
    check_shape(truths, "truths", (None, 4, 2))
    check_float(("pred", pred), ("truths", truths))
    check_same_device(("pred", pred), ("truths", truths))
    _check_thresholds(angle_threshold_deg, iou_threshold)
    _check_rectangles(pred[None], "pred")
    _check_rectangles(truths, "truths")
    if truths.shape[0] == 0:
        return False
    return bool(_metric_matrix(pred[None], truths, angle_threshold_deg, iou_threshold).any())


class RectangleMetric(nn.Module):
    """Module form of :func:`rectangle_metric_batch`: ``(N, 4, 2), (M, 4, 2) -> (N,)`` bool."""

    def __init__(self, angle_threshold_deg: float = 30.0, iou_threshold: float = 0.25):
        super().__init__()
        _check_thresholds(angle_threshold_deg, iou_threshold)
        self.angle_threshold_deg = angle_threshold_deg
        self.iou_threshold = iou_threshold

    def forward(self, preds: torch.Tensor, truths: torch.Tensor) -> torch.Tensor:
        return rectangle_metric_batch(preds, truths, self.angle_threshold_deg, self.iou_threshold)

    def extra_repr(self) -> str:
        return f"angle_threshold_deg={self.angle_threshold_deg}, iou_threshold={self.iou_threshold}"
