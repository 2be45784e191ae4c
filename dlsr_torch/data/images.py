"""Read and write the RGB and depth images of a Cornell-layout dataset.

* ``pcdXXXXr.png``: 8-bit colour, read with OpenCV and turned from BGR to RGB, ``(3, H, W)`` uint8.
* ``pcdXXXXd.tiff``: single-channel depth in **metres** (float32, as written by popular
  open-source grasp code from the point cloud). Pixels whose value is 0, negative, NaN or inf
  are missing: the mask says False there and the depth is 0. 16-bit integer depth images are
  read as millimetres (the Kinect's raw unit) and divided by 1000.

Missing depth is always a mask, never a silent value (the project's rule).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch

from dlsr_torch.errors import DataFormatError, DTypeError, ShapeError

__all__ = ["read_rgb", "read_depth_tiff", "write_rgb", "write_depth_tiff", "depth_from_array", "check_depth_normals"]


def _imread(path: Path, flags: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise DataFormatError(f"{what} file not found", path)
    # np.fromfile + imdecode: also works for paths OpenCV's imread cannot open (non-ASCII).
    try:
        buffer = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise DataFormatError(f"cannot read {what} file ({exc})", path) from exc
    image = cv2.imdecode(buffer, flags) if buffer.size else None
    if image is None:
        raise DataFormatError(f"cannot decode {what} file (corrupt or not an image)", path)
    return image


def read_rgb(path: str | os.PathLike) -> torch.Tensor:
    """Read a colour image as ``(3, H, W)`` uint8 in RGB order.

    Grayscale files are repeated to 3 channels; an alpha channel is dropped.

    Raises:
        DataFormatError: missing, unreadable or corrupt file (names the file).
    """
    path = Path(path)
    image = _imread(path, cv2.IMREAD_UNCHANGED, "RGB image")
    if image.dtype != np.uint8:
        raise DataFormatError(f"RGB image must be 8-bit, got {image.dtype}", path)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    elif image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    else:
        raise DataFormatError(f"RGB image must have 1, 3 or 4 channels, got {image.shape[2]}", path)
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))


def depth_from_array(depth: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth in metres ``(H, W)`` (any float) to ``(depth float32, mask bool)``.

    Values that are 0, negative, NaN or inf are missing: mask False and depth 0.
    """
    depth = np.asarray(depth, dtype=np.float32)
    mask = np.isfinite(depth) & (depth > 0)
    depth = np.where(mask, depth, np.float32(0))
    return torch.from_numpy(np.ascontiguousarray(depth)), torch.from_numpy(mask)


#: The median valid depth of an RGB-D table-top image lies in this range (metres): a Kinect
#: measures from ~0.4 to ~8 m, Cornell's tables are 0.6-0.9 m away. Outside it the values are
#: almost surely in other units (millimetres stored as float, metres stored as uint16).
PLAUSIBLE_MEDIAN_DEPTH = (0.1, 20.0)


def check_depth_values(depth: torch.Tensor, mask: torch.Tensor, path: str | os.PathLike | None = None, *,
                       name: str | None = None) -> None:
    """Refuse a depth image that holds no valid depth, or whose units cannot be metres.

    Args:
        depth: ``(H, W)`` float depth (metres expected).
        mask: ``(H, W)`` bool, True where valid.
        path: the file, named in the error (None for arrays).
        name: what the message calls the depth (default ``"depth file"``, or ``"depth"``
            without ``path``), e.g. ``"image 0101's depth"``.

    Raises:
        DataFormatError: no valid pixel (every one 0, negative, NaN or inf), or a median valid
            depth outside :data:`PLAUSIBLE_MEDIAN_DEPTH` (the message gives it and the likely
            unit mistake).
    """
    what = name or ("depth" if path is None else "depth file")
    valid = mask & torch.isfinite(depth) & (depth > 0)
    n = int(valid.sum())
    if n == 0:
        raise DataFormatError(f"{what} has no valid pixel: every value is 0, negative, NaN or inf (or masked out)", path)
    median = float(depth[valid].float().median())
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH
    if median > hi:
        raise DataFormatError(
            f"{what} has a median valid depth of {median:g}, implausible in metres (expected {lo:g}-{hi:g}); "
            "float depth must be in metres (millimetres belong in a uint16 image)",
            path,
        )
    if median < lo:
        raise DataFormatError(
            f"{what} has a median valid depth of {median:g} m, too near for a depth camera (expected {lo:g}-{hi:g}); "
            "is it in other units? (float images are read as metres, uint16 as millimetres)",
            path,
        )


def check_depth_normals(depth: torch.Tensor, mask: torch.Tensor, path: str | os.PathLike | None = None, *,
                        name: str | None = None) -> None:
    """Refuse a depth image on which no surface normal exists, so no Nx, Ny, Nz channels
    (:mod:`dlsr_torch.channels.normals`). ``rgbd_to_channels`` would refuse it with a ValueError
    naming no file; this names ``path``. Arguments as :func:`check_depth_values`. Two causes:

    * a normal needs a valid pixel with a valid neighbour along its row and along its column
      (:func:`~dlsr_torch.channels.normals.normal_support`), which depth valid only on isolated
      pixels (every other row and column, say) has nowhere;
    * with such pixels, the tangents' cross products must neither underflow to 0 nor overflow
      in float32 (:func:`~dlsr_torch.channels.normals.any_normal`, with the default Kinect v1
      camera): depth values of about 1e-17 m or 1e25 m have none, the signs of a corrupt file
      or of another unit. This costs one 3-row strip of normals per image (the whole image
      only when that strip has none).

    Raises:
        DataFormatError: no pixel has a surface normal.
    """
    from dlsr_torch.channels.normals import any_normal, normal_support

    valid = mask & torch.isfinite(depth) & (depth > 0)
    what = name or ("depth" if path is None else "depth file")
    support = normal_support(valid[None])[0]
    if not bool(support.any()):
        raise DataFormatError(
            f"{what} is valid on {int(valid.sum())} isolated pixels but on none with a valid neighbour along its row and its "
            "column, so no surface normal (the Nx, Ny, Nz channels) exists: the depth is too sparse; fill its holes, or "
            "read a denser depth (e.g. the pcdXXXXd.tiff rather than the point cloud)",
            path,
        )
    if not any_normal(depth, valid):
        values = depth[support]
        raise DataFormatError(
            f"{what} has no surface normal (the Nx, Ny, Nz channels): on the {int(support.sum())} valid pixels with valid "
            f"neighbours along both axes its values, {float(values.min()):.3g} to {float(values.max()):.3g} m, make every "
            "tangents' cross product underflow to 0 or overflow in float32 (Cornell depth is mostly 0.7-2 m): a corrupt "
            "file, or depth in another unit",
            path,
        )


def read_depth_tiff(path: str | os.PathLike) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a depth image (``pcdXXXXd.tiff``).

    Returns:
        ``depth`` ``(H, W)`` float32 in metres (0 where missing) and ``mask`` ``(H, W)`` bool,
        True where the depth is valid (finite and > 0).

    Raises:
        DataFormatError: missing, corrupt, multi-channel file or an unsupported pixel type.
    """
    path = Path(path)
    image = _imread(path, cv2.IMREAD_UNCHANGED, "depth image")
    if image.ndim != 2:
        raise DataFormatError(f"depth image must have one channel, got shape {image.shape}", path)
    if image.dtype in (np.float32, np.float64):
        metres = image
    elif image.dtype == np.uint16:
        metres = image.astype(np.float32) / 1000.0  # Kinect raw depth is in millimetres
    else:
        raise DataFormatError(f"depth image must be float (metres) or uint16 (millimetres), got {image.dtype}", path)
    return depth_from_array(metres)


_RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm")
_DEPTH_SUFFIXES = (".tif", ".tiff")  # formats that keep float32 values (PNG or JPEG would round them to 8 bits)


def _imwrite(path: Path, array: np.ndarray, what: str) -> None:
    try:
        ok = cv2.imwrite(str(path), array)
    except cv2.error as exc:
        raise DataFormatError(f"OpenCV could not write the {what} ({str(exc).strip().splitlines()[-1]})", path) from None
    if not ok:
        raise DataFormatError(f"OpenCV could not write the {what} (is the folder writable?)", path)


def write_rgb(path: str | os.PathLike, rgb: torch.Tensor) -> Path:
    """Write a ``(3, H, W)`` uint8 RGB tensor as a PNG, or another image format named by the
    suffix (``.png``, ``.jpg``/``.jpeg``, ``.bmp``, ``.tif``/``.tiff``, ``.webp``, ``.ppm``).

    Raises:
        DataFormatError: naming the path, for another suffix or a failed write.
    """
    if not isinstance(rgb, torch.Tensor) or rgb.dim() != 3 or rgb.shape[0] != 3:
        got = tuple(rgb.shape) if isinstance(rgb, torch.Tensor) else type(rgb).__name__
        raise ShapeError(f"rgb must have shape (3, H, W), got {got}")
    if rgb.dtype != torch.uint8:
        raise DTypeError(f"rgb must be uint8, got {rgb.dtype}")
    path = Path(path)
    if path.suffix.lower() not in _RGB_SUFFIXES:
        raise DataFormatError(f"an RGB image name must end in one of {', '.join(_RGB_SUFFIXES)}, not {path.suffix or 'nothing'!r}", path)
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb.cpu().numpy().transpose(1, 2, 0)), cv2.COLOR_RGB2BGR)
    _imwrite(path, bgr, "image")
    return path


def write_depth_tiff(path: str | os.PathLike, depth: torch.Tensor, mask: torch.Tensor | None = None) -> Path:
    """Write ``(H, W)`` depth in metres as a float32 TIFF; pixels where ``mask`` is False get 0
    (which :func:`read_depth_tiff` reads back as missing).

    Raises:
        DataFormatError: naming the path, when it does not end in ``.tif``/``.tiff`` (OpenCV
            would write another format's 8 bits: metres rounded to 0 or 1) or cannot be written.
    """
    if not isinstance(depth, torch.Tensor) or depth.dim() != 2:
        got = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ShapeError(f"depth must have shape (H, W), got {got}")
    values = np.ascontiguousarray(depth.detach().to("cpu", torch.float32).numpy())
    if mask is not None:
        if tuple(mask.shape) != tuple(depth.shape):
            raise ShapeError(f"mask must have the shape of depth {tuple(depth.shape)}, got {tuple(mask.shape)}")
        values = np.where(mask.cpu().numpy().astype(bool), values, np.float32(0))
    path = Path(path)
    if path.suffix.lower() not in _DEPTH_SUFFIXES:
        raise DataFormatError(f"a depth image is written as float32 TIFF; the name must end in .tiff or .tif, not {path.suffix or 'nothing'!r}",
                              path)
    _imwrite(path, values, "depth image")
    return path
