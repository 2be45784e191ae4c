r"""RGB-D images to the paper's 8 channels: R, G, B, K (gray), D (depth), Nx, Ny, Nz.

Trottier, Giguere, Chaib-draa, "Sparse Dictionary Learning for Identifying Grasp Locations",
WACV 2017 describe every pixel by its colour, its gray level, its depth and its surface normal
(the channels of Lenz, Lee, Saxena, "Deep Learning for Detecting Robotic Grasps", RSS 2013).
Here:

* R, G, B in ``[0, 1]`` (uint8 divided by 255);
* K the luma of ITU-R BT.601, :math:`K = 0.299 R + 0.587 G + 0.114 B` (the weights of
  ``cv2.cvtColor(..., COLOR_RGB2GRAY)`` and PIL's ``convert("L")``);
* D the range in metres, as given;
* Nx, Ny, Nz the unit normal of :func:`dlsr_torch.channels.normals.depth_normals` (camera frame,
  pointing towards the camera).

The returned mask is True where the depth is valid **and** a normal exists there. Where it is
False, D and the normals are 0 (never NaN); R, G, B and K keep their values (colour does not depend
on depth). Downstream code must use the mask, never the zeros.

Symbols: ``B`` images, ``H``, ``W`` height and width.
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch.channels.camera import CameraIntrinsics
from dlsr_torch.channels.normals import _check_depth_values, _depth_normals, resolve_intrinsics
from dlsr_torch.errors import DTypeError, ShapeError, check_same_device

__all__ = ["rgbd_to_channels", "RGBDChannels", "CHANNEL_NAMES", "BT601"]

#: Channel order of the output (the paper's 8 channels).
CHANNEL_NAMES = ("R", "G", "B", "K", "D", "Nx", "Ny", "Nz")

#: ITU-R BT.601 luma weights for R, G, B.
BT601 = (0.299, 0.587, 0.114)


def _batched(x: torch.Tensor, name: str, dims: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() == dims - 1:
        return x[None]
    if x.dim() != dims:
        want = "(B, 3, H, W) or (3, H, W)" if dims == 4 else "(B, H, W) or (H, W)"
        raise ShapeError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    return x


def rgbd_to_channels(
    rgb: torch.Tensor,
    depth: torch.Tensor,
    mask: torch.Tensor | None,
    intrinsics: CameraIntrinsics | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The 8 channels R, G, B, K, D, Nx, Ny, Nz of RGB-D images, and where they are valid.

    Args:
        rgb: ``(B, 3, H, W)`` or ``(3, H, W)``, channels in R, G, B order; uint8 (divided by
            255) or float in ``[0, 1]``.
        depth: ``(B, H, W)`` or ``(H, W)`` float32/float64 range along the ray in metres
            (Cornell ``d.tiff``); values where ``mask`` is False are ignored (may be NaN).
        mask: ``(B, H, W)`` or ``(H, W)`` bool, True where ``depth`` is valid; None means
            "valid where depth is finite and positive".
        intrinsics: the camera; None for the Kinect v1 default scaled to ``H × W``.
        dtype: output dtype, float32 (default) or float64; all arithmetic is done in it.

    Returns:
        ``channels`` ``(B, 8, H, W)`` of ``dtype`` (always batched: ``B = 1`` for unbatched
        input) in the order of :data:`CHANNEL_NAMES`, and ``mask`` ``(B, H, W)`` bool: depth
        valid and normal valid. D and the normals are 0 where it is False.

    Raises:
        ShapeError: wrong number of dims, ``rgb`` without 3 channels, or ``rgb``, ``depth``,
            ``mask`` of different batch/image sizes (both shapes named).
        DTypeError: ``rgb`` neither uint8 nor float, ``depth`` not float32/float64, ``mask``
            not bool, ``dtype`` not float32/float64.
        DeviceError: inputs on different devices.
        ValueError: float ``rgb`` outside ``[0, 1]`` or NaN, NaN/inf/non-positive depth where
            ``mask`` is True, an image with no valid depth or no valid normal.
    """
    if dtype not in (torch.float32, torch.float64):
        raise DTypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    rgb = _batched(rgb, "rgb", 4)
    depth = _batched(depth, "depth", 3)
    if rgb.shape[1] != 3:
        raise ShapeError(f"rgb must have 3 channels (R, G, B) on axis 1, got shape {tuple(rgb.shape)}")
    if rgb.dtype != torch.uint8 and not rgb.is_floating_point():
        raise DTypeError(f"rgb must be uint8 or float in [0, 1], got {rgb.dtype}")
    if depth.dtype not in (torch.float32, torch.float64):
        raise DTypeError(f"depth must be float32 or float64 (metres), got {depth.dtype}; convert with depth.float()")
    if (rgb.shape[0],) + tuple(rgb.shape[2:]) != tuple(depth.shape):
        raise ShapeError(
            f"rgb {tuple(rgb.shape)} and depth {tuple(depth.shape)} disagree: expected depth of shape "
            f"{(rgb.shape[0],) + tuple(rgb.shape[2:])} (B, H, W of rgb)"
        )
    if mask is None:
        mask = torch.isfinite(depth) & (depth > 0)
    else:
        mask = _batched(mask, "mask", 3)
        if mask.dtype != torch.bool:
            raise DTypeError(f"mask must be bool (True where depth is valid), got {mask.dtype}; use mask.bool()")
        if mask.shape != depth.shape:
            raise ShapeError(f"mask {tuple(mask.shape)} and depth {tuple(depth.shape)} must have the same shape")
    check_same_device(("rgb", rgb), ("depth", depth), ("mask", mask))
    if rgb.is_floating_point():
        if bool(torch.isnan(rgb).any()):
            raise ValueError("rgb contains NaN")
        lo, hi = float(rgb.min()), float(rgb.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"float rgb must lie in [0, 1], got values in [{lo}, {hi}]; divide uint8 images by 255")
    _check_depth_values(depth, mask)
    empty = (~mask.flatten(1).any(dim=1)).nonzero().flatten().tolist()
    if empty:
        raise ValueError(f"image(s) {empty} of the batch have no valid depth (mask all False)")
    intrinsics = resolve_intrinsics(intrinsics, depth.shape[1], depth.shape[2])
    return _rgbd_to_channels(rgb, depth, mask, intrinsics, dtype)


def _rgbd_to_channels(
    rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, intrinsics: CameraIntrinsics, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel of :func:`rgbd_to_channels`, without checks (batched inputs)."""
    colour = rgb.to(dtype) / 255.0 if rgb.dtype == torch.uint8 else rgb.to(dtype)
    weights = torch.tensor(BT601, dtype=dtype, device=colour.device)
    gray = torch.einsum("bchw,c->bhw", colour, weights)
    depth = depth.to(dtype)
    normals, normal_mask = _depth_normals(depth, mask, intrinsics)
    valid = mask & normal_mask
    no_normal = (~valid.flatten(1).any(dim=1)).nonzero().flatten().tolist()
    if no_normal:
        raise ValueError(
            f"image(s) {no_normal} of the batch have valid depth but no valid normal "
            "(no valid pixel has valid neighbours along both axes, or every tangents' cross product underflows to 0 or "
            "overflows in this dtype): the depth is too sparse for surface normals (fill its holes, or use denser depth), or "
            "its values are corrupt or in another unit than metres (dlsr_torch.data.check_depth_normals names the file of "
            "a dataset's depth and which it is)"
        )
    d = torch.where(valid, depth, torch.zeros((), dtype=dtype, device=depth.device))
    channels = torch.cat([colour, gray[:, None], d[:, None], normals], dim=1)
    return channels, valid


class RGBDChannels(nn.Module):
    """:func:`rgbd_to_channels` as a module (stores the camera and the output dtype).

    Args:
        intrinsics: the camera; None for the Kinect v1 default scaled to each image's size.
        dtype: output dtype, float32 or float64.
    """

    def __init__(self, intrinsics: CameraIntrinsics | None = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        if dtype not in (torch.float32, torch.float64):
            raise DTypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.intrinsics = intrinsics
        self.dtype = dtype

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """See :func:`rgbd_to_channels`; returns ``(B, 8, H, W)`` channels and ``(B, H, W)`` mask."""
        return rgbd_to_channels(rgb, depth, mask, self.intrinsics, self.dtype)

    def extra_repr(self) -> str:
        return f"intrinsics={self.intrinsics}, dtype={self.dtype}"
