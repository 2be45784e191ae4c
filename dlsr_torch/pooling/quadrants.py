r"""Sum pooling of patch codes over the four quadrants of a rectangle crop.

Trottier, Giguère, Chaib-draa (WACV 2017), after Coates, Lee, Ng (AISTATS 2011): the codes of
all ``p x p`` patches of an ``S x S`` crop are summed over the crop's four quadrants, and the four
sums are concatenated.

Quadrant boundaries. The patch with top-left pixel ``(r, c)`` covers rows ``r .. r+p-1``; its
centre is at ``r + p/2`` in continuous pixel coordinates (pixel edges at integers). The crop's
centre line is at ``S/2``. A patch whose centre is above (left of) the line belongs to the top
(left) half, one below (right of) it to the bottom (right) half, and a patch centred *on* the
line (for S = 24, p = 6 the row ``r = 9``) counts half in each: the pooling is then symmetric
under the turn by pi that maps a grasp onto itself. The weights are a ``(4, L)`` matrix, in the
order top-left, top-right, bottom-left, bottom-right (rows of the crop run along the gripper's
opening, columns along the plates; see :mod:`dlsr_torch.crops`).

Symbols: ``N`` crops, ``L`` patches per crop, ``F`` code length (``2K`` after polarity split).
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch.errors import ConfigError, ShapeError, check_shape

__all__ = ["quadrant_weights", "quadrant_sum_pool", "polarity_quadrant_pool", "QuadrantSumPool"]


def _half_weights(size: int, patch_size: int, stride: int, dtype, device) -> torch.Tensor:
    """``(2, n)`` weights of the 1-D patch positions in the first / second half."""
    starts = torch.arange(0, size - patch_size + 1, stride, device=device, dtype=torch.float64)
    centres = starts + patch_size / 2.0
    mid = size / 2.0
    first = (centres < mid).double() + 0.5 * (centres == mid).double()
    return torch.stack([first, 1.0 - first]).to(dtype)


def quadrant_weights(
    size: int = 24, patch_size: int = 6, stride: int = 1, *, dtype: torch.dtype = torch.float32, device=None
) -> torch.Tensor:
    """The ``(4, L)`` pooling weights of the patches of an ``S x S`` crop, ``L = n * n`` with
    ``n = (S - p) // stride + 1``, patches in row-major order (as ``F.unfold`` lists them)."""
    if patch_size > size or patch_size < 1 or stride < 1:
        raise ConfigError(f"need 1 <= patch_size <= size and stride >= 1, got size={size}, patch_size={patch_size}, stride={stride}")
    h = _half_weights(size, patch_size, stride, dtype, device)  # (2, n)
    # quadrant (a, b): row half a, column half b
    w = torch.einsum("ai,bj->abij", h, h)  # (2, 2, n, n)
    return w.reshape(4, -1)


def quadrant_sum_pool(codes: torch.Tensor, weights: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Sum-pool patch codes over the four quadrants.

    Args:
        codes: ``(N, L, F)`` codes of each crop's patches, patches in row-major order.
        weights: ``(4, L)`` from :func:`quadrant_weights`.
        valid: optional ``(N, L)`` bool; patches that are False (e.g. entirely in the masked
            padding of a crop) contribute nothing.

    Returns:
        ``(N, 4 * F)``: the four quadrant sums, concatenated in the order of ``weights``' rows.
    """
    check_shape(codes, "codes", (None, None, None))
    check_shape(weights, "weights", (4, codes.shape[1]))
    if valid is not None:
        check_shape(valid, "valid", (codes.shape[0], codes.shape[1]))
        w = weights.to(codes.dtype)[None] * valid.to(codes.dtype)[:, None, :]  # (N, 4, L)
        codes = codes.masked_fill(~valid[..., None], 0.0)  # a NaN code of an invalid patch stays out (0 x NaN is NaN)
        pooled = torch.bmm(w, codes)  # (N, 4, F)
    else:
        pooled = torch.einsum("ql,nlf->nqf", weights.to(codes.dtype), codes)
    return pooled.reshape(codes.shape[0], -1)


def polarity_quadrant_pool(
    codes: torch.Tensor, weights: torch.Tensor, valid: torch.Tensor | None = None, *, nonnegative: bool = False
) -> torch.Tensor:
    """Polarity split then quadrant sum pooling, without the ``(N, L, 2F)`` split tensor.

    The same values as ``quadrant_sum_pool(cat([max(c, 0), max(-c, 0)], dim=2), weights, valid)``
    (Coates, Ng 2011's split of Trottier et al., WACV 2017): each half is pooled on its own,
    the negative one as ``-(weights @ min(c, 0))``, and the halves are interleaved per quadrant.

    Args:
        codes: ``(N, L, F)``.
        weights: ``(4, L)`` from :func:`quadrant_weights`.
        valid: optional ``(N, L)`` bool (False patches contribute nothing).
        nonnegative: the caller guarantees ``codes >= 0`` (k-means triangle codes): the
            positive half is pooled as is and the negative half is 0, the same values without
            the two clamps.

    Returns:
        ``(N, 4 * 2F)``: per quadrant, the pooled positive parts then the pooled negative parts.
    """
    check_shape(codes, "codes", (None, None, None))
    check_shape(weights, "weights", (4, codes.shape[1]))
    w = weights.to(codes.dtype)[None].expand(codes.shape[0], -1, -1)  # (N, 4, L)
    if valid is not None:
        check_shape(valid, "valid", (codes.shape[0], codes.shape[1]))
        w = w * valid.to(codes.dtype)[:, None, :]
        codes = codes.masked_fill(~valid[..., None], 0.0)  # a NaN code of an invalid patch stays out (0 x NaN is NaN)
    if nonnegative:
        pos = torch.bmm(w, codes)  # (N, 4, F)
        neg = torch.zeros_like(pos)
    else:
        pos = torch.bmm(w, codes.clamp_min(0.0))
        neg = torch.bmm(w, codes.clamp_max(0.0)).neg_()
    return torch.cat([pos, neg], dim=2).reshape(codes.shape[0], -1)


class QuadrantSumPool(nn.Module):
    """Module around :func:`quadrant_sum_pool` holding the weights of one crop geometry."""

    def __init__(self, size: int = 24, patch_size: int = 6, stride: int = 1):
        super().__init__()
        self.size, self.patch_size, self.stride = size, patch_size, stride
        self.register_buffer("weights", quadrant_weights(size, patch_size, stride, dtype=torch.float64), persistent=False)

    def forward(self, codes: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`quadrant_sum_pool`: codes ``(N, L, F)`` -> ``(N, 4F)``."""
        return quadrant_sum_pool(codes, self._weights_for(codes), valid)

    def forward_split(self, codes: torch.Tensor, valid: torch.Tensor | None = None, *, nonnegative: bool = False) -> torch.Tensor:
        """:func:`polarity_quadrant_pool`: codes ``(N, L, F)`` -> ``(N, 8F)``, the pooling of the
        polarity-split codes ``[max(c, 0), max(-c, 0)]``."""
        return polarity_quadrant_pool(codes, self._weights_for(codes), valid, nonnegative=nonnegative)

    def _weights_for(self, codes: torch.Tensor) -> torch.Tensor:
        if codes.dim() != 3 or codes.shape[1] != self.weights.shape[1]:
            raise ShapeError(
                f"codes must be (N, {self.weights.shape[1]}, F) for {self.size}x{self.size} crops of "
                f"{self.patch_size}x{self.patch_size} patches, got {tuple(codes.shape)}"
            )
        return self.weights

    def extra_repr(self) -> str:
        return f"size={self.size}, patch_size={self.patch_size}, stride={self.stride}"
