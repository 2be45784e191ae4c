r"""Surface normals of a range image, by back-projection and central differences.

The paper's last three channels (Trottier, Giguere, Chaib-draa, WACV 2017, after Jiang,
Moseson, Saxena, ICRA 2011 and Lenz, Lee, Saxena, RSS 2013) are the surface normals of the
depth image. Here they are computed in the camera frame of
:mod:`dlsr_torch.channels.camera` (``X`` right, ``Y`` down, ``Z`` forward):

1. every pixel with valid depth becomes the 3-D point :math:`P = d\,\hat r(u, v)`, where ``d`` is
   the *range* (distance along the ray, the Cornell ``d.tiff`` convention
   :math:`d = \sqrt{x^2 + y^2 + z^2}`) and :math:`\hat r` the unit ray through the pixel centre;
2. the tangents along the columns and rows are central differences
   :math:`t_u = (P_{u+1} - P_{u-1}) / 2`, falling back to a one-sided difference where one
   neighbour is invalid (missing depth or outside the image); with no valid neighbour along an
   axis, or an invalid centre, there is no normal;
3. :math:`n = -(t_u \times t_v) / \lVert t_u \times t_v \rVert`, then flipped where needed so that
   :math:`n \cdot P \le 0`: **normals point towards the camera** (a wall facing the camera has
   :math:`n = (0, 0, -1)`). A degenerate cross product (parallel tangents) gives no normal.

Pixels without a normal have ``normal_mask`` False and normal 0; missing depth never becomes a
made-up normal.

Symbols: ``B`` images, ``H``, ``W`` height and width.
"""

from __future__ import annotations

from dataclasses import replace

import torch
import torch.nn.functional as F

from dlsr_torch.channels.camera import KINECT_V1, CameraIntrinsics
from dlsr_torch.errors import DTypeError, ShapeError, check_float, check_same_device, check_shape

__all__ = ["any_normal", "depth_normals", "depth_to_points", "normal_support", "resolve_intrinsics"]


def resolve_intrinsics(intrinsics: CameraIntrinsics | None, height: int, width: int) -> CameraIntrinsics:
    """The intrinsics to use for ``height × width`` images.

    ``None`` means the Kinect v1 default, scaled to the image size if it is not 640×480.
    Explicit intrinsics must describe images of this size (their ``width`` and ``height``).

    Raises:
        ValueError: explicit intrinsics of another image size.
    """
    if intrinsics is None:
        return KINECT_V1.for_image(height, width)
    if not isinstance(intrinsics, CameraIntrinsics):
        raise TypeError(f"intrinsics must be a CameraIntrinsics or None, got {type(intrinsics).__name__}")
    if (intrinsics.height, intrinsics.width) != (height, width):
        raise ValueError(
            f"intrinsics describe {intrinsics.height}x{intrinsics.width} images but the depth is "
            f"{height}x{width}; pass CameraIntrinsics(..., width={width}, height={height}) or "
            f"intrinsics.scaled({height}, {width})"
        )
    return intrinsics


def depth_to_points(depth: torch.Tensor, intrinsics: CameraIntrinsics) -> torch.Tensor:
    """Back-project a range image ``(B, H, W)`` to camera-frame points ``(B, 3, H, W)``.

    No checks (an inner kernel): ``intrinsics`` must describe ``H × W`` images.
    """
    _, h, w = depth.shape
    rays = intrinsics.rays(h, w, dtype=depth.dtype, device=depth.device, normalize=True)
    return depth[:, None] * rays[None]


def _norm3(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over axis 1 of ``(B, 3, H, W)``; written out, as a reduction over a
    3-long axis of a channels-first tensor is several times slower on CPU."""
    return torch.sqrt(x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1] + x[:, 2] * x[:, 2])


def _neighbours(x: torch.Tensor, axis: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The next and previous neighbours along ``axis`` (0: columns ``u``, 1: rows ``v``) of every
    pixel of ``x (..., H + 2, W + 2)``, padded by one pixel all round: two ``(..., H, W)`` views."""
    if axis == 0:
        return x[..., 1:-1, 2:], x[..., 1:-1, :-2]
    return x[..., 2:, 1:-1], x[..., :-2, 1:-1]


def _axis_support(valid: torch.Tensor, padded: torch.Tensor, axis: int) -> torch.Tensor:
    """The neighbour rule along one axis: a tangent exists at a valid pixel with a valid
    neighbour along ``axis`` (``padded``: ``valid`` padded by one invalid pixel all round)."""
    v_nxt, v_prv = _neighbours(padded, axis)
    return valid & (v_nxt | v_prv)


def _tangents(points: torch.Tensor, valid: torch.Tensor):
    """Central differences along columns (``u``) and rows (``v``) of ``(B, 3, H, W)`` points,
    one-sided where a neighbour is invalid; also where each tangent exists ``(B, H, W)``."""
    # Pad by one invalid pixel all round so that image borders take the one-sided branch and
    # every neighbour is a view (no copies).
    p = F.pad(points, (1, 1, 1, 1))
    m = F.pad(valid, (1, 1, 1, 1), value=False)
    out = []
    for axis in (0, 1):
        nxt, prv = _neighbours(p, axis)
        v_nxt, v_prv = _neighbours(m, axis)
        both = (v_nxt & v_prv)[:, None]
        t = torch.where(both, 0.5 * (nxt - prv), torch.where(v_nxt[:, None], nxt - points, points - prv))
        out.append((t, _axis_support(valid, m, axis)))
    return out


def normal_support(valid: torch.Tensor) -> torch.Tensor:
    """``(B, H, W)`` bool: the pixels of ``valid (B, H, W)`` where the neighbour rule admits a
    normal (a valid neighbour along the row and along the column; module docstring, step 2).
    A normal also needs non-parallel tangents (:func:`any_normal`)."""
    m = F.pad(valid, (1, 1, 1, 1), value=False)
    return _axis_support(valid, m, 0) & _axis_support(valid, m, 1)


def any_normal(depth: torch.Tensor, mask: torch.Tensor, intrinsics: CameraIntrinsics | None = None, *,
               dtype: torch.dtype = torch.float32) -> bool:
    """Whether some pixel of one range image has a surface normal, computed in ``dtype`` as
    :func:`dlsr_torch.channels.rgbd_to_channels` computes them (its default float32).

    Depth that passes the neighbour rule (:func:`normal_support`) can still have none: tiny or
    huge values (a corrupt file, another unit) make every tangents' cross product underflow to 0
    or overflow. The first row with support is computed alone, as the middle row of a 3-row
    strip (central differences read only the rows beside it, so its normals are the whole
    image's), and the whole image only when that row has none.

    Args:
        depth: ``(H, W)`` range in metres; values where ``mask`` is False are ignored.
        mask: ``(H, W)`` bool, True where ``depth`` is valid (finite and > 0 there).
        intrinsics: the camera; None for the Kinect v1 default scaled to ``H x W``.
    """
    check_shape(depth, "depth", ("H", "W"))
    check_shape(mask, "mask", tuple(depth.shape))
    support = normal_support(mask[None])[0]
    rows = support.any(dim=1).nonzero().flatten()
    if rows.numel() == 0:
        return False
    h, w = depth.shape
    cam = resolve_intrinsics(intrinsics, h, w)
    depth = depth.to(dtype)
    r = int(rows[0])
    r0, r1 = max(r - 1, 0), min(r + 2, h)
    strip = replace(cam, cy=cam.cy - r0, height=r1 - r0)
    if bool(_depth_normals(depth[None, r0:r1], mask[None, r0:r1], strip)[1][0, r - r0].any()):
        return True
    return bool(_depth_normals(depth[None], mask[None], cam)[1].any())


def _depth_normals(depth: torch.Tensor, mask: torch.Tensor, intrinsics: CameraIntrinsics) -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel of :func:`depth_normals`, without checks."""
    depth = torch.where(mask, depth, torch.zeros((), dtype=depth.dtype, device=depth.device))
    points = depth_to_points(depth, intrinsics)
    (t_u, ok_u), (t_v, ok_v) = _tangents(points, mask)
    n = -torch.linalg.cross(t_u, t_v, dim=1)
    norm = _norm3(n)
    # Parallel tangents leave only rounding in the cross product: demand |sin angle| above a
    # few hundred ulps of the dtype, so a degenerate pair never yields a random direction.
    floor = 256 * torch.finfo(depth.dtype).eps * _norm3(t_u) * _norm3(t_v)
    ok = ok_u & ok_v & (norm > floor) & (norm > 0)
    n = n / norm.clamp_min(torch.finfo(depth.dtype).tiny)[:, None]
    facing_away = (n[:, 0] * points[:, 0] + n[:, 1] * points[:, 1] + n[:, 2] * points[:, 2]) > 0
    n = torch.where(facing_away[:, None], -n, n)
    n = torch.where(ok[:, None], n, torch.zeros((), dtype=n.dtype, device=n.device))
    return n, ok


def depth_normals(
    depth: torch.Tensor, mask: torch.Tensor, intrinsics: CameraIntrinsics | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit surface normals of range images, pointing towards the camera (see module docstring).

    Args:
        depth: ``(B, H, W)`` float32/float64 range along the ray, in metres (Cornell ``d.tiff``).
            Values where ``mask`` is False are ignored (they may be NaN).
        mask: ``(B, H, W)`` bool, True where ``depth`` is valid.
        intrinsics: the camera; None for the Kinect v1 default
            (:data:`dlsr_torch.channels.camera.KINECT_V1`, scaled to ``H × W``).

    Returns:
        ``normals`` ``(B, 3, H, W)`` of ``depth``'s dtype, unit length where valid and 0 elsewhere,
        and ``normal_mask`` ``(B, H, W)`` bool (a subset of ``mask``).

    Raises:
        ShapeError: ``depth`` not ``(B, H, W)`` or ``mask`` of another shape.
        DTypeError: ``depth`` not float32/float64 or ``mask`` not bool.
        DeviceError: ``depth`` and ``mask`` on different devices.
        ValueError: non-finite or non-positive depth where ``mask`` is True.
    """
    check_shape(depth, "depth", ("B", "H", "W"))
    check_float(("depth", depth))
    _check_mask(mask, depth)
    check_same_device(("depth", depth), ("mask", mask))
    _check_depth_values(depth, mask)
    intrinsics = resolve_intrinsics(intrinsics, depth.shape[1], depth.shape[2])
    return _depth_normals(depth, mask, intrinsics)


def _check_mask(mask: torch.Tensor, depth: torch.Tensor) -> None:
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"mask must be a torch.Tensor of bool, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask must be bool (True where depth is valid), got {mask.dtype}; use mask.bool() or depth > 0")
    if mask.shape != depth.shape:
        raise ShapeError(f"mask must have the shape of depth {tuple(depth.shape)}, got {tuple(mask.shape)}")


def _check_depth_values(depth: torch.Tensor, mask: torch.Tensor) -> None:
    bad = mask & ~(torch.isfinite(depth) & (depth > 0))
    if bool(bad.any()):
        where = bad.nonzero()[0].tolist()
        n_bad = int(bad.sum())
        raise ValueError(
            f"depth has {n_bad} non-finite or non-positive values where mask is True "
            f"(first at index {tuple(where)}: {depth[tuple(where)].item()}); "
            "missing depth must be marked False in mask"
        )
