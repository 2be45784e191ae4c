r"""Per-pixel grasp target maps from labelled rectangles (the GG-CNN formulation).

Morrison, Corke, Leitner (RSS 2018) train a network to predict, at every pixel, the quality of
a grasp centred there, its angle as ``(cos 2θ, sin 2θ)`` (a grasp turned by π is the same
grasp, so the angle is doubled) and its size. The positive pixels of a labelled rectangle are its
central third along the gripper opening (the plate edge ``w`` kept whole, the opening ``h``
shrunk to ``h / 3``; see :mod:`dlsr_torch.geometry.formats` for ``w``, ``h``): there a centred
grasp with that angle and size is good. Maps, in :data:`MAP_NAMES` order:

* ``quality``: 1 inside some positive, else 0;
* ``cos2t``, ``sin2t``: of the rectangle covering the pixel (later rectangles win overlaps);
* ``width``, ``height``: ``w / size_norm``, ``h / size_norm``.

Symbols: M rectangles, V map side.
"""

from __future__ import annotations

import torch

from dlsr_torch.errors import check_shape

__all__ = ["MAP_NAMES", "grasp_targets", "SIZE_NORM"]

MAP_NAMES = ("quality", "cos2t", "sin2t", "width", "height")
#: sizes are predicted as a fraction of this many view pixels (the paper's grid tops at 90 image
#: pixels, 45 view pixels at scale 0.5; 100 keeps the targets below 1 with room)
SIZE_NORM = 100.0


def grasp_targets(rects: torch.Tensor, height: int, width: int, *, opening_fraction: float = 1.0 / 3.0) -> torch.Tensor:
    """Target maps ``(5, H, W)`` of positive rectangles ``(M, 5)`` (centre form, map pixels).

    Args:
        rects: ``(M, 5)`` ``(x, y, θ, w, h)`` in map pixel coordinates (pixel centres at integers).
        height, width: map size.
        opening_fraction: the central part of the opening that is positive (1/3, GG-CNN).
    """
    check_shape(rects, "rects", (None, 5))
    out = torch.zeros(5, height, width, dtype=torch.float32)
    if rects.shape[0] == 0:
        return out
    r = rects.double()
    yy, xx = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    dx = xx[None] - r[:, 0, None, None]
    dy = yy[None] - r[:, 1, None, None]
    c, s = torch.cos(r[:, 2])[:, None, None], torch.sin(r[:, 2])[:, None, None]
    u = dx * c + dy * s  # along the plate edge
    v = -dx * s + dy * c  # along the opening
    inside = (u.abs() <= r[:, 3, None, None] / 2) & (v.abs() <= r[:, 4, None, None] * opening_fraction / 2)  # (M, H, W)
    # the last rectangle covering a pixel wins
    idx = torch.arange(r.shape[0])[:, None, None].expand_as(inside)
    owner = torch.where(inside, idx, torch.full_like(idx, -1)).amax(dim=0)  # (H, W)
    hit = owner >= 0
    o = owner.clamp_min(0)
    vals = torch.stack([torch.ones_like(r[:, 0]), torch.cos(2 * r[:, 2]), torch.sin(2 * r[:, 2]), r[:, 3] / SIZE_NORM, r[:, 4] / SIZE_NORM], dim=1)
    out[:, hit] = vals[o[hit]].T.float()
    return out
