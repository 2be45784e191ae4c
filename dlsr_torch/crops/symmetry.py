r"""Symmetry copies of training crops: the grasp turned by 180 degrees and the grasp mirrored.

A parallel-jaw grasp has two symmetries the crop of :func:`dlsr_torch.crops.crop_rectangles`
does not see:

* **turn**: the rectangle ``(x, y, θ + π, w, h)`` is the same grasp as ``(x, y, θ, w, h)``. Its
  crop samples the same image points in reverse order along both axes, so it is the crop turned
  by 180 degrees, ``crop[..., ::-1, ::-1]``, exactly (the crop pixels are symmetric about the
  centre). The channels are unchanged: the normals are camera-frame values of the same pixels.
  Rectangles are read with ``θ`` wrapped to ``[-π/2, π/2)``, so a grasp near 90 degrees is seen
  in either orientation depending on its label; the copy shows the classifier both.
* **mirror**: a grasp of the mirrored object is a grasp. The crop reflected across its centre
  line along ``v`` (the opening), ``crop[..., ::-1]``, is the crop of the mirrored scene, with
  the normals reflected too: the in-plane component along the plate edge
  ``u = (cos θ, sin θ)`` changes sign, ``n ← n - 2 (n · u) u`` on ``(Nx, Ny)``; colour, gray,
  depth and ``Nz`` stay. This is the reflection of a scene about the plane through the rectangle's
  axis and the viewing direction, exact for a scene far from the camera; close to it, the
  perspective of the mirrored scene differs slightly.

Training on the copies (``PipelineConfig.augment``) is data augmentation as in Krizhevsky et al.
(NIPS 2012) and the grasp CNNs after Lenz et al. (RSS 2013); Trottier et al. (WACV 2017) train
on the labelled rectangles only. Test crops are never copied. On the 80 Cornell images
(BENCHMARKS.md, 2026-12-16), both copies raise NKM-N's image-wise recognition accuracy from
92.68 to 95.86 %, but lower it object-wise from 95.20 to 92.50 %, and lower its detection top-1;
so ``augment`` is off by default.

Symbols: N crops, C channels (8: R, G, B, K, D, Nx, Ny, Nz), S crop side.
"""

from __future__ import annotations

from typing import Sequence

import torch

from dlsr_torch.errors import ConfigError, check_shape

__all__ = ["AUGMENTATIONS", "check_augment", "n_copies", "turn_crops", "mirror_crops", "symmetry_copies"]

#: the symmetry copies, in the order :func:`symmetry_copies` stacks them
AUGMENTATIONS = ("turn", "mirror")

#: channels of the in-plane normal components (Nx, Ny) in dlsr_torch.channels.CHANNEL_NAMES
NORMAL_XY = (5, 6)


def check_augment(augment) -> list[str]:
    """``augment`` as a list in the canonical order of :data:`AUGMENTATIONS`.

    Raises:
        ConfigError: not a list of distinct names from :data:`AUGMENTATIONS`.
    """
    if isinstance(augment, str) or not isinstance(augment, (list, tuple)):
        raise ConfigError(f"augment must be a list of {list(AUGMENTATIONS)} (or empty), got {augment!r}")
    unknown = [a for a in augment if a not in AUGMENTATIONS]
    if unknown:
        raise ConfigError(f"unknown augment {unknown}; known: {list(AUGMENTATIONS)}")
    if len(set(augment)) != len(augment):
        raise ConfigError(f"augment names a copy twice: {list(augment)}")
    return [a for a in AUGMENTATIONS if a in augment]


def n_copies(augment) -> int:
    """How many crops :func:`symmetry_copies` makes of each (1 = the crop alone)."""
    augment = check_augment(augment)
    return (2 if "turn" in augment else 1) * (2 if "mirror" in augment else 1)


def turn_crops(crops: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The crops of the rectangles turned by 180 degrees: ``(N, C, S, S), (N, S, S)`` turned."""
    return crops.flip(-2, -1), mask.flip(-2, -1)


def mirror_crops(crops: torch.Tensor, mask: torch.Tensor, theta: torch.Tensor,
                 normal_channels: tuple[int, int] | None = NORMAL_XY) -> tuple[torch.Tensor, torch.Tensor]:
    """The crops of the mirrored grasps (see the module docstring).

    Args:
        crops: ``(N, C, S, S)``.
        mask: ``(N, S, S)``.
        theta: ``(N,)`` the rectangles' angles in radians (the plate edge ``u``).
        normal_channels: the ``(Nx, Ny)`` channels whose component along ``u`` is reflected;
            None: no normal channels.

    Returns:
        ``(N, C, S, S)``, ``(N, S, S)``: columns reversed, normals reflected.
    """
    check_shape(theta, "theta", (crops.shape[0],))
    out = crops.flip(-1)
    if normal_channels is not None:
        ix, iy = normal_channels
        if max(ix, iy) >= crops.shape[1]:
            raise ConfigError(f"normal_channels {normal_channels} out of range for {crops.shape[1]} channels")
        out = out.clone()
        cos = torch.cos(theta).to(crops.dtype)[:, None, None]
        sin = torch.sin(theta).to(crops.dtype)[:, None, None]
        nu = out[:, ix] * cos + out[:, iy] * sin
        out[:, ix] -= 2 * nu * cos
        out[:, iy] -= 2 * nu * sin
    return out, mask.flip(-1)


def symmetry_copies(crops: torch.Tensor, mask: torch.Tensor, theta: torch.Tensor | None,
                    augment: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The crops and their symmetry copies, stacked copy-major.

    With ``augment = ["turn", "mirror"]`` the result is ``[crops, turned, mirrored, mirrored
    turned]`` (``4N`` crops): copy ``j`` of crop ``i`` is row ``j N + i``.

    Args:
        crops: ``(N, C, S, S)``; mask: ``(N, S, S)``.
        theta: ``(N,)`` the rectangles' angles (needed for ``"mirror"``; may be None otherwise).
        augment: names from :data:`AUGMENTATIONS` (see :func:`check_augment`).

    Returns:
        crops ``(n N, C, S, S)``, mask ``(n N, S, S)`` and ``source (n N,)`` int64, the index of
        each row's original crop (``labels[source]`` labels the copies).

    Raises:
        ConfigError: bad ``augment``, or ``"mirror"`` without ``theta``.
    """
    augment = check_augment(augment)
    check_shape(crops, "crops", (None, None, "S", "S"))
    check_shape(mask, "mask", (crops.shape[0], crops.shape[2], crops.shape[3]))
    copies = [(crops, mask)]
    if "turn" in augment:
        copies.append(turn_crops(crops, mask))
    if "mirror" in augment:
        if theta is None:
            raise ConfigError("augment 'mirror' needs each crop's rectangle angle theta (to reflect the normals)")
        copies += [mirror_crops(c, m, theta) for c, m in list(copies)]
    n = crops.shape[0]
    source = torch.arange(n, device=crops.device).repeat(len(copies))
    return torch.cat([c for c, _ in copies]), torch.cat([m for _, m in copies]), source
