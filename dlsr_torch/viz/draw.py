"""Draw grasp rectangles on an RGB image.

A rectangle's two gripper plates are the edges ``p0 -> p1`` and ``p2 -> p3`` and its opening
the edges ``p1 -> p2`` and ``p3 -> p0`` (see :mod:`dlsr_torch.geometry.formats`); they are
drawn in two colours so a picture shows which way the gripper closes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from dlsr_torch.errors import DataFormatError, ShapeError, check_shape

__all__ = ["PLATE_COLOUR", "OPENING_COLOUR", "draw_grasps", "save_png"]

PLATE_COLOUR = (220, 30, 30)  # RGB: the plates, red
OPENING_COLOUR = (30, 90, 230)  # RGB: the opening, blue


def _as_hwc_uint8(rgb: torch.Tensor | np.ndarray) -> np.ndarray:
    arr = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if arr.ndim != 3:
        raise ShapeError(f"rgb must be (3, H, W) or (H, W, 3), got shape {arr.shape}")
    if arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = arr.transpose(1, 2, 0)
    if arr.shape[-1] != 3:
        raise ShapeError(f"rgb must be (3, H, W) or (H, W, 3), got shape {arr.shape}")
    if arr.dtype != np.uint8:
        arr = np.clip(arr * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr)


def draw_grasps(
    rgb: torch.Tensor | np.ndarray,
    corners: torch.Tensor,
    *,
    plate_colour: Sequence[int] = PLATE_COLOUR,
    opening_colour: Sequence[int] = OPENING_COLOUR,
    thickness: int = 2,
    labels: Sequence[str] | None = None,
) -> np.ndarray:
    """Draw rectangles on a copy of ``rgb``.

    Args:
        rgb: ``(3, H, W)`` or ``(H, W, 3)`` image, uint8 or float in [0, 1].
        corners: ``(N, 4, 2)`` rectangle corners in pixels.
        plate_colour, opening_colour: RGB colours of the plate and opening edges.
        thickness: line width in pixels.
        labels: optional text per rectangle (e.g. its score), written at ``p0``.

    Returns:
        ``(H, W, 3)`` uint8 RGB picture.
    """
    check_shape(corners, "corners", (None, 4, 2))
    if labels is not None and len(labels) != corners.shape[0]:
        raise ShapeError(f"labels has {len(labels)} entries but corners has {corners.shape[0]} rectangles")
    img = _as_hwc_uint8(rgb).copy()
    pts = corners.detach().cpu().double().numpy()
    for i, quad in enumerate(pts):
        if not np.isfinite(quad).all():
            raise ValueError(f"corners[{i}] has non-finite values: {quad.tolist()}")
        q = np.round(quad).astype(np.int32)
        for a, b, colour in ((0, 1, plate_colour), (2, 3, plate_colour), (1, 2, opening_colour), (3, 0, opening_colour)):
            cv2.line(img, tuple(map(int, q[a])), tuple(map(int, q[b])), tuple(int(c) for c in colour), thickness, cv2.LINE_AA)
        if labels is not None:
            cv2.putText(img, labels[i], tuple(map(int, q[0])), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
    return img


def save_png(path: str | os.PathLike, picture: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` uint8 RGB picture to ``path`` as PNG; the folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(picture), cv2.COLOR_RGB2BGR)):
        raise DataFormatError("could not write the PNG (is the folder writable, does the name end in .png?)", path)
    return path
