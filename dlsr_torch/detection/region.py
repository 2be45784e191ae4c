r"""Where to look for grasps: the objects standing on the table, found from depth alone.

Trottier, Giguère, Chaib-draa (WACV 2017), like Lenz, Lee, Saxena (RSS 2013), search for grasps
only around the objects rather than over the whole image. No ground truth is used here:

1. the table surface is fitted robustly to the valid depth as a function of the pixel,
   ``depth(x, y) ~ c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2`` (``u``, ``v`` the scaled column and
   row): seeded RANSAC (Fischler & Bolles 1981) for a plane in ``(u, v, depth)`` — a batch of
   ``n_hypotheses`` planes through random pixel triples, all solved and scored at once — then
   trimmed least squares of the quadratic on the inliers (:func:`fit_table_surface`). The
   depth (the range along the ray, as in the Cornell ``d.tiff`` and the synthetic scenes) is
   first turned into ``z``, the distance along the optical axis, with the intrinsics: a plane
   seen by a pinhole camera has ``1/z`` affine in the pixel, which a quadratic in ``z`` matches
   to under a millimetre at table-top tilts and which absorbs small errors of the assumed
   intrinsics;
2. ``plane`` reports the 3-D table plane ``n . p + d = 0`` (unit ``n``, camera on the positive
   side), the total-least-squares plane of the surface inliers back-projected to camera-frame
   points (:func:`dlsr_torch.channels.depth_to_points`, depth read as range);
3. the foreground is every valid pixel nearer to the camera than the table surface (in ``z``) by
   more than ``min_height`` metres, cleaned by a small morphological opening (``opening`` × ``opening``,
   as box counts) that removes isolated noisy pixels, and only its connected components
   that stand on the table are kept: those with at least ``min_support`` of their surrounding
   ring on the table surface, inside the table's outline, cut from the wall along occluding
   contours (:func:`_supported_components`). With the RGB image, table-plane pixels whose
   colour differs from the table's local colour by more than ``colour_threshold`` join the
   foreground first: thin objects (a pen, a cable, glasses lying flat) rise less than
   ``min_height`` and are visible in colour only (32 of the 80 Cornell images here).
   Extrapolated past the table, the fitted surface also puts the wall behind the table and the
   table's edges "above" it; with depth alone that made the box the whole real Cornell image.
   Last, fragments are dropped (:func:`_drop_fragments`): components smaller than
   ``min_fragment`` pixels farther than ``fragment_reach`` pixels from every larger one. On the
   real Cornell images these are specks along the table's right edge, where its side face meets
   the carpet, too far inside the table's outline for the band rule (``EDGE_BAND``).
   Measured on the 80 Cornell images (2026-12-18): with a 20 px band and no fragment rule, 44
   images had foreground at x >= 480 px (no grasp centre there is past x = 368) and the
   mean search box was 57 466 px², drawing some top-1 detections to the table's edge; with
   both rules none has, the box is 11 734 px² and the centre mask 17 % smaller (8 858
   against 10 654 px), and the share of grasp centres inside the centre mask is unchanged
   (99.39 %);
4. the search box is the foreground's bounding box dilated by ``margin`` pixels and clipped to the
   image; ``centre_mask`` is the foreground dilated by the same ``margin`` (a square structuring
   element), where candidate centres may lie (:func:`dlsr_torch.detection.candidates.candidate_grid`).

Fallback (documented, with a :class:`SearchRegionWarning`): when fewer than ``min_pixels``
foreground pixels remain (a flat table, an object thinner than ``min_height``, a failed fit), or
when the valid depth is one value to within ``MIN_DEPTH_SPREAD`` (a file filled with a constant:
no scene to fit, and constant range is a sphere about the camera, whose rim the table fit would
take for objects), the region is the central half of the image (``[W/4, 3W/4) × [H/4, 3H/4)``) with ``fallback=True``,
``centre_mask=None`` (every centre of the box) and the reason.

Depths below ``MIN_VALID_DEPTH`` (0.2 m, nearer than a Kinect v1 can measure) are ignored: the
real Cornell ``d.tiff`` files hold a few dozen bogus ~0.03 m values in column 0.

Symbols: ``H``, ``W`` image size.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dlsr_torch._threads import single_threaded
from dlsr_torch.data.images import check_depth_values
from dlsr_torch.detection.integral import box_any
from dlsr_torch.errors import ConfigError, DLSRWarning, DTypeError, ShapeError, check_same_device, check_shape

__all__ = ["SearchRegion", "SearchRegionWarning", "check_region_kwargs", "search_region", "fit_table_surface", "MIN_VALID_DEPTH"]

#: Depths (metres) below this are treated as invalid: a Kinect v1 measures from ~0.4-0.5 m, and
#: the real Cornell d.tiff files carry ~33 bogus ~0.03 m pixels in column 0.
MIN_VALID_DEPTH = 0.2

#: valid depths that all lie within this many metres of each other (1 mm, under a Kinect's noise
#: on any real scene) are no scene: the region falls back
MIN_DEPTH_SPREAD = 1e-3

#: a depth step (metres, between 4-neighbours) larger than this is an occluding contour
DEPTH_EDGE_JUMP = 0.03

#: width in pixels of the band along the table's outline where slivers are not objects. On the
#: real Cornell images the table's right edge (its side face and the carpet past it, x ~ 520-590
#: px) leaves slivers up to ~40 px inside the outline: images with foreground at x >= 480 px
#: (no grasp centre there is past x = 368), out of 80, were 44 / 17 / 8 with a 20 / 30 / 40 px
#: band, and 15 / 6 / 0 with the fragment rule of search_region as well (2026-12-18)
EDGE_BAND = 40

#: pixels (a random subsample of the valid ones) the table surface is fitted on
N_FIT_PIXELS = 32768


class SearchRegionWarning(DLSRWarning):
    """The foreground was too small: the search region fell back to the central half of the image."""


@dataclass
class SearchRegion:
    """The part of an image searched for grasps.

    Attributes:
        mask: ``(H, W)`` bool, the foreground (valid pixels above the table plane, opened);
            all False on fallback.
        box: ``(x0, y0, x1, y1)`` ints, columns ``x0 <= x < x1`` and rows ``y0 <= y < y1``.
        plane: ``(4,)`` float64 ``(nx, ny, nz, d)``, unit normal, camera on the positive side;
            NaN when no plane could be fitted.
        fallback: True when the box is the central-half fallback.
        reason: why the fallback was taken (empty otherwise).
        centre_mask: ``(H, W)`` bool, the foreground dilated by the margin (where candidate
            centres may lie), or None for "anywhere in the box" (fallback).
    """

    mask: torch.Tensor
    box: tuple[int, int, int, int]
    plane: torch.Tensor
    fallback: bool = False
    reason: str = ""
    centre_mask: torch.Tensor | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the image."""
        return tuple(self.mask.shape)  # type: ignore[return-value]

    def to_dict(self) -> dict:
        return {"box": list(self.box), "plane": self.plane.tolist(), "fallback": self.fallback, "reason": self.reason,
                "n_foreground": int(self.mask.sum())}


def _design(height: int, width: int, valid: torch.Tensor) -> torch.Tensor:
    """Quadratic design matrix ``(V, 6)`` = ``1, u, v, u^2, uv, v^2`` of the valid pixels, with
    ``u = x / W - 1/2`` and ``v = y / H - 1/2`` (centred and scaled for conditioning)."""
    dt = torch.float64
    v, u = torch.meshgrid(torch.arange(height, dtype=dt, device=valid.device) / height - 0.5,
                          torch.arange(width, dtype=dt, device=valid.device) / width - 0.5, indexing="ij")
    return torch.stack([torch.ones_like(u), u, v, u * u, u * v, v * v], dim=-1)[valid]


@single_threaded()  # small LAPACK calls: see dlsr_torch._threads
def fit_table_surface(
    design: torch.Tensor,
    depth: torch.Tensor,
    *,
    threshold: float = 0.02,
    min_threshold: float = 0.005,
    n_hypotheses: int = 256,
    n_score: int = 8192,
    n_refits: int = 4,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust table surface ``depth ~ design @ coef`` (seeded RANSAC, then trimmed least squares).

    RANSAC (Fischler & Bolles 1981): ``n_hypotheses`` planes ``depth = c0 + c1 u + c2 v`` through
    random pixel triples, solved at once (batched ``lstsq``) and scored at once by their inlier
    count (``|residual| < threshold``) on ``n_score`` random pixels. The best one seeds
    ``n_refits`` least-squares fits of the full quadratic on the current inliers, the inlier
    band shrinking to ``3 sigma`` (``sigma`` = 1.4826 MAD of the inlier residuals), clamped to
    ``[min_threshold, threshold]``.

    Args:
        design: ``(V, 6)`` float64 quadratic design matrix (:func:`_design`).
        depth: ``(V,)`` float64 depths of the same pixels.

    Returns:
        ``coef (6,)`` and the final inlier mask ``(V,)``.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    n, dev = depth.shape[0], depth.device
    idx = torch.randint(0, n, (n_hypotheses, 3), generator=g).to(dev)
    a3 = design[idx][:, :, :3]  # (T, 3, 3)
    ok = torch.linalg.det(a3).abs() > 1e-9  # collinear triples give no plane
    eye = torch.eye(3, dtype=design.dtype, device=dev)
    sol = torch.linalg.solve(torch.where(ok[:, None, None], a3, eye), depth[idx][:, :, None])[:, :, 0]  # (T, 3)
    sub = torch.randint(0, n, (min(n_score, n),), generator=g).to(dev)
    count = ((design[sub][:, :3] @ sol.T - depth[sub][:, None]).abs() < threshold).sum(dim=0).masked_fill(~ok, -1)
    coef = torch.cat([sol[int(torch.argmax(count))], sol.new_zeros(3)])  # first of equals
    band = threshold
    for _ in range(n_refits):
        inl = (design @ coef - depth).abs() < band
        if int(inl.sum()) < 6:
            break
        coef = torch.linalg.lstsq(design[inl], depth[inl][:, None]).solution[:, 0]
        r = (design @ coef - depth)[inl]
        band = min(max(3.0 * 1.4826 * float(r.abs().median()), min_threshold), threshold)
    return coef, (design @ coef - depth).abs() < band


@single_threaded()  # small LAPACK calls: see dlsr_torch._threads
def _least_squares_plane(points: torch.Tensor) -> torch.Tensor:
    """Total-least-squares plane ``(4,)`` of points ``(V, 3)`` (the smallest principal axis),
    oriented with the origin (the camera) on its positive side."""
    centre = points.mean(dim=0)
    q = points - centre
    _, vecs = torch.linalg.eigh(q.T @ q)
    n = vecs[:, 0]
    plane = torch.cat([n, -(n @ centre)[None]])
    return -plane if plane[3] < 0 else plane


def _dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Dilation by the ``(2 radius + 1)²`` square; pixels past the border count as background."""
    if radius <= 0:
        return mask
    k = 2 * radius + 1
    # a box count (two running sums): ~10-20x faster than a pair of max_pool2d for these radii
    return box_any(F.pad(mask, (radius, radius, radius, radius)), k, k)


def _erode(mask: torch.Tensor, radius: int) -> torch.Tensor:
    # pixels outside the image count as foreground, so objects touching the border survive
    return ~_dilate(~mask, radius)


def _supported_components(
    fg: torch.Tensor,
    table: torch.Tensor,
    valid: torch.Tensor,
    *,
    ring: int,
    min_support: float,
    foot: torch.Tensor | None = None,
    interior: torch.Tensor | None = None,
) -> torch.Tensor:
    """The connected components (8-connected) of ``fg`` that stand on the table.

    A component is kept when at least ``min_support`` of the pixels of its ring (its dilation by
    ``ring`` pixels, square element, minus itself) are table-surface inliers. With ``foot``
    (``(H, W)`` bool, True where a pixel's orthogonal projection onto the table plane lands on a
    table pixel), a component that misses ``min_support`` is still kept when it does not touch
    the image border, at least half of it stands over the table and its ring has half of
    ``min_support`` (a tall box hides the wall behind it). With ``interior`` (the table's outline
    less a band of ``EDGE_BAND`` px), at least half of a component must lie in it: slivers along
    the table's edge (its side face, pixels mixed with the floor) are not objects. Ring pixels with no
    valid depth (the Kinect's shadows beside objects) are left out of the count; pixels past the
    image border are counted, as unsupported. An object on the table is surrounded by table; the
    wall behind it, the table's edge and the floor past it are not (they touch the border, the
    table on one side only).
    """
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.cpu().numpy().astype("uint8"), connectivity=8)
    if n <= 1:
        return fg
    height, width = fg.shape
    lab = torch.from_numpy(labels).to(fg.device)
    tab = table.to(torch.bool)
    unseen = ~valid  # left out of the ring's count
    lab_t = torch.from_numpy(labels).flatten().long()
    area = torch.bincount(lab_t, minlength=n).double().clamp_min(1)

    def share(where: torch.Tensor) -> torch.Tensor:  # per component, the share of its pixels in ``where``
        return torch.bincount(lab_t, weights=where.flatten().double().cpu(), minlength=n) / area

    foot_share = share(foot) if foot is not None else None  # standing over the table
    inner_share = share(interior) if interior is not None else None
    keep = torch.zeros(n, dtype=torch.bool)
    for c in range(1, n):
        x, y, w, h = (int(v) for v in stats[c, :4])
        # the component's box grown by the ring, in a frame that extends past the image border
        x0, y0, x1, y1 = x - ring, y - ring, x + w + ring, y + h + ring
        comp = torch.zeros(y1 - y0, x1 - x0, dtype=torch.bool, device=fg.device)
        sup = torch.zeros_like(comp)
        ign = torch.zeros_like(comp)
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        comp[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = lab[cy0:cy1, cx0:cx1] == c
        sup[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = tab[cy0:cy1, cx0:cx1]
        ign[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = unseen[cy0:cy1, cx0:cx1]
        band = _dilate(comp, ring) & ~comp & ~ign
        n_band = int(band.sum())
        ring_ok = n_band > 0 and int((band & sup).sum()) >= min_support * n_band
        if foot is not None and not ring_ok:
            # a tall object hides the wall behind it, so its ring is half wall: then a component
            # that stands over the table and does not reach the image border (the wall does)
            # needs half the ring support
            inner = x > 0 and y > 0 and x + w < width and y + h < height
            ring_ok = inner and bool(foot_share[c] >= 0.5) and n_band > 0 and int((band & sup).sum()) >= 0.5 * min_support * n_band
        if interior is not None and not bool(inner_share[c] >= 0.5):
            ring_ok = False  # a sliver along the table's edge (its side face, mixed pixels)
        keep[c] = ring_ok
    return keep.to(fg.device)[lab]


def _drop_fragments(fg: torch.Tensor, min_area: int, reach: float) -> torch.Tensor:
    """``fg`` without its fragments: the connected components (8-connected) of fewer than
    ``min_area`` pixels whose every pixel lies farther than ``reach`` pixels (Euclidean,
    ``cv2.distanceTransform``) from all components of at least ``min_area`` pixels. Unchanged
    when no component is that large (a small object alone is kept) or ``min_area <= 1``.

    An object broken into pieces (a pair of glasses, a cable, colour and depth each finding a
    part) keeps its small pieces: they lie within a few tens of pixels of its large ones."""
    import cv2
    import numpy as np

    if min_area <= 1:
        return fg
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.cpu().numpy().astype("uint8"), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    large = np.zeros(n, dtype=bool)
    large[1:] = area[1:] >= min_area
    if n <= 2 or not large.any() or large[1:].all():
        return fg
    far = (~large[labels]).astype("uint8")  # 0 on the large components
    dist = cv2.distanceTransform(far, cv2.DIST_L2, 5)
    nearest = np.full(n, np.inf, dtype=np.float64)
    np.minimum.at(nearest, labels.ravel(), dist.ravel().astype(np.float64))
    keep = large | (nearest <= reach)
    keep[0] = False
    return torch.from_numpy(keep).to(fg.device)[torch.from_numpy(labels).long().to(fg.device)]


def _channel_norm(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the channels of ``(C, H, W)``: ``(H, W)``. ``x.norm(dim=0)`` reduces
    across the strided leading dimension, ~50x slower on a CPU for a 3 x 480 x 640 image."""
    return x.square().sum(dim=0).sqrt()


def _box_filter(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean of ``x (B, C, H, W)`` over the in-image part of each ``(2r+1)²`` window, as
    ``avg_pool2d(x, 2r+1, 1, r, count_include_pad=False)``: one pass along each axis (the window's
    in-image count is the product of the two axes' counts), ~8x faster than the 2-D pool at
    ``r = 10`` on a 120 x 160 map."""
    k = 2 * radius + 1
    x = F.avg_pool2d(x, (k, 1), stride=1, padding=(radius, 0), count_include_pad=False)
    return F.avg_pool2d(x, (1, k), stride=1, padding=(0, radius), count_include_pad=False)


def _box_mean(x: torch.Tensor, weight: torch.Tensor, radius: int) -> torch.Tensor:
    """Weighted local mean of ``x (C, H, W)`` over ``(2r+1)²`` windows, weights ``(H, W)``."""
    num = _box_filter((x * weight)[None], radius)[0]
    den = _box_filter(weight[None, None], radius)[0]
    return num / den.clamp_min(1e-12)


def _colour_foreground(rgb: torch.Tensor, table: torch.Tensor, threshold: float, radius: int = 40) -> torch.Tensor:
    """``(H, W)`` bool: table-plane pixels whose colour is farther than ``threshold`` (RGB in
    [0, 1], Euclidean) from the table's local colour: the mean colour of the table-plane pixels
    within ``radius`` px, computed at quarter resolution (it follows the shading across the
    table), where the most distinct tenth of them is left out first, so an object does not tint
    its own background."""
    x = rgb.to(torch.float64)
    if not rgb.dtype.is_floating_point:
        x = x / 255.0
    if int(table.sum()) == 0:
        return torch.zeros_like(table)
    h, w = table.shape
    small = F.avg_pool2d(x[None], 4, ceil_mode=True)[0]
    tab = F.avg_pool2d(table[None, None].to(torch.float64), 4, ceil_mode=True)[0, 0]
    r = max(radius // 4, 1)
    local = _box_mean(small, tab, r)
    dist = _channel_norm(small - local)
    # second pass without the pixels unlike their surroundings (the objects)
    cut = torch.quantile(dist[tab > 0.5], 0.9) if bool((tab > 0.5).any()) else dist.max()
    local = _box_mean(small, tab * (dist <= cut), r)
    local = F.interpolate(local[None], scale_factor=4, mode="bilinear", align_corners=False)[0, :, :h, :w]
    return table & (_channel_norm(x - local) > threshold)


def _foot_on_table(points: torch.Tensor, valid: torch.Tensor, plane: torch.Tensor, hull: torch.Tensor, intr) -> torch.Tensor | None:
    """``(H, W)`` bool: valid pixels whose 3-D point, dropped orthogonally onto the table plane
    and seen by the camera, lands inside the table's outline (:func:`_table_hull`; an object
    hides the table under it, so its feet land on itself). The wall behind the table stands past
    the table's far edge, so its feet do not; None when there is no plane."""
    if not bool(torch.isfinite(plane).all()):
        return None
    h, w = valid.shape
    n, dd = plane[:3], plane[3]
    feet = points - (points @ n + dd)[:, None] * n[None, :]  # (V, 3)
    zf = feet[:, 2].clamp_min(1e-6)
    u = torch.round(intr.fx * feet[:, 0] / zf + intr.cx).long()
    v = torch.round(intr.fy * feet[:, 1] / zf + intr.cy).long()
    inside = (feet[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ok = torch.zeros(points.shape[0], dtype=torch.bool, device=valid.device)
    ok[inside] = hull[v[inside], u[inside]]
    out = torch.zeros_like(valid)
    out[valid] = ok
    return out


def _table_hull(table: torch.Tensor) -> torch.Tensor:
    """``(H, W)`` bool: the convex hull of the largest connected part of the table-surface pixels
    (after a 5 x 5 opening, which drops the thin lines where the extrapolated surface crosses
    the wall or the floor). A table top is a convex polygon in 3-D, so in the image too."""
    import cv2
    import numpy as np

    opened = _dilate(_erode(table, 2), 2) & table
    n, labels, stats, _ = cv2.connectedComponentsWithStats(opened.cpu().numpy().astype("uint8"), connectivity=8)
    out = np.zeros(table.shape, dtype=np.uint8)
    if n > 1:
        big = 1 + int(np.argmax(stats[1:, 4]))
        part = labels == big
        # each row's leftmost and rightmost pixel: every other pixel of the row lies between
        # them, so their hull is the hull of all the part's pixels (from ~1k points, not ~100k)
        rows = np.flatnonzero(part.any(axis=1))
        first = part[rows].argmax(axis=1)
        last = part.shape[1] - 1 - part[rows, ::-1].argmax(axis=1)
        ends = np.concatenate([np.stack([first, rows], axis=1), np.stack([last, rows], axis=1)])
        hull = cv2.convexHull(ends.astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1)
    return torch.from_numpy(out.astype(bool)).to(table.device)


def _depth_edges(z: torch.Tensor, valid: torch.Tensor, jump: float) -> torch.Tensor:
    """``(H, W)`` bool: valid pixels with a 4-neighbour more than ``jump`` metres nearer or
    farther (an occluding contour: an object in front of the wall)."""
    zz = torch.where(valid, z, torch.full_like(z, float("nan")))
    edge = torch.zeros_like(valid)
    dy = (zz[1:] - zz[:-1]).abs() > jump
    dx = (zz[:, 1:] - zz[:, :-1]).abs() > jump
    edge[1:] |= dy
    edge[:-1] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    return edge & valid


def _central_half(height: int, width: int) -> tuple[int, int, int, int]:
    return (width // 4, height // 4, width - width // 4, height - height // 4)


#: search_region's arguments a detector passes itself (the image, its camera and id)
_PER_IMAGE = ("depth", "depth_mask", "rgb", "intrinsics", "image_id")


def check_region_kwargs(region_kwargs: dict | None) -> dict:
    """A detector's ``region_kwargs`` as a dict, checked when the detector is built: each key a
    setting of :func:`search_region` (not one of the per-image arguments the detector passes).

    Raises:
        ConfigError: not a mapping, or an unknown key (named, with the settings there are).
    """
    import inspect

    if region_kwargs is None:
        return {}
    if not isinstance(region_kwargs, dict):
        raise ConfigError(f"region_kwargs must be a dict of search_region settings, got {type(region_kwargs).__name__}")
    settings = [n for n in inspect.signature(search_region).parameters if n not in _PER_IMAGE]
    unknown = sorted(k for k in region_kwargs if k not in settings)
    if unknown:
        raise ConfigError(f"region_kwargs: unknown search_region setting(s) {unknown}; the settings are {settings}")
    return dict(region_kwargs)


def search_region(
    depth: torch.Tensor,
    depth_mask: torch.Tensor,
    *,
    rgb: torch.Tensor | None = None,
    intrinsics=None,
    min_height: float = 0.01,
    margin: int = 10,
    min_pixels: int = 50,
    opening: int = 5,
    inlier_threshold: float = 0.02,
    min_support: float = 0.5,
    support_ring: int = 5,
    colour_threshold: float = 0.15,
    min_fragment: int = 150,
    fragment_reach: float = 80.0,
    image_id: str | None = None,
    seed: int = 0,
) -> SearchRegion:
    """The search region of one image: objects on the table, found from depth (and colour).

    See the module docstring for the method and the fallback.

    Args:
        depth: ``(H, W)`` float32/float64 range along the ray in metres (Cornell ``d.tiff``).
        depth_mask: ``(H, W)`` bool, True where ``depth`` is valid.
        rgb: optional ``(3, H, W)`` uint8 (or float in [0, 1]) image: pixels on the table plane
            whose colour differs from the table's also count as foreground (thin objects: pens,
            cables, glasses lying flat rise less than ``min_height``). None: depth alone.
        intrinsics: a :class:`dlsr_torch.channels.CameraIntrinsics` for ``H × W`` images; None
            for the Kinect v1 default scaled to the image.
        min_height: metres above the table a pixel must be to count as foreground (1 cm).
        margin: pixels the foreground's bounding box (and the centre mask) is dilated by.
        min_pixels: fewer foreground pixels than this means fallback.
        opening: side of the square structuring element of the opening (odd; 1 = none).
        min_support: keep only foreground components with at least this share of table pixels
            around them (their ring of ``support_ring`` pixels; 0 keeps every component). This
            drops the wall behind the table and the table's edges, which the table surface,
            extrapolated, also puts "above" the table.
        support_ring: width in pixels of that ring.
        colour_threshold: with ``rgb``, the distance in RGB (channels in [0, 1]) from the table's
            local colour (a trimmed local mean, see ``_colour_foreground``) above which a
            table-plane pixel is foreground.
        min_fragment: components of the foreground smaller than this (pixels) are dropped when
            they lie farther than ``fragment_reach`` pixels from every component at least this
            large (0 or 1 keeps them all). 150 px is a 12 x 12 blob; the smallest Cornell
            objects cover several hundred.
        fragment_reach: that distance in pixels. Pieces of one object (glasses, a cable) lie
            within ~50 px of each other on the Cornell images (the farthest kept piece near a
            grasp centre: 45 px); the table-edge specks it drops lie 83-335 px from the objects.
        inlier_threshold: the largest inlier band of the surface fit in metres (2 cm; the band
            then shrinks to 3 sigma of the table's residuals, at least 5 mm).
        image_id: named in errors and warnings.
        seed: seed of the RANSAC draws.

    Returns:
        A :class:`SearchRegion`.

    Raises:
        ShapeError: ``depth`` not 2-D, ``depth_mask`` of another shape.
        DTypeError: ``depth`` not float32/float64 or ``depth_mask`` not bool.
        ValueError: no valid depth (>= 0.2 m, finite, in the mask) at all, a median valid depth
            that cannot be metres (:func:`dlsr_torch.data.images.check_depth_values`, a
            DataFormatError), or bad parameters.
    """
    from dlsr_torch.channels.normals import depth_to_points, resolve_intrinsics

    check_shape(depth, "depth", (None, None))
    if depth.dtype not in (torch.float32, torch.float64):
        raise DTypeError(f"depth must be float32 or float64 (metres), got {depth.dtype}; convert with depth.float()")
    if not isinstance(depth_mask, torch.Tensor) or depth_mask.dtype != torch.bool:
        raise DTypeError(f"depth_mask must be a bool tensor (True where depth is valid), got {getattr(depth_mask, 'dtype', type(depth_mask).__name__)}")
    if depth_mask.shape != depth.shape:
        raise ShapeError(f"depth_mask {tuple(depth_mask.shape)} and depth {tuple(depth.shape)} must have the same shape (H, W)")
    check_same_device(("depth", depth), ("depth_mask", depth_mask))
    if rgb is not None:
        check_shape(rgb, "rgb", (3, depth.shape[0], depth.shape[1]))
        rgb = rgb.to(depth.device)
    if not colour_threshold > 0:
        raise ValueError(f"colour_threshold must be > 0, got {colour_threshold}")
    if not min_height > 0:
        raise ValueError(f"min_height must be > 0 metres, got {min_height}")
    if not 0 <= min_support <= 1:
        raise ValueError(f"min_support must be in [0, 1], got {min_support}")
    if isinstance(support_ring, bool) or not isinstance(support_ring, int) or support_ring < 1:
        raise ValueError(f"support_ring must be an integer >= 1, got {support_ring!r}")
    for name, val in (("margin", margin), ("min_pixels", min_pixels)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {val!r}")
    if isinstance(min_fragment, bool) or not isinstance(min_fragment, int) or min_fragment < 0:
        raise ValueError(f"min_fragment must be an integer >= 0 (pixels), got {min_fragment!r}")
    if not fragment_reach >= 0:
        raise ValueError(f"fragment_reach must be >= 0 pixels, got {fragment_reach!r}")
    if isinstance(opening, bool) or not isinstance(opening, int) or opening < 1 or opening % 2 == 0:
        raise ValueError(f"opening must be an odd integer >= 1, got {opening!r}")
    height, width = depth.shape
    where = f"image {image_id}" if image_id is not None else "the image"
    d = depth.to(torch.float64)
    valid = depth_mask & torch.isfinite(d) & (d >= MIN_VALID_DEPTH)
    if not bool(valid.any()):
        raise ValueError(f"{where} has no valid depth (no finite depth >= {MIN_VALID_DEPTH} m inside depth_mask); cannot find the table")
    check_depth_values(d, valid, name=f"the depth of {where}")  # units: metres, or a clear error
    intr = resolve_intrinsics(intrinsics, height, width)
    nan_plane = torch.full((4,), float("nan"), dtype=torch.float64, device=depth.device)
    empty = torch.zeros_like(valid)

    def fallback(reason: str, plane: torch.Tensor, mask: torch.Tensor) -> SearchRegion:
        warnings.warn(f"{where}: {reason}; searching the central half of the image instead", SearchRegionWarning, stacklevel=3)
        return SearchRegion(mask=mask, box=_central_half(height, width), plane=plane, fallback=True, reason=reason, centre_mask=None)

    # Depth is the range along each pixel's ray; the table is fitted in z (the distance along the
    # optical axis), where a plane is 1/(affine in the pixel): a quadratic in the pixel matches
    # it to < 1 mm for the tilts of a table-top camera, while range adds the ray-length term
    # (up to ~2 cm of quartic curvature in the image corners at 0.8 m).
    spread = float(d[valid].max() - d[valid].min())
    if spread < MIN_DEPTH_SPREAD:
        # one value everywhere (a file filled with a constant): no scene, and its range, a sphere
        # about the camera, is not a plane: the fit would call its rim "above the table"
        return fallback(f"the depth is {float(d[valid][0]):.4g} m at every valid pixel (within {spread * 1e3:.2g} mm): "
                        "no table or object to find", nan_plane, empty)
    ray_len = _channel_norm(intr.rays(height, width, dtype=torch.float64, device=depth.device, normalize=False))
    z_all = (d / ray_len)[valid]
    z = z_all
    if z.shape[0] < 6:
        return fallback(f"only {z.shape[0]} valid depth pixels, too few to fit the table", nan_plane, empty)
    design = _design(height, width, valid)
    g = torch.Generator().manual_seed(seed)
    # the six coefficients are well determined by a random subsample; all pixels are then tested
    fit_idx = torch.randperm(z.shape[0], generator=g)[:N_FIT_PIXELS].to(z.device)
    coef, _ = fit_table_surface(design[fit_idx], z[fit_idx], threshold=inlier_threshold, generator=g)
    resid = design @ coef - z  # > 0: nearer to the camera than the table
    inl = resid.abs() < min_height
    points = depth_to_points(torch.where(valid, d, torch.zeros_like(d))[None], intr)[0].permute(1, 2, 0)[valid]  # (V, 3)
    plane = _least_squares_plane(points[inl]) if int(inl.sum()) >= 3 else nan_plane
    fg = torch.zeros_like(valid)
    fg[valid] = resid > min_height
    table = torch.zeros_like(valid)
    table[valid] = inl
    if rgb is not None:
        fg |= _colour_foreground(rgb, table, colour_threshold)
    r = opening // 2
    fg = _dilate(_erode(fg, r), r) & valid if r > 0 else fg
    if min_support > 0:
        # components are cut along occluding contours, so an object in front of the wall is
        # judged apart from it; the contour pixels next to a kept component are given back
        zmap = torch.zeros_like(d)
        zmap[valid] = z_all
        cut = fg & ~_depth_edges(zmap, valid, DEPTH_EDGE_JUMP)
        hull = _table_hull(table)
        kept = _supported_components(cut, table, valid, ring=support_ring, min_support=min_support,
                                     foot=_foot_on_table(points, valid, plane, hull, intr), interior=_erode(hull, EDGE_BAND))
        fg = kept | (_dilate(kept, 2) & fg)
    fg = _drop_fragments(fg, min_fragment, fragment_reach)
    n_fg = int(fg.sum())
    if n_fg == 0 or n_fg < min_pixels:  # min_pixels = 0 still needs one pixel to place a box
        return fallback(f"{n_fg} foreground pixels above the table (fewer than min_pixels={max(min_pixels, 1)})", plane, fg)
    rows = fg.any(dim=1).nonzero().flatten()
    cols = fg.any(dim=0).nonzero().flatten()
    x0 = max(int(cols[0]) - margin, 0)
    x1 = min(int(cols[-1]) + 1 + margin, width)
    y0 = max(int(rows[0]) - margin, 0)
    y1 = min(int(rows[-1]) + 1 + margin, height)
    return SearchRegion(mask=fg, box=(x0, y0, x1, y1), plane=plane, fallback=False, reason="", centre_mask=_dilate(fg, margin))
