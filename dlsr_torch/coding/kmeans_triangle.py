"""K-means "triangle" coding (Coates, Lee, Ng 2011, "An analysis of single-layer networks in
unsupervised feature learning", AISTATS)::

    f_k(x) = max(0, μ(z) − z_k),   z_k = ‖x − d_k‖₂,   μ(z) = (1/K) Σ_k z_k

about half the features are zero: an atom is active when it is closer than average.
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch._linalg import linear
from dlsr_torch.coding._checks import check_codes_input

__all__ = ["kmeans_triangle", "KMeansTriangle"]


def kmeans_triangle(x: torch.Tensor, dictionary: torch.Tensor) -> torch.Tensor:
    """K-means triangle codes ``max(0, μ − z_k)`` with ``z_k = ‖x − d_k‖`` (Coates et al. 2011).

    Distances come from ``‖x‖² − 2 x Dᵀ + ‖d‖²`` clamped at 0 (round-off can make it slightly
    negative), so no ``(N, K, P)`` tensor is formed.

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms (centroids) as rows, same dtype and device.

    Returns:
        ``(N, K)`` non-negative codes, dtype of ``x``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors.
    """
    check_codes_input(x, dictionary)
    x_sq = torch.linalg.vector_norm(x, dim=1, keepdim=True).square_()  # a fused reduction: no (N, P) square
    d_sq = dictionary.square().sum(dim=1)
    z = linear(x, dictionary * -2.0, d_sq)  # ‖d‖² - 2 x Dᵀ (x (-2 D) is exact; oneDNN where faster, dlsr_torch._linalg)
    z = z.add_(x_sq).clamp_min_(0.0).sqrt_()
    mu = z.mean(dim=1, keepdim=True)
    return torch.sub(mu, z, out=z).clamp_min_(0.0)


class KMeansTriangle(nn.Module):
    """K-means triangle coding as a module: ``forward(x, dictionary)`` is :func:`kmeans_triangle`."""

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor) -> torch.Tensor:
        """Code ``x (N, P)`` against ``dictionary (K, P)``; returns ``(N, K)``."""
        return kmeans_triangle(x, dictionary)
