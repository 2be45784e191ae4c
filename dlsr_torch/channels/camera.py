r"""Pinhole camera intrinsics for back-projecting depth images.

Pixel convention (the one of :mod:`dlsr_torch.geometry.formats`): ``u`` is the column (``x`` to
the right), ``v`` the row (``y`` down), and integer ``(u, v)`` is the *centre* of pixel
``(row v, column u)``. The camera frame is ``X`` right, ``Y`` down, ``Z`` forward (along the
optical axis), so the ray through pixel ``(u, v)`` is

.. math::

    r(u, v) = \big((u - c_x) / f_x,\ (v - c_y) / f_y,\ 1\big).

Symbols: ``H``, ``W`` image height and width.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

__all__ = ["CameraIntrinsics", "KINECT_V1"]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Focal lengths and principal point of a pinhole camera, in pixels.

    The defaults describe a Kinect v1 at 640×480 (the Cornell Grasping Dataset's sensor; the
    dataset ships no calibration): ``fx = fy = 585`` is the commonly quoted focal length of the
    Kinect v1 depth (IR) camera at 640×480 (calibrations of individual devices land between
    about 575 and 595 px), and the principal point is taken at the image centre. Pass your own
    values when the calibration is known.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (column, row), pixel centres at integers.
        width, height: the image size these intrinsics describe (used by :meth:`scaled`).
    """

    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    width: int = 640
    height: int = 480

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (self.width > 0 and self.height > 0):
            raise ValueError(f"image size must be positive, got width={self.width}, height={self.height}")

    def scaled(self, height: int, width: int) -> "CameraIntrinsics":
        """The intrinsics of the same camera after resizing its images to ``height × width``.

        Resizing by ``s = width / self.width`` maps the centre of new pixel ``u'`` to the old
        coordinate ``(u' + 0.5) / s - 0.5`` (the ``align_corners=False`` convention of
        ``torch.nn.functional.interpolate`` and ``cv2.resize``), hence
        ``fx' = s fx`` and ``cx' = s (cx + 0.5) - 0.5``; likewise for ``y``.
        """
        if height <= 0 or width <= 0:
            raise ValueError(f"height and width must be positive, got height={height}, width={width}")
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=sx * (self.cx + 0.5) - 0.5,
            cy=sy * (self.cy + 0.5) - 0.5,
            width=int(width),
            height=int(height),
        )

    def for_image(self, height: int, width: int) -> "CameraIntrinsics":
        """``self`` if it describes ``height × width`` images, else :meth:`scaled` to that size."""
        if (height, width) == (self.height, self.width):
            return self
        return self.scaled(height, width)

    def matrix(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
        """The ``(3, 3)`` matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device
        )

    def rays(
        self,
        height: int,
        width: int,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        normalize: bool = True,
    ) -> torch.Tensor:
        """The ray through every pixel centre, ``(3, H, W)``.

        Args:
            height, width: image size; must be the size these intrinsics describe (call
                :meth:`scaled` first for other sizes).
            normalize: unit rays (multiply by a *range* to get points) if True; else rays with
                ``Z = 1`` (multiply by a *depth* ``Z``).
        """
        if (height, width) != (self.height, self.width):
            raise ValueError(
                f"intrinsics describe {self.height}x{self.width} images, got {height}x{width}; "
                "use intrinsics.scaled(height, width)"
            )
        u = (torch.arange(width, dtype=dtype, device=device) - self.cx) / self.fx
        v = (torch.arange(height, dtype=dtype, device=device) - self.cy) / self.fy
        u, v = u.expand(height, width), v[:, None].expand(height, width)
        one = torch.ones(height, width, dtype=dtype, device=device)
        if normalize:
            inv = torch.rsqrt(u * u + v * v + 1.0)
            return torch.stack([u * inv, v * inv, inv])
        return torch.stack([u, v, one])

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Project camera-frame points ``(..., 3)`` to pixel coordinates ``(..., 2)`` = ``(u, v)``."""
        z = points[..., 2]
        return torch.stack([self.fx * points[..., 0] / z + self.cx, self.fy * points[..., 1] / z + self.cy], dim=-1)


#: The default: Kinect v1 at 640×480, as used for the Cornell Grasping Dataset.
KINECT_V1 = CameraIntrinsics()
