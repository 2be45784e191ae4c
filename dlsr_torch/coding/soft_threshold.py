"""Two-sided soft-threshold coding (Coates & Ng 2011, "The importance of encoding versus training
with sparse coding and vector quantization", ICML)::

    w = sign(z) ⊙ max(|z| − τ, 0),   z = x Dᵀ

One matmul and one shrink; with τ = 0 it is the plain linear code ``x Dᵀ``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch._linalg import linear
from dlsr_torch.coding._checks import check_codes_input
from dlsr_torch.errors import ConfigError

__all__ = ["soft_threshold", "SoftThreshold"]


def _check_tau(tau: float) -> float:
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not tau >= 0 or tau == float("inf"):
        raise ConfigError(f"tau must be a finite float >= 0, got {tau!r}")
    return float(tau)


def soft_threshold(x: torch.Tensor, dictionary: torch.Tensor, tau: float) -> torch.Tensor:
    """Soft-threshold codes ``sign(z) max(|z| − τ, 0)`` of ``z = x Dᵀ`` (Coates & Ng 2011).

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms as rows, same dtype and device.
        tau: threshold τ >= 0 (the paper's α; 0.5 on whitened patches in Trottier et al. 2017).

    Returns:
        ``(N, K)`` codes, dtype of ``x``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors.
        ConfigError: ``tau`` negative, infinite or not a number.
    """
    check_codes_input(x, dictionary)
    tau = _check_tau(tau)
    # softshrink is exactly z − clamp(z, −τ, τ) = sign(z) max(|z| − τ, 0) in one pass.
    return F.softshrink(linear(x, dictionary), tau)  # x Dᵀ (oneDNN where faster, dlsr_torch._linalg)


class SoftThreshold(nn.Module):
    """Soft-threshold coding as a module: ``forward(x, dictionary)`` is :func:`soft_threshold`.

    Args:
        tau: threshold τ >= 0.
    """

    def __init__(self, tau: float):
        super().__init__()
        self.tau = _check_tau(tau)

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor) -> torch.Tensor:
        """Code ``x (N, P)`` against ``dictionary (K, P)``; returns ``(N, K)``."""
        return soft_threshold(x, dictionary, self.tau)

    def extra_repr(self) -> str:
        return f"tau={self.tau}"
