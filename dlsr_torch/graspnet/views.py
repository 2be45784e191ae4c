r"""The square, downsampled part of an RGB-D image the grasp network sees.

A view is a ``V0 x V0`` pixel window (320 by default) centred on the centre of the image's
search region (:func:`dlsr_torch.detection.region.search_region`: depth-based foreground above
the table, found without labels), clipped to the image, resampled by ``scale`` (0.5: a
``160 x 160`` view). Channels are the 8 of :func:`dlsr_torch.channels.rgbd_to_channels`;
the mask travels with them (area-averaged; a view pixel is valid when all its source pixels are).

Coordinates: pixel ``(i, j)`` has its centre at ``(x, y) = (j, i)``, in the image as in the view.
Area resampling makes view pixel ``j`` the mean of image pixels ``origin + j / scale`` up to
``origin + (j + 1) / scale``, so its centre is image ``origin + (j + 0.5) / scale - 0.5``: a
point ``p`` of the image is ``(p - origin + 0.5) * scale - 0.5`` in the view
(:func:`image_to_view`, :func:`view_to_image`).

Symbols: C = 8 channels, V view side.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dlsr_torch.errors import ConfigError

__all__ = ["ImageView", "image_view", "image_to_view", "view_to_image"]


def image_to_view(rects: torch.Tensor, origin: tuple[float, float], scale: float) -> torch.Tensor:
    """Centre-form rectangles ``(M, 5)`` from image to view coordinates (a view of ``origin``
    ``(x0, y0)`` and ``scale``, resampled by area: pixel centres map to pixel centres)."""
    out = rects.clone()
    out[:, 0] = (rects[:, 0] - origin[0] + 0.5) * scale - 0.5
    out[:, 1] = (rects[:, 1] - origin[1] + 0.5) * scale - 0.5
    out[:, 3:] = rects[:, 3:] * scale
    return out


def view_to_image(rects: torch.Tensor, origin: tuple[float, float], scale: float) -> torch.Tensor:
    """Centre-form rectangles ``(M, 5)`` from view to image coordinates: the inverse of
    :func:`image_to_view`."""
    out = rects.clone()
    out[:, 0] = (rects[:, 0] + 0.5) / scale - 0.5 + origin[0]
    out[:, 1] = (rects[:, 1] + 0.5) / scale - 0.5 + origin[1]
    out[:, 3:] = rects[:, 3:] / scale
    return out


@dataclass
class ImageView:
    """One image's view.

    Attributes:
        channels: ``(C, V, V)`` float32. mask: ``(V, V)`` bool validity.
        origin: ``(x0, y0)`` image pixel of the view's top-left corner.
        scale: view pixels per image pixel.
    """

    channels: torch.Tensor
    mask: torch.Tensor
    origin: tuple[int, int]
    scale: float

    def to_view(self, rects: torch.Tensor) -> torch.Tensor:
        """Centre-form rectangles ``(M, 5)`` from image to view coordinates (:func:`image_to_view`)."""
        return image_to_view(rects, self.origin, self.scale)

    def to_image(self, rects: torch.Tensor) -> torch.Tensor:
        """Centre-form rectangles ``(M, 5)`` from view to image coordinates (:func:`view_to_image`)."""
        return view_to_image(rects, self.origin, self.scale)


def image_view(rgb: torch.Tensor, depth: torch.Tensor, depth_mask: torch.Tensor, *, size: int = 320, scale: float = 0.5,
               intrinsics=None, image_id: str | None = None) -> ImageView:
    """The view of one RGB-D image.

    Args:
        rgb: ``(3, H, W)``; depth: ``(H, W)`` metres; depth_mask: ``(H, W)`` bool.
        size: V0, the window side in image pixels (at most the image's smaller side).
        scale: resampling factor, with ``size * scale`` an integer.
        intrinsics: camera for the normals and the region (None: Kinect v1 default).
        image_id: named in errors and warnings.

    Raises:
        ConfigError: a window larger than the image or a non-integer view side.
    """
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.detection.region import search_region

    h, w = depth.shape
    side = size * scale
    if size > min(h, w) or size < 1 or abs(side - round(side)) > 1e-9 or side < 1:
        raise ConfigError(f"view size {size} must fit the {h}x{w} image and size * scale ({side}) must be a positive integer")
    region = search_region(depth, depth_mask, rgb=rgb, intrinsics=intrinsics, image_id=image_id)
    x0, y0, x1, y1 = region.box
    cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
    ox = int(min(max(cx - size // 2, 0), w - size))
    oy = int(min(max(cy - size // 2, 0), h - size))
    channels, mask = rgbd_to_channels(rgb, depth, depth_mask, intrinsics=intrinsics)
    channels = channels[:, :, oy : oy + size, ox : ox + size]
    mask = mask[:, oy : oy + size, ox : ox + size]
    v = int(round(side))
    m = mask[:, None].float()
    # area resampling of the valid pixels only: a view pixel is valid when all sources are
    num = F.interpolate(channels * m, size=(v, v), mode="area")
    den = F.interpolate(m, size=(v, v), mode="area")
    view = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return ImageView(view[0].float(), (den[0, 0] >= 1 - 1e-6), (ox, oy), float(scale))
