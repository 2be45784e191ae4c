r"""The candidate grasp rectangles a detector scores (Trottier, Giguère, Chaib-draa, WACV 2017).

The paper's exhaustive grid over the search region (:mod:`dlsr_torch.detection.region`):

* centres every ``stride`` pixels: columns ``x0, x0 + stride, ... < x1`` and rows
  ``y0, y0 + stride, ... < y1`` of the region box ``(x0, y0, x1, y1)``; when the region has a
  ``centre_mask`` (the foreground dilated by the margin) only the centres on it are kept, so no
  rectangle is centred on bare table far from every object; a fallback region (no mask) keeps
  every centre of its box. An explicit ``centre_mask`` argument overrides the region's;
* every ``(w, h)`` pair of ``sizes × sizes`` (``w`` the plate-edge length, ``h`` the opening),
  10 to 90 pixels in steps of 10 by default;
* ``theta`` every 15 degrees in ``[0, 165]`` (a rectangle turned by 180 degrees is the same
  grasp), given in radians **as listed, not wrapped** to ``[-pi/2, pi/2)``: 90-165 degrees are
  the same grasps as -90 to -15 degrees (:mod:`dlsr_torch.geometry.formats`).

**Ordering** (centre-major): candidate ``m`` is

``m = ((c * A + a) * n_w + i) * n_h + j``

for centre ``c`` (centres row-major: by row ``y``, then column ``x``), angle ``a`` (the order of
``angles_deg``), width ``sizes[i]`` and height ``sizes[j]``. :func:`grid_shape` gives
``(n_centres, A, n_w, n_h)`` and :func:`unravel_candidates` decodes indices, so
``candidate_grid(...)`` equals ``rects.reshape(n_centres, A, n_w, n_h, 5)`` laid flat.

Symbols: ``M`` candidates, ``A`` angles, ``H``, ``W`` image size.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch

from dlsr_torch.errors import ConfigError, ShapeError, check_shape

__all__ = ["DEFAULT_SIZES", "DEFAULT_ANGLES_DEG", "DEFAULT_TOP_K", "GridShape", "check_grid_values", "grid_centres", "grid_shape", "candidate_grid",
           "image_candidates", "scorable_candidates", "unravel_candidates"]

#: rectangle sides (pixels) of the paper's grid: 10 to 90 in steps of 10
DEFAULT_SIZES = tuple(range(10, 91, 10))
#: rectangle angles (degrees) of the paper's grid: every 15 degrees in [0, 165]
DEFAULT_ANGLES_DEG = tuple(range(0, 166, 15))
#: how many rectangles the detectors return, best first
DEFAULT_TOP_K = 5


class GridShape(NamedTuple):
    """The shape ``(n_centres, n_angles, n_widths, n_heights)`` of a candidate grid."""

    n_centres: int
    n_angles: int
    n_widths: int
    n_heights: int

    @property
    def n_candidates(self) -> int:
        return self.n_centres * self.n_angles * self.n_widths * self.n_heights


def _box_of(region) -> tuple[tuple[int, int, int, int], torch.Tensor | None]:
    if isinstance(region, (tuple, list)):
        if len(region) != 4:
            raise ValueError(f"region must be a SearchRegion or a box (x0, y0, x1, y1), got {region!r}")
        return tuple(int(v) for v in region), None  # type: ignore[return-value]
    box = getattr(region, "box", None)
    if box is None:
        raise TypeError(f"region must be a SearchRegion or a box (x0, y0, x1, y1), got {type(region).__name__}")
    return tuple(int(v) for v in box), getattr(region, "centre_mask", None)  # type: ignore[return-value]


def check_grid_values(sizes: Sequence[float], angles_deg: Sequence[float], stride: int) -> None:
    """Check a candidate grid's values (the detectors call it when built, before anything reads them).

    Raises:
        ConfigError: a stride that is not a positive int; no sizes, or one not a positive finite
            length, or listed twice; no angles, or one not finite, or two equal modulo 180 deg.
    """
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"stride must be a positive integer (pixels), got {stride!r}")
    if len(sizes) == 0 or any(not (float(s) > 0 and math.isfinite(float(s))) for s in sizes):
        raise ConfigError(f"sizes must be a non-empty sequence of positive pixel lengths, got {tuple(sizes)!r}")
    if len(angles_deg) == 0 or any(not math.isfinite(float(a)) for a in angles_deg):
        raise ConfigError(f"angles_deg must be a non-empty sequence of finite angles in degrees, got {tuple(angles_deg)!r}")
    # a grasp at θ and θ + 180° is one rectangle: listed twice it would be scored twice and count
    # twice in the consensus
    seen: dict[float, float] = {}
    for a in angles_deg:
        t = round(float(a) % 180.0, 9) % 180.0
        if t in seen:
            raise ConfigError(f"angles_deg lists one grasp orientation twice ({seen[t]:g} and {float(a):g} deg are equal "
                              f"modulo 180), got {tuple(angles_deg)!r}")
        seen[t] = float(a)
    if len(set(float(s) for s in sizes)) < len(sizes):
        raise ConfigError(f"sizes lists a size twice, got {tuple(sizes)!r}")


def grid_centres(region, *, stride: int = 10, centre_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Candidate centres ``(n_centres, 2)`` float32 ``(x, y)``, row-major (see the module docstring).

    Args:
        region: a :class:`~dlsr_torch.detection.region.SearchRegion` or a box ``(x0, y0, x1, y1)``.
        stride: pixels between neighbouring centres.
        centre_mask: ``(H, W)`` bool; centres where it is False are dropped. Default: the
            region's ``centre_mask`` (None for a plain box or a fallback region: keep all).

    Raises:
        ConfigError: an empty box or a bad stride.
        ShapeError: ``centre_mask`` not 2-D or not covering the box.
    """
    (x0, y0, x1, y1), own_mask = _box_of(region)
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"stride must be a positive integer (pixels), got {stride!r}")
    if x1 <= x0 or y1 <= y0 or x0 < 0 or y0 < 0:
        raise ConfigError(f"the region box (x0, y0, x1, y1) = {(x0, y0, x1, y1)} is empty or negative: no candidate centre")
    mask = centre_mask if centre_mask is not None else own_mask
    device = mask.device if mask is not None else None
    xs = torch.arange(x0, x1, stride, device=device)
    ys = torch.arange(y0, y1, stride, device=device)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    xx, yy = xx.reshape(-1), yy.reshape(-1)
    if mask is not None:
        if mask.dim() != 2 or mask.dtype != torch.bool:
            raise ShapeError(f"centre_mask must be an (H, W) bool tensor, got shape {tuple(mask.shape)} and dtype {mask.dtype}")
        if mask.shape[0] < y1 or mask.shape[1] < x1:
            raise ShapeError(f"centre_mask {tuple(mask.shape)} does not cover the box {(x0, y0, x1, y1)}")
        keep = mask[yy, xx]
        xx, yy = xx[keep], yy[keep]
    return torch.stack([xx, yy], dim=1).to(torch.float32)


def grid_shape(
    region,
    *,
    stride: int = 10,
    sizes: Sequence[float] = DEFAULT_SIZES,
    angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG,
    centre_mask: torch.Tensor | None = None,
) -> GridShape:
    """``(n_centres, n_angles, n_widths, n_heights)`` of :func:`candidate_grid` with the same arguments."""
    check_grid_values(sizes, angles_deg, stride)
    n_c = grid_centres(region, stride=stride, centre_mask=centre_mask).shape[0]
    return GridShape(n_c, len(angles_deg), len(sizes), len(sizes))


def unravel_candidates(index: torch.Tensor, shape: GridShape) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Decode flat candidate indices ``(N,)`` into ``(centre, angle, width, height)`` indices, each ``(N,)``."""
    index = torch.as_tensor(index)
    j = index % shape.n_heights
    rest = index // shape.n_heights
    i = rest % shape.n_widths
    rest = rest // shape.n_widths
    a = rest % shape.n_angles
    c = rest // shape.n_angles
    return c, a, i, j


def candidate_grid(
    region,
    *,
    stride: int = 10,
    sizes: Sequence[float] = DEFAULT_SIZES,
    angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG,
    centre_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """All candidate rectangles ``(M, 5)`` float32, centre form ``(x, y, theta, w, h)``.

    ``M = n_centres * A * n_w * n_h`` in the centre-major order of the module docstring.

    Args:
        region: a :class:`~dlsr_torch.detection.region.SearchRegion` or a box ``(x0, y0, x1, y1)``
            (columns ``x0 <= x < x1``, rows ``y0 <= y < y1``).
        stride: pixels between neighbouring centres (10).
        sizes: the rectangle sides, used for both ``w`` and ``h`` (10, 20, ..., 90).
        angles_deg: the angles in degrees (0, 15, ..., 165), converted to radians unwrapped.
        centre_mask: ``(H, W)`` bool overriding the region's centre mask.

    Raises:
        ConfigError: empty box, bad stride/sizes/angles, or no centre left (every grid centre
            off the centre mask): the grid would be empty.
    """
    check_grid_values(sizes, angles_deg, stride)
    centres = grid_centres(region, stride=stride, centre_mask=centre_mask)
    n_c = centres.shape[0]
    if n_c == 0:
        raise ConfigError(
            f"the candidate grid is empty: no centre of the box {_box_of(region)[0]} at stride {stride} lies on the centre mask; "
            "use a smaller stride, or give candidate_grid the box alone (no centre mask)"
        )
    dev = centres.device
    theta = torch.tensor([math.radians(float(a)) for a in angles_deg], dtype=torch.float32, device=dev)
    side = torch.tensor([float(s) for s in sizes], dtype=torch.float32, device=dev)
    n_a, n_s = theta.shape[0], side.shape[0]
    shape = (n_c, n_a, n_s, n_s)
    cx = centres[:, 0].view(n_c, 1, 1, 1).expand(shape)
    cy = centres[:, 1].view(n_c, 1, 1, 1).expand(shape)
    th = theta.view(1, n_a, 1, 1).expand(shape)
    w = side.view(1, 1, n_s, 1).expand(shape)
    h = side.view(1, 1, 1, n_s).expand(shape)
    return torch.stack([cx, cy, th, w, h], dim=-1).reshape(-1, 5)


def image_candidates(
    rgb: torch.Tensor,
    depth: torch.Tensor,
    depth_mask: torch.Tensor,
    *,
    intrinsics=None,
    region_kwargs: dict | None = None,
    stride: int = 10,
    sizes: Sequence[float] = DEFAULT_SIZES,
    angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG,
    learned_sizes: bool = False,
    size_prior=None,
    image_id: str | None = None,
):
    """The candidates both detectors score on one image: the search region
    (:func:`~dlsr_torch.detection.region.search_region`, from depth and colour, no ground truth),
    its grid (:func:`candidate_grid`), with ``learned_sizes`` only the ``(w, h)`` pairs of the
    training grasps (:func:`~dlsr_torch.detection.prior.keep_learned_sizes`), and ``theta``
    wrapped to ``[-pi/2, pi/2)`` as :func:`~dlsr_torch.geometry.corners_to_centre` gives it.

    Returns:
        ``(region, rects, n_skipped)``: the :class:`~dlsr_torch.detection.region.SearchRegion`,
        the candidates ``(M, 5)`` float32 on the inputs' device, and how many of the grid's
        ``learned_sizes`` left out (0 without it).

    Raises:
        ValueError: no valid depth (from ``search_region``). ConfigError: bad grid values, a
        size longer than the image's diagonal, an empty grid (no centre on the region's mask at
        this stride), or ``learned_sizes`` left no candidate.
    """
    from dlsr_torch.detection.prior import keep_learned_sizes
    from dlsr_torch.detection.region import search_region
    from dlsr_torch.geometry import wrap_angle

    height, width = depth.shape[-2], depth.shape[-1]
    check_grid_values(sizes, angles_deg, stride)
    if max(float(s) for s in sizes) > math.hypot(height, width):
        # such a rectangle cannot lie in the image at any angle: its crop would be padding
        raise ConfigError(f"sizes {tuple(sizes)!r}: a side of {max(float(s) for s in sizes):g} px is longer than the diagonal of "
                          f"the {width} x {height} image ({math.hypot(height, width):.0f} px); candidate sides are in pixels")
    region = search_region(depth, depth_mask, rgb=rgb, intrinsics=intrinsics, image_id=image_id, **(region_kwargs or {}))
    rects = candidate_grid(region, stride=stride, sizes=sizes, angles_deg=angles_deg)
    n_skipped = 0
    if learned_sizes:
        rects, n_skipped = keep_learned_sizes(rects, size_prior)
    rects[:, 2] = wrap_angle(rects[:, 2])
    return region, rects, n_skipped


def scorable_candidates(rects: torch.Tensor) -> torch.Tensor:
    """``rects`` ``(M, 5)`` (centre form) as the detectors' scorers take them: refused when some
    candidate cannot be cropped, and with ``theta`` wrapped to ``[-pi/2, pi/2)`` where it is not.

    A rectangle turned by pi is the same grasp, and its score is that of the wrapped rectangle
    (the crop's orientation; :func:`dlsr_torch.geometry.wrap_angle`, the convention of
    :func:`image_candidates` and of ``score_rectangles``'s corners): :func:`candidate_grid`'s
    90-165 degrees are scored as -90 to -15. Angles already in range are returned untouched (a
    second wrap could move them by an ulp).

    Raises:
        ShapeError: not ``(M, 5)``. ValueError: a candidate with a non-finite value, or
        ``w <= 0`` or ``h <= 0`` (as :func:`dlsr_torch.crops.crop_rectangles` refuses them: no
        score is made up for these).
    """
    from dlsr_torch.geometry import wrap_angle

    check_shape(rects, "rects", (None, 5))
    bad = ~torch.isfinite(rects).all(dim=1) | (rects[:, 3] <= 0) | (rects[:, 4] <= 0)
    if bool(bad.any()):
        i = int(bad.nonzero()[0])
        raise ValueError(f"rects[{i}] = {rects[i].tolist()}: {int(bad.sum())} candidate(s) with non-finite values or w, h <= 0")
    theta = rects[:, 2]
    outside = (theta.double() < -math.pi / 2) | (theta.double() >= math.pi / 2)
    if bool(outside.any()):
        rects = rects.clone()
        rects[outside, 2] = wrap_angle(theta[outside])
    return rects
