"""Dense patch extraction from grasp-rectangle crops, with the validity mask carried along.

Trottier, Giguere, Chaib-draa (WACV 2017) describe each 24x24 crop by all its 6x6 patches
(stride 1, so L = (24 - 6 + 1)^2 = 361 patches per crop) over the 8 channels, P = 8*6*6 = 288.
"""

from __future__ import annotations

import torch

from dlsr_torch.errors import ConfigError, DTypeError, check_float, check_same_device, check_shape

__all__ = ["extract_patches", "patch_grid", "PatchExtractor"]


def _check_geometry(side: int, patch_size: int, stride: int) -> None:
    if not isinstance(patch_size, int) or patch_size <= 0:
        raise ConfigError(f"patch_size must be a positive int, got {patch_size!r}")
    if not isinstance(stride, int) or stride <= 0:
        raise ConfigError(f"stride must be a positive int, got {stride!r}")
    if patch_size > side:
        raise ConfigError(f"patch_size={patch_size} is larger than the crop side S={side}; use a smaller patch")


def patch_grid(side: int, patch_size: int = 6, stride: int = 1) -> torch.Tensor:
    """Top-left ``(row, col)`` of every patch, in the order :func:`extract_patches` returns them.

    Args:
        side: crop side S.
        patch_size: patch side p.
        stride: step between patches.

    Returns:
        ``(L, 2)`` int64, row-major (the order of ``F.unfold``), ``L = ((S - p) // stride + 1)^2``.
    """
    _check_geometry(side, patch_size, stride)
    starts = torch.arange(0, side - patch_size + 1, stride)
    rows, cols = torch.meshgrid(starts, starts, indexing="ij")
    return torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=1)


def extract_patches(
    crops: torch.Tensor,
    mask: torch.Tensor | None = None,
    patch_size: int = 6,
    stride: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """All ``p x p`` patches of every crop, flattened in conv-weight order, with their masks.

    A patch is flattened as a conv weight ``(C, p, p)`` is (channel slowest, then row, then
    column: the order of ``F.unfold``), so a dictionary ``(K, P)`` reshaped to ``(K, C, p, p)`` is
    a conv weight. The per-crop axis is kept so pooling can map patch positions (see
    :func:`patch_grid`) to quadrants.

    The mask travels elementwise: entry ``(c, i, j)`` of a patch is valid iff its pixel ``(i, j)``
    is valid; all channels share the pixel mask (missing depth masks the whole pixel).

    Args:
        crops: ``(N, C, S, S)`` float32/float64 crops.
        mask: ``(N, S, S)`` bool pixel validity, or None for all valid.
        patch_size: patch side p (6 in the paper).
        stride: step between patches (1 in the paper).

    Returns:
        patches: ``(N, L, P)`` with ``P = C * p * p`` and ``L = ((S - p) // stride + 1)^2``.
        patch_mask: ``(N, L, P)`` bool.

    Raises:
        ShapeError: ``crops`` not 4-D with square crops, or ``mask`` not ``(N, S, S)``.
        DTypeError: ``crops`` not float32/float64 or ``mask`` not bool.
        ConfigError: bad ``patch_size`` / ``stride``.
    """
    check_shape(crops, "crops", ("N", "C", "S", "S"))
    check_float(("crops", crops))
    n, c, side, _ = crops.shape
    _check_geometry(side, patch_size, stride)
    if mask is None:
        mask = torch.ones(n, side, side, dtype=torch.bool, device=crops.device)
    check_shape(mask, "mask", (n, side, side))
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask must be a bool tensor, got {mask.dtype}; pass mask.bool() (True = valid pixel)")
    check_same_device(("crops", crops), ("mask", mask))
    return _unfold(crops, patch_size, stride), _unfold_mask(mask, c, patch_size, stride)


def _unfold(x: torch.Tensor, p: int, stride: int, positions: torch.Tensor | None = None) -> torch.Tensor:
    """``(N, C, S, S) -> (N, L, C p p)`` in ``F.unfold`` order, through strided views.

    The same values as ``F.unfold(x, p, stride=stride).transpose(1, 2)``; ``F.unfold`` (im2col)
    is over 10x slower on CPU for these small crops in torch 2.14, so the view is copied once.
    ``positions`` ``(L',)`` int64 row-major patch indices: only those patches are copied,
    ``(N, L', C p p)``.
    """
    n, c = x.shape[:2]
    v = x.unfold(2, p, stride).unfold(3, p, stride).permute(0, 2, 3, 1, 4, 5)  # (N, L1, L2, C, p, p)
    if positions is not None:
        v = v[:, positions // v.shape[2], positions % v.shape[2]]  # (N, L', C, p, p)
    return v.reshape(n, -1, c * p * p)


def _unfold_pixels(mask: torch.Tensor, p: int, stride: int, positions: torch.Tensor | None = None) -> torch.Tensor:
    """Pixel mask ``(N, S, S)`` to each patch's pixels ``(N, L, p p)``, row-major (a copy);
    only the patches ``positions`` (as :func:`_unfold`) when given."""
    n = mask.shape[0]
    v = mask.unfold(1, p, stride).unfold(2, p, stride)  # (N, L1, L2, p, p)
    if positions is not None:
        v = v[:, positions // v.shape[2], positions % v.shape[2]]
    return v.reshape(n, -1, p * p)


def _unfold_mask(mask: torch.Tensor, c: int, p: int, stride: int) -> torch.Tensor:
    """Pixel mask ``(N, S, S)`` to patch-entry mask ``(N, L, C p p)``; channels share the pixel."""
    v = _unfold_pixels(mask, p, stride)
    n, l = v.shape[:2]
    return v[:, :, None].expand(n, l, c, p * p).reshape(n, l, c * p * p)


class PatchExtractor(torch.nn.Module):
    """Module around :func:`extract_patches` (hyper-parameters stored, forward = one call)."""

    def __init__(self, patch_size: int = 6, stride: int = 1):
        super().__init__()
        if not isinstance(patch_size, int) or patch_size <= 0:
            raise ConfigError(f"patch_size must be a positive int, got {patch_size!r}")
        if not isinstance(stride, int) or stride <= 0:
            raise ConfigError(f"stride must be a positive int, got {stride!r}")
        self.patch_size = patch_size
        self.stride = stride

    def forward(self, crops: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        return extract_patches(crops, mask, self.patch_size, self.stride)

    def extra_repr(self) -> str:
        return f"patch_size={self.patch_size}, stride={self.stride}"
