r"""Grasp rectangles from GraspNet's maps: the best local maxima of the smoothed quality.

The quality logit is turned into a probability and smoothed by a Gaussian (σ = 2 map pixels,
as GG-CNN filters its output); the top-k local maxima (3x3 max-pool peaks) become rectangles
``(x, y, θ, w, h)`` with ``θ = ½ atan2(sin 2θ, cos 2θ)`` and the sizes read at the peak.

Symbols: B views, V map side, k detections.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from dlsr_torch.graspnet.targets import SIZE_NORM

__all__ = ["decode_grasps"]


def _gaussian(sigma: float, dtype, device) -> torch.Tensor:
    r = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-r, r + 1, dtype=dtype, device=device)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def decode_grasps(maps: torch.Tensor, top_k: int = 5, *, sigma: float = 2.0, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rectangles ``(B, k, 5)`` (map pixels) and scores ``(B, k)`` from raw maps ``(B, 5, H, W)``.

    Args:
        maps: GraspNet's output (quality logit, cos 2θ, sin 2θ, width, height).
        top_k: detections per view, best first.
        sigma: Gaussian smoothing of the quality in map pixels (0: none).
        valid: optional ``(B, H, W)`` bool; peaks are only taken where True, and an invalid
            pixel neither is one nor hides a valid neighbour (it is left out before the 3 x 3
            peak test).

    Returns:
        ``rects`` and ``scores``; a view with fewer than ``k`` peaks has score ``-inf`` in its
        last entries (their rectangles are placeholders, not detections).
    """
    from dlsr_torch.errors import DTypeError, check_shape

    check_shape(maps, "maps", ("B", 5, "H", "W"))
    b, _, h, w = maps.shape
    if valid is not None:
        check_shape(valid, "valid", (b, h, w))
        if valid.dtype != torch.bool:
            raise DTypeError(f"valid must be a bool tensor, got {valid.dtype}")
    q = torch.sigmoid(maps[:, :1])
    if sigma > 0:
        g = _gaussian(sigma, q.dtype, q.device)
        r = g.shape[0] // 2
        q = F.conv2d(F.pad(q, (r, r, 0, 0), mode="replicate"), g.view(1, 1, 1, -1))
        q = F.conv2d(F.pad(q, (0, 0, r, r), mode="replicate"), g.view(1, 1, -1, 1))
    q = q[:, 0]
    if valid is not None:
        q = q.masked_fill(~valid, -math.inf)
    is_peak = (q == F.max_pool2d(q[:, None], 3, stride=1, padding=1)[:, 0]) & torch.isfinite(q)
    peaks = q.masked_fill(~is_peak, -math.inf)
    k = min(top_k, h * w)
    scores, idx = peaks.flatten(1).topk(k, dim=1)
    ys, xs = (idx // w), (idx % w)
    flat = maps.flatten(2)  # (B, 5, H W)
    at = torch.gather(flat, 2, idx[:, None, :].expand(b, 5, k))  # (B, 5, k)
    theta = 0.5 * torch.atan2(at[:, 2], at[:, 1])
    size_w = at[:, 3].clamp_min(0.02) * SIZE_NORM
    size_h = at[:, 4].clamp_min(0.02) * SIZE_NORM
    rects = torch.stack([xs.to(maps.dtype), ys.to(maps.dtype), theta, size_w, size_h], dim=2)
    return rects, scores
