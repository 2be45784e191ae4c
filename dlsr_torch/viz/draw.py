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

__all__ = ["PLATE_COLOUR", "OPENING_COLOUR", "NEGATIVE_COLOURS", "MISSING_DEPTH_COLOUR", "draw_grasps", "draw_labelled", "draw_legend",
           "label_boxes", "depth_picture", "save_png", "encode_png"]

PLATE_COLOUR = (220, 30, 30)  # RGB: the plates, red
OPENING_COLOUR = (30, 90, 230)  # RGB: the opening, blue
NEGATIVE_COLOURS = ((160, 160, 160), (90, 90, 90))  # RGB: plates and opening of a non-grasp, grays
MISSING_DEPTH_COLOUR = (255, 0, 255)  # RGB: magenta, a colour no depth gray takes


def to_uint8(arr: np.ndarray, name: str = "picture") -> np.ndarray:
    """Pixel values as uint8: uint8 as it is, floats read as [0, 1] (scaled by 255, rounded and
    clipped, so a resize's overshoot past 1.0 is clipped rather than turning the scale), other
    integers and bools as 0..255 values (clipped)."""
    if arr.size == 0:
        raise ShapeError(f"{name} is empty, shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} has non-finite values")
        return np.clip(np.round(arr.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
        return np.clip(arr.astype(np.int64) * (255 if arr.dtype == np.bool_ else 1), 0, 255).astype(np.uint8)
    raise ShapeError(f"{name} must be uint8 or float in [0, 1], got dtype {arr.dtype}")


def _as_hwc_uint8(rgb: torch.Tensor | np.ndarray) -> np.ndarray:
    arr = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if arr.ndim != 3:
        raise ShapeError(f"rgb must be (3, H, W) or (H, W, 3), got shape {arr.shape}")
    if arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = arr.transpose(1, 2, 0)
    if arr.shape[-1] != 3:
        raise ShapeError(f"rgb must be (3, H, W) or (H, W, 3), got shape {arr.shape}")
    return np.ascontiguousarray(to_uint8(arr, "rgb"))


_MAX_COORD = 1 << 20  # corners farther than this from the image are a broken rectangle, not one to draw

_FONT, _FONT_SCALE, _LABEL_COLOUR = cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0)


def label_boxes(anchors: np.ndarray, sizes: np.ndarray, height: int, width: int) -> np.ndarray:
    """Where to write text labels so that none covers another: ``(N, 2)`` int top-left corners.

    Label ``i`` of ``sizes[i] = (w, h)`` pixels goes at its anchor ``anchors[i] = (x, y)`` (the
    label's top-left), kept inside the ``height x width`` image, and is moved down (then up) by
    its height until its box meets no label placed before it. Rectangles of one detection often
    share a centre and a corner: their labels were written over each other.
    """
    placed: list[tuple[int, int, int, int]] = []
    out = np.zeros((len(anchors), 2), dtype=np.int64)
    for i, ((x, y), (w, h)) in enumerate(zip(np.asarray(anchors, dtype=np.int64), np.asarray(sizes, dtype=np.int64))):
        x = int(min(max(x, 0), max(width - w, 0)))
        y0 = int(min(max(y, 0), max(height - h, 0)))
        step = int(h) + 2
        tries = [y0 + k * step for k in range(height // step + 1)] + [y0 - k * step for k in range(1, height // step + 1)]
        for y in tries:
            if y < 0 or y + h > height:
                continue
            if all(x + w <= a or a + c <= x or y + h <= b or b + d <= y for a, b, c, d in placed):
                break
        else:
            y = y0  # no free place in the column: keep the anchor
        placed.append((x, y, int(w), int(h)))
        out[i] = (x, y)
    return out


def draw_legend(img: np.ndarray, lines: Sequence[str], *, corner: tuple[int, int] = (4, 4)) -> np.ndarray:
    """Write ``lines`` on a dark box at ``corner`` (top-left, pixels) of ``img`` ``(H, W, 3)`` uint8, in place."""
    if not lines:
        return img
    sizes = [cv2.getTextSize(str(t), _FONT, _FONT_SCALE, 1) for t in lines]
    line_h = max(sz[1] + base for sz, base in sizes) + 3
    box_w = max(sz[0] for sz, _ in sizes) + 8
    x0, y0 = corner
    x1, y1 = min(x0 + box_w, img.shape[1] - 1), min(y0 + line_h * len(lines) + 4, img.shape[0] - 1)
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), -1)
    for k, text in enumerate(lines):
        cv2.putText(img, str(text), (x0 + 4, y0 + (k + 1) * line_h), _FONT, _FONT_SCALE, _LABEL_COLOUR, 1, cv2.LINE_AA)
    return img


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
        labels: optional text per rectangle (e.g. its rank; numbers are written with ``str``),
            written by ``p0``, moved along so that no label covers another (:func:`label_boxes`;
            the last rectangle's, drawn on top, keeps its place).

    Returns:
        ``(H, W, 3)`` uint8 RGB picture.
    """
    check_shape(corners, "corners", (None, 4, 2))
    if labels is not None and len(labels) != corners.shape[0]:
        raise ShapeError(f"labels has {len(labels)} entries but corners has {corners.shape[0]} rectangles")
    img = _as_hwc_uint8(rgb).copy()
    pts = corners.detach().cpu().double().numpy()
    anchors = []
    for i, quad in enumerate(pts):
        if not np.isfinite(quad).all():
            raise ValueError(f"corners[{i}] has non-finite values: {quad.tolist()}")
        if np.abs(quad).max() > _MAX_COORD:
            raise ValueError(f"corners[{i}] lie more than {_MAX_COORD} px from the image: {quad.tolist()}")
        q = np.round(quad).astype(np.int32)
        for a, b, colour in ((0, 1, plate_colour), (2, 3, plate_colour), (1, 2, opening_colour), (3, 0, opening_colour)):
            cv2.line(img, tuple(map(int, q[a])), tuple(map(int, q[b])), tuple(int(c) for c in colour), thickness, cv2.LINE_AA)
        anchors.append(q[0])
    if labels is not None and len(labels):
        sizes = [cv2.getTextSize(str(t), _FONT, _FONT_SCALE, 1) for t in labels]
        wh = np.array([(w, h + base) for (w, h), base in sizes])  # each label's box, its baseline's descent included
        # placed from the last rectangle (drawn on top) to the first: the last keeps its anchor
        order = list(range(len(labels)))[::-1]
        tops = label_boxes(np.array(anchors)[order], wh[order], img.shape[0], img.shape[1])
        for (x, y), i in zip(tops, order):
            # putText's origin is the baseline's left end
            cv2.putText(img, str(labels[i]), (int(x), int(y) + sizes[i][0][1]), _FONT, _FONT_SCALE, _LABEL_COLOUR, 1, cv2.LINE_AA)
    return img


def draw_labelled(rgb: torch.Tensor | np.ndarray, positives: torch.Tensor, negatives: torch.Tensor | None = None) -> np.ndarray:
    """An image with its labelled rectangles: negatives thin in grays under the positives in the
    plate / opening colours (the picture of ``dlsr-grasp draw --which both``).

    Args:
        rgb: ``(3, H, W)`` or ``(H, W, 3)``.
        positives: ``(Np, 4, 2)`` corners; negatives: ``(Nn, 4, 2)`` corners or None.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    picture = _as_hwc_uint8(rgb)
    if negatives is not None and negatives.shape[0]:
        picture = draw_grasps(picture, negatives, plate_colour=NEGATIVE_COLOURS[0], opening_colour=NEGATIVE_COLOURS[1], thickness=1)
    return draw_grasps(picture, positives)


def depth_picture(depth: torch.Tensor | np.ndarray, depth_mask: torch.Tensor | np.ndarray | None = None) -> np.ndarray:
    """A depth map as a gray picture (near = bright), missing pixels in :data:`MISSING_DEPTH_COLOUR`.

    The gray scale spans the 1st to 99th percentile of the valid depths, so a few outliers do not
    flatten the table and the objects into one gray.

    Args:
        depth: ``(H, W)`` metres.
        depth_mask: ``(H, W)`` bool, True where ``depth`` is valid (None: finite and > 0).

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    d = depth.detach().cpu().double().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ShapeError(f"depth must be (H, W), got shape {d.shape}")
    if depth_mask is None:
        valid = np.isfinite(d) & (d > 0)
    else:
        valid = depth_mask.detach().cpu().numpy() if isinstance(depth_mask, torch.Tensor) else np.asarray(depth_mask)
        if valid.shape != d.shape:
            raise ShapeError(f"depth_mask must have the shape of depth {d.shape}, got {valid.shape}")
        valid = valid.astype(bool) & np.isfinite(d)
    out = np.empty((*d.shape, 3), dtype=np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        gray = 1.0 - np.clip((np.where(valid, d, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
        out[:] = np.round(255 * gray)[..., None].astype(np.uint8)
    out[~valid] = MISSING_DEPTH_COLOUR
    return out

def save_png(path: str | os.PathLike, picture: np.ndarray) -> Path:
    """Write a picture to ``path`` as PNG; the folder is created.

    Args:
        path: must end in ``.png``.
        picture: ``(H, W, 3)`` RGB or ``(H, W)`` gray, uint8 or float in [0, 1] (what
            :func:`dlsr_torch.viz.tile_grid` gives), read as :func:`to_uint8` does.

    Raises:
        DataFormatError: naming the path, when it does not end in ``.png`` or cannot be written.
        ShapeError: a picture of another shape or dtype.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise DataFormatError(f"save_png writes PNG files; the name must end in .png, not {path.suffix or 'nothing'!r}", path)
    arr = np.asarray(picture)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ShapeError(f"picture must be (H, W, 3) RGB or (H, W) gray, got shape {arr.shape}")
    from dlsr_torch.data.images import _imwrite

    arr = np.ascontiguousarray(to_uint8(arr))
    path.parent.mkdir(parents=True, exist_ok=True)
    _imwrite(path, cv2.cvtColor(arr, cv2.COLOR_RGB2BGR), "PNG")
    return path


def encode_png(picture: np.ndarray) -> bytes:
    """The PNG bytes of an ``(H, W, 3)`` uint8 RGB picture (e.g. for ``IPython.display.Image``)."""
    arr = np.asarray(picture)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ShapeError(f"picture must be (H, W, 3) uint8 RGB, got shape {arr.shape} and dtype {arr.dtype}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - cv2 encodes any uint8 RGB array
        raise ValueError("OpenCV could not encode the picture as PNG")
    return buf.tobytes()
