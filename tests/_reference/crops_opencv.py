"""Slow per-rectangle references for :func:`dlsr_torch.crops.crop_rectangles`.

* :func:`crop_rectangles_opencv`: one ``cv2.warpAffine`` per rectangle (INTER_LINEAR,
  BORDER_CONSTANT 0) with the same affine map, written from the module docstring of
  :mod:`dlsr_torch.crops.rectangles` independently of ``affine_grid``. OpenCV computes sample
  positions in fixed point and interpolates with weights tabulated on a 1/32-pixel grid
  (``INTER_BITS = 5``), so it is exact only up to 1/32 pixel of position: compare with a
  tolerance of ``(max |dI/dx| + max |dI/dy|) / 32``.
* :func:`crop_rectangles_exact`: a float64 numpy loop doing the bilinear interpolation by hand,
  exact up to rounding.
"""

from __future__ import annotations

import math

import numpy as np

MASK_TOLERANCE = 1e-3  # as in dlsr_torch.crops.rectangles


def affine_matrix(rect, size: int) -> np.ndarray:
    """The 2×3 map crop pixel ``(x=j, y=i)`` -> image point (``WARP_INVERSE_MAP`` direction).

    Image point ``c + ((j + 0.5)/S - 0.5) L u + ((i + 0.5)/S - 0.5) L v``, ``L = max(w, h)``.
    """
    x, y, theta, w, h = (float(t) for t in rect)
    big = max(w, h)
    u = np.array([math.cos(theta), math.sin(theta)])
    v = np.array([-math.sin(theta), math.cos(theta)])
    lin = np.stack([big / size * u, big / size * v], axis=1)  # columns: d/dj, d/di
    offset = np.array([x, y]) + (0.5 / size - 0.5) * big * (u + v)
    return np.concatenate([lin, offset[:, None]], axis=1)


def band(rect, size: int) -> np.ndarray:
    """``(S, S)`` True where the crop pixel centre lies inside the rectangle."""
    w, h = float(rect[3]), float(rect[4])
    big = max(w, h)
    a = (np.arange(size) + 0.5) / size - 0.5
    cols = np.abs(a * big) <= 0.5 * w
    rows = np.abs(a * big) <= 0.5 * h
    return rows[:, None] & cols[None, :]


def crop_rectangles_opencv(channels, mask, rects, batch_index=None, size: int = 24):
    """Per-rectangle ``cv2.warpAffine`` crops.

    Args:
        channels: ``(B, C, H, W)`` float32/float64 numpy array.
        mask: ``(B, H, W)`` bool numpy array.
        rects: ``(N, 5)`` centre form; batch_index ``(N,)`` or None.

    Returns:
        crops ``(N, C, S, S)`` and crop_mask ``(N, S, S)`` bool.
    """
    import cv2

    channels = np.asarray(channels)
    mask = np.asarray(mask)
    rects = np.asarray(rects, dtype=np.float64)
    n = rects.shape[0]
    bi = np.zeros(n, dtype=np.int64) if batch_index is None else np.asarray(batch_index)
    crops = np.zeros((n, channels.shape[1], size, size), dtype=channels.dtype)
    crop_mask = np.zeros((n, size, size), dtype=bool)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for r in range(n):
        m = affine_matrix(rects[r], size)
        img = np.ascontiguousarray(channels[bi[r]].transpose(1, 2, 0))  # (H, W, C)
        out = np.empty((size, size, img.shape[2]), dtype=img.dtype)
        for c0 in range(0, img.shape[2], 4):  # warpAffine takes at most 4 channels
            part = np.ascontiguousarray(img[:, :, c0 : c0 + 4])
            res = cv2.warpAffine(part, m, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            out[:, :, c0 : c0 + 4] = res.reshape(size, size, -1)
        mk = cv2.warpAffine(
            mask[bi[r]].astype(np.float64), m, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        inside = band(rects[r], size)
        crops[r] = out.transpose(2, 0, 1) * inside
        crop_mask[r] = (mk >= 1 - MASK_TOLERANCE) & inside
    return crops, crop_mask


def crop_rectangles_exact(channels, mask, rects, batch_index=None, size: int = 24):
    """Per-pixel float64 bilinear interpolation by hand (zeros outside the image)."""
    channels = np.asarray(channels, dtype=np.float64)
    mask = np.asarray(mask)
    rects = np.asarray(rects, dtype=np.float64)
    n = rects.shape[0]
    _, c, height, width = channels.shape
    bi = np.zeros(n, dtype=np.int64) if batch_index is None else np.asarray(batch_index)
    crops = np.zeros((n, c, size, size))
    crop_mask = np.zeros((n, size, size), dtype=bool)
    for r in range(n):
        m = affine_matrix(rects[r], size)
        inside = band(rects[r], size)
        for i in range(size):
            for j in range(size):
                px, py = m @ np.array([j, i, 1.0])
                x0, y0 = math.floor(px), math.floor(py)
                fx, fy = px - x0, py - y0
                val = np.zeros(c)
                mval = 0.0
                for yy, wy in ((y0, 1 - fy), (y0 + 1, fy)):
                    for xx, wx in ((x0, 1 - fx), (x0 + 1, fx)):
                        wgt = wx * wy
                        if 0 <= xx < width and 0 <= yy < height:
                            val += wgt * channels[bi[r], :, yy, xx]
                            mval += wgt * float(mask[bi[r], yy, xx])
                crops[r, :, i, j] = val * inside[i, j]
                crop_mask[r, i, j] = mval >= 1 - MASK_TOLERANCE and inside[i, j]
    return crops, crop_mask
