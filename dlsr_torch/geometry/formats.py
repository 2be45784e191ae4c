r"""Grasp-rectangle formats and the one conversion between them.

Conventions (written once here; every other module refers to this docstring):

* Image coordinates are pixels, ``x`` to the right (column), ``y`` **down** (row).
* **Corners** ``(N, 4, 2)``: the four corners ``p0, p1, p2, p3`` as ``(x, y)``, in the order of
  the Cornell files (Jiang, Moseson, Saxena, ICRA 2011): ``p0 -> p1`` is the edge along which a
  gripper plate lies, the corners go round the rectangle, so ``p1 -> p2`` is the gripper's
  opening.
* **Centre form** ``(N, 5)`` = ``(x, y, theta, w, h)``:

  - ``(x, y)`` the centre, the mean of the four corners;
  - ``theta`` the angle of the plate edge ``p0 -> p1`` in **radians**, measured from the
    ``+x`` axis towards ``+y`` (so, with ``y`` down, clockwise on screen), wrapped to
    ``[-pi/2, pi/2)``: a rectangle turned by ``pi`` is the same grasp;
  - ``w = |p1 - p0|`` the plate-edge length, ``h = |p2 - p1|`` the gripper opening.

  Going back, ``u = (cos theta, sin theta)``, ``v = (-sin theta, cos theta)`` and
  ``p0 = c - w/2 u - h/2 v``, ``p1 = p0 + w u``, ``p2 = p1 + h v``, ``p3 = p0 + h v``.

Symbols: ``N`` rectangles.
"""

from __future__ import annotations

import math

import torch

from dlsr_torch.errors import check_shape

__all__ = ["corners_to_centre", "centre_to_corners", "wrap_angle", "rectangularity_error"]


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Wrap grasp angles (radians) to ``[-pi/2, pi/2)``; grasps are symmetric under a turn by pi."""
    if not isinstance(theta, torch.Tensor):
        raise TypeError(f"theta must be a torch.Tensor of angles in radians, got {type(theta).__name__}; "
                        "wrap a number with torch.tensor(theta)")
    wrapped = torch.remainder(theta + math.pi / 2, math.pi) - math.pi / 2
    # remainder of a tiny negative number rounds up to pi itself (theta just below -pi/2), which
    # would give pi/2, outside the half-open range.
    wrapped = torch.where(wrapped >= math.pi / 2, wrapped - math.pi, wrapped)
    if wrapped.is_floating_point() and wrapped.dtype != torch.float64:
        # float32(-pi/2) lies below -pi/2: read in float64 (corners_to_centre of its corners) it
        # wraps to +pi/2, the rectangle turned by pi, so a 90 degree candidate and its corners
        # were cropped at opposite orientations. Such values move up by one ulp.
        below = wrapped.double() < -math.pi / 2
        wrapped = torch.where(below, torch.nextafter(wrapped, torch.zeros_like(wrapped)), wrapped)
    return wrapped


def corners_to_centre(corners: torch.Tensor) -> torch.Tensor:
    """Corners ``(N, 4, 2)`` to centre form ``(N, 5)`` = ``(x, y, theta, w, h)``.

    See the module docstring for the convention. Corners that are not exactly a rectangle are
    summarised by their centroid, the angle and length of ``p0 -> p1`` and the length of
    ``p1 -> p2`` (use :func:`rectangularity_error` to detect them).

    Args:
        corners: ``(N, 4, 2)`` float tensor.

    Returns:
        ``(N, 5)`` tensor of the same dtype and device.
    """
    check_shape(corners, "corners", (None, 4, 2))
    if not corners.is_floating_point():
        corners = corners.double()
    centre = corners.mean(dim=1)
    e01 = corners[:, 1] - corners[:, 0]
    e12 = corners[:, 2] - corners[:, 1]
    theta = wrap_angle(torch.atan2(e01[:, 1], e01[:, 0]))
    w = e01.norm(dim=-1)
    h = e12.norm(dim=-1)
    return torch.cat([centre, theta[:, None], w[:, None], h[:, None]], dim=1)


def centre_to_corners(rects: torch.Tensor) -> torch.Tensor:
    """Centre form ``(N, 5)`` to corners ``(N, 4, 2)``; the inverse of :func:`corners_to_centre`
    up to the corner order (``p1 -> p2`` always goes along ``+v``, see the module docstring).

    Args:
        rects: ``(N, 5)`` float tensor ``(x, y, theta, w, h)``.

    Returns:
        ``(N, 4, 2)`` tensor of the same dtype and device.
    """
    check_shape(rects, "rects", (None, 5))
    if not rects.is_floating_point():
        rects = rects.double()
    c = rects[:, :2]
    theta, w, h = rects[:, 2], rects[:, 3], rects[:, 4]
    u = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)
    v = torch.stack([-torch.sin(theta), torch.cos(theta)], dim=-1)
    p0 = c - 0.5 * w[:, None] * u - 0.5 * h[:, None] * v
    p1 = p0 + w[:, None] * u
    p2 = p1 + h[:, None] * v
    p3 = p0 + h[:, None] * v
    return torch.stack([p0, p1, p2, p3], dim=1)


def rectangularity_error(corners: torch.Tensor) -> torch.Tensor:
    """How far four corners are from a rectangle, relative to its size, ``(N, 4, 2) -> (N,)``.

    Four points in order round the shape form a rectangle iff opposite edges are equal and
    opposite (a parallelogram) and the two diagonals have equal length. The error is the
    largest violation of these, divided by the longer side: 0 for an exact rectangle;
    hand-labelled Cornell rectangles are within a few percent.
    """
    check_shape(corners, "corners", (None, 4, 2))
    if not corners.is_floating_point():
        corners = corners.double()
    p0, p1, p2, p3 = corners.unbind(dim=1)
    opposite_a = ((p1 - p0) + (p3 - p2)).norm(dim=-1)
    opposite_b = ((p2 - p1) + (p0 - p3)).norm(dim=-1)
    diagonals = ((p2 - p0).norm(dim=-1) - (p3 - p1).norm(dim=-1)).abs()
    scale = torch.maximum((p1 - p0).norm(dim=-1), (p2 - p1).norm(dim=-1))
    worst = torch.stack([opposite_a, opposite_b, diagonals], dim=-1).amax(dim=-1)
    return worst / scale.clamp_min(torch.finfo(scale.dtype).tiny)
