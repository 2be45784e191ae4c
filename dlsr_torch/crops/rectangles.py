r"""Grasp rectangles cut out of channel images, turned upright and resized to ``S × S``.

Trottier, Giguere, Chaib-draa (WACV 2017), following Lenz, Lee, Saxena (RSS 2013), describe a
grasp by the image content of its rectangle: rotated so that the rectangle is axis-aligned,
scaled to 24×24 keeping its aspect ratio, the short side padded (and masked out).

The map (rectangles in the centre form of :mod:`dlsr_torch.geometry.formats`: ``(x, y, theta, w,
h)``, ``u = (cos theta, sin theta)`` the plate edge of length ``w``, ``v = (-sin theta, cos
theta)`` the opening of length ``h``): with ``L = max(w, h)``, the centre of crop pixel
``(i, j)`` (row ``i``, column ``j``) samples the image point

.. math::

    c + \Big(\frac{j + 0.5}{S} - \frac12\Big) L\,u + \Big(\frac{i + 0.5}{S} - \frac12\Big) L\,v

in pixel coordinates (``x`` the column, ``y`` the row, integer coordinates at pixel centres). So
crop columns run along the plate edge and crop rows along the opening; the longer side fills the
crop, the shorter one is centred in it. Values are bilinear interpolations of the four pixels
around the point, with zeros outside the image (``grid_sample(..., align_corners=False,
padding_mode="zeros")``, the same as ``cv2.warpAffine(..., INTER_LINEAR, BORDER_CONSTANT, 0)``).

``crop_mask`` is True where the crop pixel is valid:

* its centre lies inside the rectangle (``|a| L <= w / 2`` and ``|b| L <= h / 2`` for the two
  coefficients above); the padding band outside it is False and its values are set to 0;
* and every image pixel with a non-zero bilinear weight is inside the image and valid in
  ``mask``, i.e. the bilinear interpolation of the mask is ``>= 1 - MASK_TOLERANCE`` (1e-3:
  the tolerance absorbs float32 rounding of the sample points, ~1e-5 px, so a point on a pixel
  centre next to a hole is valid in float32 and float64 alike).

Values at crop pixels that are invalid for the second reason are the bilinear samples (with zero
outside the image); use ``crop_mask``.

Symbols: ``B`` images, ``C`` channels, ``H``, ``W`` image size, ``N`` rectangles, ``S`` crop side.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch.errors import DTypeError, ShapeError, check_float, check_same_device, check_shape

__all__ = ["crop_rectangles", "RectangleCrops", "rectangle_band", "MASK_TOLERANCE"]

#: A crop pixel is valid when the bilinear interpolation of the source mask is >= 1 - this,
#: i.e. when invalid or outside pixels hold at most this much of its bilinear weight. Not 1e-6:
#: a point on a pixel centre (every sample of a 0 or 90 degree map with a whole-pixel lattice)
#: lands ~1e-5 px off it in float32 normalised coordinates, which gives a missing neighbour a
#: weight of ~1e-5 and flipped the point's validity with the rounding; 1e-3 keeps the rule clear
#: of that noise, and a sample it admits takes at most 0.1 % of its value from an invalid pixel
#: (whose depth and normal rgbd_to_channels sets to 0).
MASK_TOLERANCE = 1e-3


def rectangle_band(rects: torch.Tensor, size: int) -> torch.Tensor:
    """Which crop pixels of each rectangle lie inside it (not in the padding band), ``(N, S, S)``.

    Computed in float64 whatever the dtype of ``rects`` so that every implementation of the map
    agrees on pixel centres that fall exactly on the rectangle's edge (they are inside).

    Args:
        rects: ``(N, 5)`` centre form ``(x, y, theta, w, h)``.
        size: ``S``.
    """
    r = rects.to(torch.float64)
    w, h = r[:, 3], r[:, 4]
    big = torch.maximum(w, h)
    a = (torch.arange(size, dtype=torch.float64, device=rects.device) + 0.5) / size - 0.5  # (S,)
    cols = (a[None, :] * big[:, None]).abs() <= 0.5 * w[:, None]  # (N, S) along u
    rows = (a[None, :] * big[:, None]).abs() <= 0.5 * h[:, None]  # (N, S) along v
    return rows[:, :, None] & cols[:, None, :]


def _theta(rects: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The ``(N, 2, 3)`` ``affine_grid`` matrices of the map in the module docstring.

    ``affine_grid(align_corners=False)`` gives crop pixel ``j`` the normalised coordinate
    ``2 ((j + 0.5) / S - 0.5)`` and ``grid_sample`` reads normalised ``g`` at pixel
    ``((g + 1) W - 1) / 2``; solving for the image point of the module docstring gives
    ``g_x = (L u_x / W) s + (L v_x / W) t + (2 c_x + 1) / W - 1`` (``s``, ``t`` the crop's
    normalised column and row), likewise for ``y`` with ``H``.
    """
    cx, cy, ang, w, h = rects.unbind(dim=1)
    big = torch.maximum(w, h)
    cos, sin = torch.cos(ang), torch.sin(ang)
    row_x = torch.stack([big * cos / width, -big * sin / width, (2 * cx + 1) / width - 1], dim=1)
    row_y = torch.stack([big * sin / height, big * cos / height, (2 * cy + 1) / height - 1], dim=1)
    return torch.stack([row_x, row_y], dim=1)


def _crop_chunk(
    channels: torch.Tensor, mask_f: torch.Tensor, rects: torch.Tensor, batch_index: torch.Tensor, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops of one chunk of rectangles **sorted by image**, all in one ``grid_sample`` call.

    ``grid_sample`` samples input ``n`` at grid ``n``. Rather than copying one image per
    rectangle, the grids of each image's rectangles are laid side by side in that image's grid
    row: slot ``(b, k)`` holds the ``k``-th rectangle of image ``b`` and unused slots sample far
    outside the image (zeros, and masked). ``channels`` ``(B', C, H, W)`` is the view of the
    images this chunk touches; the caller keeps ``B' * max_count`` slots within its budget.
    """
    n = rects.shape[0]
    b_count, c, height, width = channels.shape
    grid = F.affine_grid(_theta(rects, height, width), [n, 1, size, size], align_corners=False)  # (n, S, S, 2)
    counts = torch.bincount(batch_index, minlength=b_count)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(n, device=rects.device) - starts[batch_index]
    k_max = int(counts.max())
    # -4 in normalised coordinates is 1.5 image sizes outside: every bilinear weight hits padding
    slots = torch.full((b_count, k_max, size, size, 2), -4.0, dtype=grid.dtype, device=grid.device)
    slots[batch_index, slot] = grid
    slots = slots.permute(0, 2, 1, 3, 4).reshape(b_count, size, k_max * size, 2)
    sampled = F.grid_sample(channels, slots, mode="bilinear", padding_mode="zeros", align_corners=False)
    sampled_m = F.grid_sample(mask_f, slots, mode="bilinear", padding_mode="zeros", align_corners=False)
    # (B', C, S, k_max * S) -> (B', k_max, C, S, S), then back to the chunk's rectangles
    sampled = sampled.reshape(b_count, c, size, k_max, size).permute(0, 3, 1, 2, 4)
    sampled_m = sampled_m.reshape(b_count, size, k_max, size).permute(0, 2, 1, 3)
    return sampled[batch_index, slot], sampled_m[batch_index, slot] >= 1 - MASK_TOLERANCE


def _plan_chunks(counts: list[int], chunk_size: int) -> list[tuple[int, int, int, int]]:
    """Split rectangles sorted by image into chunks ``(first, last + 1, b_lo, b_hi + 1)``.

    A chunk spans consecutive images ``b_lo..b_hi`` and costs ``(b_hi - b_lo + 1) * max count``
    grid slots (see :func:`_crop_chunk`); chunks are grown greedily while that stays within
    ``chunk_size``, and an image with more rectangles than ``chunk_size`` is split on its own.
    This loop runs over images (integers only), never over rectangles' data.
    """
    plan: list[tuple[int, int, int, int]] = []
    pos = 0
    lo = None  # current chunk: images lo..b_last, first rectangle `first`, largest count `k`
    first = k = b_last = 0
    for b, cnt in enumerate(counts):
        if cnt == 0:
            continue
        if lo is not None and ((b - lo + 1) * max(k, cnt) > chunk_size):
            plan.append((first, pos, lo, b_last + 1))
            lo = None
        if cnt > chunk_size:
            for s in range(pos, pos + cnt, chunk_size):
                plan.append((s, min(s + chunk_size, pos + cnt), b, b + 1))
        else:
            if lo is None:
                lo, first, k = b, pos, 0
            k = max(k, cnt)
            b_last = b
        pos += cnt
    if lo is not None:
        plan.append((first, pos, lo, b_last + 1))
    return plan


def crop_rectangles(
    channels: torch.Tensor,
    mask: torch.Tensor,
    rects: torch.Tensor,
    batch_index: torch.Tensor | None = None,
    size: int = 24,
    chunk_size: int = 4096,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Upright, aspect-preserving ``S × S`` crops of grasp rectangles (see module docstring).

    Args:
        channels: ``(B, C, H, W)`` float32/float64 images (e.g. the 8 channels of
            :func:`dlsr_torch.channels.rgbd_to_channels`).
        mask: ``(B, H, W)`` bool, True where the pixel is valid (depth present).
        rects: ``(N, 5)`` float rectangles in centre form ``(x, y, theta, w, h)``
            (:mod:`dlsr_torch.geometry.formats`); converted to ``channels``' dtype.
        batch_index: ``(N,)`` integer, the image of each rectangle; may be None when ``B == 1``.
        size: the crop side ``S`` (24 in the paper).
        chunk_size: grid slots per ``grid_sample`` call (a slot holds one rectangle; images with
            fewer rectangles than others in a chunk leave slots empty): the sampling grids and
            samples of one call hold at most ``chunk_size * S^2`` points.

    Returns:
        ``crops`` ``(N, C, S, S)`` of ``channels``' dtype, 0 in the padding band, and
        ``crop_mask`` ``(N, S, S)`` bool.

    Raises:
        ShapeError: wrong shapes (names both tensors' shapes where they must agree).
        DTypeError: ``channels`` not float32/float64, ``mask`` not bool, ``rects`` not float,
            ``batch_index`` not integer.
        DeviceError: inputs on different devices.
        ValueError: NaN/inf in ``channels`` (even where ``mask`` is False), rectangles with
            NaN/inf entries or zero/negative ``w`` or ``h`` (indices
            named), ``batch_index`` missing while ``B > 1`` or out of ``[0, B)`` (indices named),
            ``size`` or ``chunk_size`` not positive.
    """
    check_shape(channels, "channels", ("B", "C", "H", "W"))
    dtype = check_float(("channels", channels))
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise DTypeError(f"mask must be a bool tensor (True where valid), got {getattr(mask, 'dtype', type(mask).__name__)}")
    b_count, _, height, width = channels.shape
    if tuple(mask.shape) != (b_count, height, width):
        raise ShapeError(
            f"mask must have shape (B, H, W) = {(b_count, height, width)} to match channels "
            f"{tuple(channels.shape)}, got {tuple(mask.shape)}"
        )
    check_shape(rects, "rects", (None, 5))
    if not rects.is_floating_point():
        raise DTypeError(f"rects must be a float tensor (x, y, theta, w, h), got {rects.dtype}")
    n = rects.shape[0]
    if batch_index is None:
        if b_count != 1:
            raise ValueError(f"batch_index is required when channels hold B={b_count} > 1 images")
        batch_index = torch.zeros(n, dtype=torch.long, device=rects.device)
    else:
        check_shape(batch_index, "batch_index", (n,))
        if batch_index.dtype.is_floating_point or batch_index.dtype == torch.bool or batch_index.is_complex():
            raise DTypeError(f"batch_index must be an integer tensor, got {batch_index.dtype}")
        batch_index = batch_index.long()
    check_same_device(("channels", channels), ("mask", mask), ("rects", rects), ("batch_index", batch_index))
    if int(size) != size or size < 1:
        raise ValueError(f"size must be a positive integer, got {size}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size}")
    if not bool(torch.isfinite(channels).all()):
        raise ValueError(
            "channels contain NaN/inf; bilinear sampling would spread them into the crops. "
            "Zero invalid pixels and mark them False in mask (rgbd_to_channels does this)"
        )
    bad = ~torch.isfinite(rects).all(dim=1) | ~(rects[:, 3] > 0) | ~(rects[:, 4] > 0)
    if bool(bad.any()):
        idx = bad.nonzero().flatten().tolist()
        raise ValueError(
            f"{len(idx)} rectangle(s) have NaN/inf entries or zero area (w or h <= 0): indices {idx[:20]}"
            + (" ..." if len(idx) > 20 else "")
            + "; drop them before cropping"
        )
    out_of_range = (batch_index < 0) | (batch_index >= b_count)
    if bool(out_of_range.any()):
        idx = out_of_range.nonzero().flatten().tolist()
        raise ValueError(
            f"batch_index must lie in [0, {b_count}) for channels of {b_count} image(s); "
            f"rectangle(s) {idx[:20]} have {batch_index[idx[:20]].tolist()}"
        )
    return _crop_rectangles(channels, mask, rects.to(dtype), batch_index, int(size), int(chunk_size))


def _crop_rectangles(
    channels: torch.Tensor, mask: torch.Tensor, rects: torch.Tensor, batch_index: torch.Tensor, size: int, chunk_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel of :func:`crop_rectangles`, without checks."""
    n = rects.shape[0]
    c = channels.shape[1]
    crops = torch.empty((n, c, size, size), dtype=channels.dtype, device=channels.device)
    valid = torch.empty((n, size, size), dtype=torch.bool, device=channels.device)
    if n == 0:
        return crops, valid
    mask_f = mask[:, None].to(channels.dtype)
    order = torch.argsort(batch_index, stable=True)
    sorted_rects, sorted_b = rects[order], batch_index[order]
    counts = torch.bincount(batch_index, minlength=channels.shape[0]).tolist()
    for first, last, b_lo, b_hi in _plan_chunks(counts, chunk_size):
        idx = order[first:last]
        crops[idx], valid[idx] = _crop_chunk(
            channels[b_lo:b_hi], mask_f[b_lo:b_hi], sorted_rects[first:last], sorted_b[first:last] - b_lo, size
        )
    band = rectangle_band(rects, size)
    crops.mul_(band[:, None].to(crops.dtype))
    valid &= band
    return crops, valid


class RectangleCrops(nn.Module):
    """:func:`crop_rectangles` as a module (stores the crop side and the chunk size).

    Args:
        size: crop side ``S`` (24 in the paper).
        chunk_size: rectangles per ``grid_sample`` call.
    """

    def __init__(self, size: int = 24, chunk_size: int = 4096):
        super().__init__()
        if int(size) != size or size < 1:
            raise ValueError(f"size must be a positive integer, got {size}")
        if int(chunk_size) != chunk_size or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size}")
        self.size = int(size)
        self.chunk_size = int(chunk_size)

    def forward(
        self, channels: torch.Tensor, mask: torch.Tensor, rects: torch.Tensor, batch_index: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """See :func:`crop_rectangles`: ``(B, C, H, W)``, ``(B, H, W)``, ``(N, 5)``, ``(N,)`` ->
        ``(N, C, S, S)`` crops and ``(N, S, S)`` mask."""
        return crop_rectangles(channels, mask, rects, batch_index, self.size, self.chunk_size)

    def extra_repr(self) -> str:
        return f"size={self.size}, chunk_size={self.chunk_size}"
