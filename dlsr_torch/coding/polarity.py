"""Polarity split (Coates & Ng 2011, ICML): ``w ↦ [max(w, 0), max(−w, 0)]``.

Doubles the feature count so that a linear classifier can weigh positive and negative responses
of an atom separately.
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch.errors import ConfigError, check_float

__all__ = ["polarity_split", "PolaritySplit"]


def _check_dim(codes: torch.Tensor, dim: int) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int) or not -codes.dim() <= dim < codes.dim():
        raise ConfigError(f"dim must be an int in [{-codes.dim()}, {codes.dim()}) for codes of shape {tuple(codes.shape)}, got {dim!r}")
    return dim


def polarity_split(codes: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Split codes into their positive and negative parts along ``dim``.

    Args:
        codes: ``(N, K)`` codes, or ``(B, K, H, W)`` code maps; float32 or float64.
        dim: the atom axis (1 for both layouts).

    Returns:
        ``[max(w, 0), max(−w, 0)]`` concatenated along ``dim``: ``(N, 2K)`` or ``(B, 2K, H, W)``.

    Raises:
        TypeError: ``codes`` is not a tensor.
        DTypeError: not float32/float64.
        ConfigError: ``dim`` out of range.
    """
    if not isinstance(codes, torch.Tensor):
        raise TypeError(f"codes must be a torch.Tensor, got {type(codes).__name__}")
    check_float(("codes", codes))
    dim = _check_dim(codes, dim)
    return torch.cat([codes.clamp_min(0.0), codes.neg().clamp_min_(0.0)], dim=dim)


class PolaritySplit(nn.Module):
    """Polarity split as a module: ``forward(codes)`` is :func:`polarity_split`.

    Args:
        dim: the atom axis.
    """

    def __init__(self, dim: int = 1):
        super().__init__()
        if isinstance(dim, bool) or not isinstance(dim, int):
            raise ConfigError(f"dim must be an int, got {dim!r}")
        self.dim = dim

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        """``(N, K)`` → ``(N, 2K)`` or ``(B, K, H, W)`` → ``(B, 2K, H, W)``."""
        return polarity_split(codes, self.dim)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"
