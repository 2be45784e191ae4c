r"""Exact intersection-over-union (Jaccard index) of rotated rectangles, batched in torch.

The intersection of two convex polygons is convex, and each of its vertices is one of

* a corner of one polygon that lies inside (or on the boundary of) the other, or
* a crossing of an edge of one polygon with an edge of the other.

For two quadrilaterals that is at most ``4 + 4 + 4 * 4 = 24`` candidate points, of which at most
8 are distinct vertices. Every candidate is computed for every pair at once, the valid ones are
kept by a mask, sorted by angle round their mean (an interior point of the convex intersection,
so the angular order is the order round the boundary) and the area follows from the shoelace
formula. Duplicates (a corner that is also a crossing, touching or coincident edges) add zero
area, so the result is exact up to rounding whatever the configuration; unlike clipping
(Sutherland–Hodgman) there is no vertex buffer that rounding noise can overflow.

Rounding is handled by two rules: a corner counts as inside when it is at most a few machine
epsilons (relative to the pair's size) outside, so corners on an edge (touching, nested or
identical rectangles) are kept; and a computed edge crossing counts only if it lies inside the
other polygon (it is on the boundary of its own by construction), which rejects the unreliable
crossings of nearly parallel edges. The error against
exact rational arithmetic is then O(eps) relative to the rectangles' area (tested to 1e-9 in
float64 on nearly collinear pairs, where shapely/GEOS itself can fail).

The rectangle metric that uses this Jaccard index is Jiang, Moseson, Saxena, "Efficient grasping
from RGBD images: Learning using a new rectangle representation", ICRA 2011
(:mod:`dlsr_torch.geometry.metric`). Corner convention: :mod:`dlsr_torch.geometry.formats`;
corners may go round either way (clockwise or counter-clockwise), each polygon is oriented
first.

Symbols: ``N``, ``M`` rectangles, ``V`` polygon vertices.
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch.errors import ShapeError, check_float, check_same_device, check_shape

__all__ = ["polygon_area", "rectangle_iou", "rectangle_iou_matrix", "RectangleIoU", "unscorable_quadrilaterals"]

# Pairs per kernel call: bounds the working memory (about 3 KiB per float64 pair, so ~200 MiB)
# while keeping each call large enough to amortise the Python overhead.
DEFAULT_CHUNK = 1 << 16

# A corner counts as inside the other polygon when it is at most this many machine epsilons
# (times the pair's coordinate scale) outside an edge. It must exceed the rounding error of the
# signed distances (about 3 eps * scale, more with fused multiply-adds on GPUs) so that corners
# exactly on an edge (touching, identical or nested rectangles) are kept. The area it can add is
# this distance times an edge length: a relative error of order 1e-15 in float64 and, for thin
# rectangles, up to ~1e-5 in float32.
_INSIDE_TOL_EPS = 8.0


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """z-component of the 2-D cross product, ``(..., 2) x (..., 2) -> (...)``."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _signed_area(vertices: torch.Tensor) -> torch.Tensor:
    """Shoelace signed area, ``(..., V, 2) -> (...)``; positive for counter-clockwise order in a
    y-up frame (clockwise on screen with y down)."""
    # Relative to the mean vertex, so the products carry the polygon's size, not its distance
    # from the origin (pixel coordinates in float32 would otherwise lose ~4 digits).
    vertices = vertices - vertices.mean(dim=-2, keepdim=True)
    nxt = torch.roll(vertices, shifts=-1, dims=-2)
    return 0.5 * _cross(vertices, nxt).sum(dim=-1)


def polygon_area(vertices: torch.Tensor, signed: bool = False) -> torch.Tensor:
    """Area of simple polygons by the shoelace formula, ``(..., V, 2) -> (...)``.

    Args:
        vertices: ``(..., V, 2)`` float32/float64 tensor, the vertices ``(x, y)`` in order round
            each polygon (either way).
        signed: if True, return the signed area: positive when the vertices go from ``+x``
            towards ``+y`` (counter-clockwise in a y-up frame, clockwise on screen with y down).

    Returns:
        ``(...)`` tensor of the input dtype and device.

    Raises:
        ShapeError: ``vertices`` is not ``(..., V, 2)`` with at least one leading dimension.
        DTypeError: ``vertices`` is not float32/float64.
    """
    if not isinstance(vertices, torch.Tensor):
        raise TypeError(f"vertices must be a torch.Tensor, got {type(vertices).__name__}")
    if vertices.dim() < 2 or vertices.shape[-1] != 2:
        raise ShapeError(f"vertices must have shape (..., V, 2), got {tuple(vertices.shape)}")
    check_float(("vertices", vertices))
    area = _signed_area(vertices)
    return area if signed else area.abs()


def _orient(corners: torch.Tensor) -> torch.Tensor:
    """Reorder quadrilaterals ``(N, 4, 2)`` so that every signed area is positive (p0 kept)."""
    flip = _signed_area(corners) < 0
    return torch.where(flip[:, None, None], corners[:, [0, 3, 2, 1]], corners)


def unscorable_quadrilaterals(corners: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Which finite quadrilaterals ``(N, 4, 2)`` the exact IoU cannot score: ``degenerate``
    ``(N,)`` bool (zero area relative to their size, or an area that overflows) and
    ``concave`` ``(N,)`` bool (not convex with the corners in order round the shape: a bow-tie,
    a dart). Rows with non-finite corners are neither (test those with ``isfinite``)."""
    edges = torch.roll(corners, shifts=-1, dims=1) - corners
    perimeter = edges.norm(dim=-1).sum(dim=-1)
    area = _signed_area(corners)
    eps = torch.finfo(corners.dtype).eps
    finite = torch.isfinite(corners).all(dim=-1).all(dim=-1)
    # Zero area relative to the size: a square's area is perimeter^2 / 16, a needle's is ~0.
    degenerate = finite & ((area.abs() <= eps * perimeter.square()) | ~torch.isfinite(perimeter.square()))
    # Convex with the corners in order round the shape: every turn has the sign of the area.
    turns = _cross(edges, torch.roll(edges, shifts=-1, dims=1)) * area.sign()[:, None]
    scale = edges.norm(dim=-1).amax(dim=-1)
    concave = finite & ~degenerate & (turns < -16 * eps * scale.square()[:, None]).any(dim=-1)
    return degenerate, concave


def _check_rectangles(corners: torch.Tensor, name: str) -> None:
    """Raise ValueError naming ``name`` and the indices of non-finite, zero-area or non-convex
    quadrilaterals ``(N, 4, 2)``."""

    def listed(bad: torch.Tensor) -> str:
        idx = bad.nonzero().flatten()
        shown = idx[:10].tolist()
        more = f" and {idx.numel() - 10} more" if idx.numel() > 10 else ""
        return f"{shown}{more} ({idx.numel()} of {corners.shape[0]})"

    finite = torch.isfinite(corners).all(dim=-1).all(dim=-1)
    if not bool(finite.all()):
        raise ValueError(
            f"{name} has non-finite (NaN or inf) corners at indices {listed(~finite)}; "
            "drop such rectangles when reading the data (Cornell marks them with NaN rows)"
        )
    degenerate, concave = unscorable_quadrilaterals(corners)
    if bool(degenerate.any()):
        raise ValueError(
            f"{name} has zero-area (degenerate) rectangles at indices {listed(degenerate)} (corners "
            "repeated or on a line, a symmetric bow-tie whose corners are out of order, or corners so "
            "large their area overflows); all four corners must span a rectangle of positive width and height"
        )
    if bool(concave.any()):
        raise ValueError(
            f"{name} has quadrilaterals that are not convex at indices {listed(concave)}; "
            "the corners must go round the rectangle in order (p0, p1, p2, p3), see "
            "dlsr_torch.geometry.formats"
        )


def _intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Area of the intersection of convex quadrilaterals, ``(C, 4, 2) x (C, 4, 2) -> (C,)``.

    Both must be oriented (positive signed area) and checked; see the module docstring. x and y
    are kept in separate contiguous tensors: the kernel is a chain of elementwise ops, and
    strided ``[..., 0]`` views would halve their memory throughput.
    """
    ax, ay = a[..., 0], a[..., 1]
    bx, by = b[..., 0], b[..., 1]
    # Work relative to the pair's mean corner: the products below then carry the size of the
    # rectangles, not of their pixel coordinates, which keeps float32 accurate far from the origin.
    ox = 0.5 * (ax.mean(dim=1, keepdim=True) + bx.mean(dim=1, keepdim=True))
    oy = 0.5 * (ay.mean(dim=1, keepdim=True) + by.mean(dim=1, keepdim=True))
    ax, ay, bx, by = ax - ox, ay - oy, bx - ox, by - oy
    eps = torch.finfo(a.dtype).eps
    scale = torch.stack([ax.abs(), ay.abs(), bx.abs(), by.abs()], dim=1).amax(dim=(1, 2))
    tol = ((_INSIDE_TOL_EPS * eps) * scale)[:, None, None]  # (C, 1, 1) a distance

    # Edges i of a: a_i -> a_{i+1}; j of b likewise. Index layout below: (C, 4i, 4j).
    eax, eay = torch.roll(ax, -1, dims=1) - ax, torch.roll(ay, -1, dims=1) - ay
    ebx, eby = torch.roll(bx, -1, dims=1) - bx, torch.roll(by, -1, dims=1) - by
    qx = bx[:, None, :] - ax[:, :, None]  # q_ij = b_j - a_i
    qy = by[:, None, :] - ay[:, :, None]
    eax_, eay_ = eax[:, :, None], eay[:, :, None]
    ebx_, eby_ = ebx[:, None, :], eby[:, None, :]

    # a_i is inside b when it is on the left of every edge j of b, within tol:
    # cross(eb_j, a_i - b_j) = cross(q_ij, eb_j) >= -tol |eb_j|; likewise b_j inside a.
    side_a = qx * eby_ - qy * ebx_
    side_b = eax_ * qy - eay_ * qx  # cross(ea_i, q_ij)
    a_in_b = (side_a >= -tol * torch.hypot(ebx_, eby_)).all(dim=2)  # (C, 4)
    b_in_a = (side_b >= -tol * torch.hypot(eax_, eay_)).all(dim=1)  # (C, 4)

    # Edge crossings a_i + t ea_i = b_j + u eb_j, i.e. t ea - u eb = q. Crossing with eb gives
    # t = cross(q, eb) / cross(ea, eb); crossing ea with it gives u = -cross(ea, q) / cross(ea, eb).
    denom = eax_ * eby_ - eay_ * ebx_
    parallel = denom == 0  # parallel edges meet only at corners, which are candidates already
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t = side_a / safe
    u = -side_b / safe
    crossing = (~parallel) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    px = (ax[:, :, None] + t * eax_).flatten(1)  # (C, 16)
    py = (ay[:, :, None] + t * eay_).flatten(1)
    # Nearly parallel edges make t and u ill-conditioned (error ~ eps / sin(angle)): a computed
    # crossing may then slide along its edge of a past a corner of b, which would add area.
    # With t in [0, 1] the point p = a_i + t ea_i is on the boundary of a, so it is on the
    # boundary of the intersection iff it is in b: keep it only then (within tol). A true
    # crossing dropped this way is one of nearly parallel edges, whose sliver has area
    # O(eps * size^2). The signed distance of p to edge k of b is linear in t:
    # cross(eb_k, a_i + t ea_i - b_k) = side_a[i, k] - t_ij * denom[i, k]. Against its own edge
    # j it is pure rounding, so that one is not checked.
    side_p = side_a[:, :, None, :] - t[..., None] * denom[:, :, None, :]  # (C, 4i, 4j, 4k)
    own = torch.eye(4, dtype=torch.bool, device=a.device)[None, None]  # k == j
    in_b = ((side_p >= -tol[..., None] * torch.hypot(ebx, eby)[:, None, None, :]) | own).all(dim=3)
    crossing = (crossing & in_b).flatten(1)  # (C, 16)

    cx = torch.cat([ax, bx, px], dim=1)  # (C, 24) candidate vertices
    cy = torch.cat([ay, by, py], dim=1)
    valid = torch.cat([a_in_b, b_in_a, crossing], dim=1)
    count = valid.sum(dim=1, keepdim=True)
    w = valid.to(a.dtype)
    n = count.clamp_min(1).to(a.dtype)
    cx = cx - (cx * w).sum(dim=1, keepdim=True) / n  # relative to the mean valid candidate,
    cy = cy - (cy * w).sum(dim=1, keepdim=True) / n  # an interior point of the intersection
    # Pseudo-angle in [-1, 3]: monotone in the true angle and cheaper than atan2.
    r = cy / (cx.abs() + cy.abs()).clamp_min(torch.finfo(a.dtype).tiny)
    pseudo = torch.where(cx >= 0, r, 2 - r)
    pseudo = pseudo.masked_fill(~valid, 8.0)  # invalid candidates sort last
    order = pseudo.argsort(dim=1)
    cx, cy = cx.gather(1, order), cy.gather(1, order)
    # Slots past the valid ones repeat the first vertex: the shoelace then closes the polygon
    # through zero-length edges, with no per-pair vertex count needed.
    slot = torch.arange(cx.shape[1], device=a.device)[None, :]
    keep = slot < count
    cx = torch.where(keep, cx, cx[:, :1])
    cy = torch.where(keep, cy, cy[:, :1])
    area = 0.5 * (cx * torch.roll(cy, -1, dims=1) - torch.roll(cx, -1, dims=1) * cy).sum(dim=1)
    return area.clamp_min(0)


def _check_pair_inputs(a: torch.Tensor, b: torch.Tensor, same_n: bool) -> None:
    check_shape(a, "a", (None, 4, 2))
    check_shape(b, "b", (None, 4, 2))
    if same_n and a.shape[0] != b.shape[0]:
        raise ShapeError(
            f"a and b must hold the same number of rectangles, got a {tuple(a.shape)} and "
            f"b {tuple(b.shape)}; use rectangle_iou_matrix for all pairs"
        )
    check_float(("a", a), ("b", b))
    check_same_device(("a", a), ("b", b))
    _check_rectangles(a, "a")
    _check_rectangles(b, "b")


def _iou_pairs(
    a: torch.Tensor,
    b: torch.Tensor,
    area_a: torch.Tensor,
    area_b: torch.Tensor,
    chunk: int,
    index_a: torch.Tensor | None = None,
    index_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """IoU of oriented, checked quadrilaterals with known areas: pairs ``(a[k], b[k])``, or
    ``(a[index_a[k]], b[index_b[k]])`` when indices are given (gathered one chunk at a time, so
    a large pair list never materialises its corners)."""
    n = a.shape[0] if index_a is None else index_a.shape[0]
    out = torch.empty(n, dtype=a.dtype, device=a.device)
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        if index_a is None:
            ca, cb, sa, sb = a[sl], b[sl], area_a[sl], area_b[sl]
        else:
            ia, ib = index_a[sl], index_b[sl]
            ca, cb, sa, sb = a[ia], b[ib], area_a[ia], area_b[ib]
        inter = _intersection_area(ca, cb)
        out[sl] = (inter / (sa + sb - inter)).clamp(0, 1)
    return out


def rectangle_iou(a: torch.Tensor, b: torch.Tensor, chunk_size: int = DEFAULT_CHUNK) -> torch.Tensor:
    r"""Exact Jaccard index of rotated rectangles, pair by pair, ``(N, 4, 2) x (N, 4, 2) -> (N,)``.

    .. math:: J(A, B) = \frac{|A \cap B|}{|A| + |B| - |A \cap B|}

    as used by the rectangle metric of Jiang, Moseson, Saxena (ICRA 2011). The intersection is
    computed exactly (up to rounding) for any two convex quadrilaterals, see the module
    docstring; all pairs are processed at once, ``chunk_size`` pairs per kernel call, so a
    million pairs fit in memory.

    Args:
        a: ``(N, 4, 2)`` float32/float64 corners (see :mod:`dlsr_torch.geometry.formats`), in
            order round each rectangle, clockwise or counter-clockwise.
        b: ``(N, 4, 2)`` corners, same dtype and device as ``a``.
        chunk_size: pairs per kernel call (bounds memory, about 3 KiB per float64 pair).

    Returns:
        ``(N,)`` Jaccard indices in ``[0, 1]``, dtype and device of ``a``.

    Raises:
        ShapeError: ``a`` or ``b`` is not ``(N, 4, 2)``, or their ``N`` differ.
        DTypeError: not float32/float64, or different dtypes.
        DeviceError: ``a`` and ``b`` on different devices.
        ValueError: NaN/inf corners, zero-area or non-convex quadrilaterals (the message names
            the argument and the indices).
    """
    _check_pair_inputs(a, b, same_n=True)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    a, b = _orient(a), _orient(b)
    return _iou_pairs(a, b, _signed_area(a), _signed_area(b), chunk_size)


def rectangle_iou_matrix(a: torch.Tensor, b: torch.Tensor, chunk_size: int = DEFAULT_CHUNK) -> torch.Tensor:
    """Exact Jaccard index of every rectangle of ``a`` with every one of ``b``,
    ``(N, 4, 2) x (M, 4, 2) -> (N, M)``.

    Pairs whose circumscribed circles do not meet are 0 without computing their intersection;
    the others go through the same exact kernel as :func:`rectangle_iou`.

    Args:
        a: ``(N, 4, 2)`` float32/float64 corners, either orientation.
        b: ``(M, 4, 2)`` corners, same dtype and device.
        chunk_size: pairs per kernel call.

    Returns:
        ``(N, M)`` Jaccard indices in ``[0, 1]``, dtype and device of ``a``.

    Raises:
        ShapeError, DTypeError, DeviceError, ValueError: as :func:`rectangle_iou`.
    """
    _check_pair_inputs(a, b, same_n=False)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return _iou_matrix(a, b, chunk_size)


def _iou_matrix(a: torch.Tensor, b: torch.Tensor, chunk_size: int = DEFAULT_CHUNK, where: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`rectangle_iou_matrix` on inputs already checked by the caller; with ``where``
    (``(N, M)`` bool), only those pairs are computed and the others are 0."""
    a, b = _orient(a), _orient(b)
    area_a, area_b = _signed_area(a), _signed_area(b)
    ca, cb = a.mean(dim=1), b.mean(dim=1)
    ra = (a - ca[:, None]).norm(dim=-1).amax(dim=-1)
    rb = (b - cb[:, None]).norm(dim=-1).amax(dim=-1)
    # Circles that only touch give a zero-area intersection, so strict < loses nothing; the
    # small margin keeps pairs that touch up to rounding on the exact path. The distances are
    # taken from coordinate differences (cdist's matmul form loses digits at pixel coordinates).
    reach = (ra[:, None] + rb[None, :]) * (1 + 64 * torch.finfo(a.dtype).eps)
    near = (ca[:, None, :] - cb[None, :, :]).norm(dim=-1) < reach
    if where is not None:
        near &= where
    iou = torch.zeros(a.shape[0], b.shape[0], dtype=a.dtype, device=a.device)
    i, j = near.nonzero(as_tuple=True)
    if i.numel():
        iou[i, j] = _iou_pairs(a, b, area_a, area_b, chunk_size, index_a=i, index_b=j)
    return iou


class RectangleIoU(nn.Module):
    """Module form of :func:`rectangle_iou` (``pairwise=False``) or
    :func:`rectangle_iou_matrix` (``pairwise=True``)."""

    def __init__(self, pairwise: bool = False, chunk_size: int = DEFAULT_CHUNK):
        super().__init__()
        self.pairwise = pairwise
        self.chunk_size = chunk_size

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``(N, 4, 2) x (N, 4, 2) -> (N,)``, or ``(N, 4, 2) x (M, 4, 2) -> (N, M)`` if pairwise."""
        fn = rectangle_iou_matrix if self.pairwise else rectangle_iou
        return fn(a, b, chunk_size=self.chunk_size)

    def extra_repr(self) -> str:
        return f"pairwise={self.pairwise}, chunk_size={self.chunk_size}"
