r"""Summed-area tables and batched box sums, with the quadrant pooling of the recognition crops.

Crow (SIGGRAPH 1984) / Viola & Jones (CVPR 2001): with the table
``ii[b, c, y, x] = Σ_{y' < y, x' < x} img[b, c, y', x']`` (one row and one column of zeros in
front), the sum over the half-open box ``[y0, y1) x [x0, x1)`` is four look-ups,
``ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]``.

:func:`quadrant_box_sums` turns this into the quadrant sum pooling of
:mod:`dlsr_torch.pooling.quadrants` over windows of a map of per-position values: a window of
``n = (S - p) + 1`` positions per side, restricted to the valid positions ``[lo, hi)`` of each
axis, weighted like :func:`dlsr_torch.pooling.quadrant_weights` — weight 1 for positions whose
patch centre is strictly on one side of the crop's centre line, ½ for the one *on* it. The ½
comes out exactly by averaging two boxes: with ``n₁`` positions strictly in the first half and
``e = 1`` if one lies on the line, the first-half weight is
``½ (1[0, n₁) + 1[0, n₁ + e))`` and the second-half weight is ``½ (1[n₁, n) + 1[n₁ + e, n))``.

:func:`box_any` is the same idea on masks, in integers: "does this box hold a True?" is a box
count above 0, from two 1-D running sums. It is the dilation by a rectangle (a max filter) at a
cost per pixel that does not grow with the box, where ``max_pool2d`` costs ``kh + kw`` or more.

Symbols: ``B`` maps, ``C`` channels, ``H``, ``W`` map size, ``N`` boxes (windows).
"""

from __future__ import annotations

import torch

from dlsr_torch.errors import ConfigError, DTypeError, ShapeError, check_float, check_same_device, check_shape

__all__ = ["box_any", "box_count", "integral_image", "box_sum", "quadrant_box_sums", "quadrant_window_sums", "half_split"]


def box_count(mask: torch.Tensor, kh: int, kw: int) -> torch.Tensor:
    """How many True each ``kh x kw`` box of a mask holds: ``out[..., y, x] = mask[..., y : y + kh, x : x + kw].sum()``.

    Two int32 running sums, exact, at a cost independent of the box size.

    Args:
        mask: ``(..., H, W)`` bool (or integer, non-zero = True).
        kh, kw: box height and width, ``1 <= kh <= H``, ``1 <= kw <= W``.

    Returns:
        ``(..., H - kh + 1, W - kw + 1)`` int32.

    Raises:
        ShapeError: ``mask`` has fewer than 2 dimensions. DTypeError: a float mask.
        ConfigError: a box larger than the mask, or not positive.
    """
    if mask.dim() < 2:
        raise ShapeError(f"mask must be (..., H, W), got {tuple(mask.shape)}")
    if mask.is_floating_point() or mask.is_complex():
        raise DTypeError(f"mask must be bool or integer, got {mask.dtype}; threshold it first")
    h, w = mask.shape[-2:]
    if not (1 <= kh <= h and 1 <= kw <= w):
        raise ConfigError(f"box {kh} x {kw} must be positive and fit the mask of {h} x {w}")
    c = (mask != 0).to(torch.int32).cumsum(-2, dtype=torch.int32)
    rows = torch.cat([c[..., kh - 1 : kh, :], c[..., kh:, :] - c[..., :-kh, :]], dim=-2)  # counts over rows y .. y + kh - 1
    c = rows.cumsum(-1, dtype=torch.int32)
    return torch.cat([c[..., kw - 1 : kw], c[..., kw:] - c[..., :-kw]], dim=-1)


def box_any(mask: torch.Tensor, kh: int, kw: int) -> torch.Tensor:
    """Whether each ``kh x kw`` box of a mask holds a True: ``out[..., y, x] = mask[..., y : y + kh, x : x + kw].any()``.

    The "valid" max filter (``max_pool2d`` with stride 1 and no padding), computed as a box
    count (:func:`box_count`), exact, at a cost independent of the box size. Pad the mask first
    (``F.pad``) for a centred dilation or other anchors.

    Args:
        mask: ``(..., H, W)`` bool (or integer, non-zero = True).
        kh, kw: box height and width, ``1 <= kh <= H``, ``1 <= kw <= W``.

    Returns:
        ``(..., H - kh + 1, W - kw + 1)`` bool.

    Raises:
        ShapeError: ``mask`` has fewer than 2 dimensions. DTypeError: a float mask.
        ConfigError: a box larger than the mask, or not positive.
    """
    return box_count(mask, kh, kw) > 0


def integral_image(x: torch.Tensor) -> torch.Tensor:
    """Summed-area table with a leading zero row and column.

    Args:
        x: ``(B, C, H, W)`` float32/float64. Sums of large maps lose precision in float32 (the
            four look-ups subtract large partial sums); pass float64 where it matters.

    Returns:
        ``(B, C, H + 1, W + 1)``, dtype of ``x``: ``ii[..., y, x] = x[..., :y, :x].sum()``.

    Raises:
        ShapeError: ``x`` is not 4-D. DTypeError: not float32/float64.
    """
    check_shape(x, "x", ("B", "C", "H", "W"))
    check_float(("x", x))
    b, c, h, w = x.shape
    ii = x.new_zeros(b, c, h + 1, w + 1)
    ii[:, :, 1:, 1:] = x.cumsum(dim=2).cumsum(dim=3)
    return ii


def _check_boxes(ii: torch.Tensor, coords: dict[str, torch.Tensor], batch_index: torch.Tensor | None) -> torch.Tensor:
    check_shape(ii, "ii", ("B", "C", "H1", "W1"))
    check_float(("ii", ii))
    first = next(iter(coords))
    n = coords[first].shape[0] if isinstance(coords[first], torch.Tensor) else None
    for name, t in coords.items():
        check_shape(t, name, (n,))
        if t.is_floating_point() or t.dtype == torch.bool:
            raise DTypeError(f"{name} must be an integer tensor of box coordinates, got {t.dtype}")
    if batch_index is None:
        if ii.shape[0] != 1:
            raise ShapeError(f"batch_index is required when ii holds B={ii.shape[0]} > 1 maps")
        batch_index = torch.zeros(n, dtype=torch.long, device=ii.device)
    else:
        check_shape(batch_index, "batch_index", (n,))
        if batch_index.is_floating_point() or batch_index.dtype == torch.bool:
            raise DTypeError(f"batch_index must be an integer tensor, got {batch_index.dtype}")
    check_same_device(("ii", ii), *coords.items(), ("batch_index", batch_index))
    return batch_index.long()


def _box(flat: torch.Tensor, b: torch.Tensor, y0, x0, y1, x1) -> torch.Tensor:
    """``(N, C)`` sums over ``[y0, y1) x [x0, x1)`` of ``flat`` ``(B, H+1, W+1, C)`` (the table
    channels-last, so one gather per corner fetches all channels); clipped, empty boxes give 0."""
    h, w = flat.shape[1] - 1, flat.shape[2] - 1
    y0, y1 = y0.clamp(0, h), y1.clamp(0, h)
    x0, x1 = x0.clamp(0, w), x1.clamp(0, w)
    y1, x1 = torch.maximum(y1, y0), torch.maximum(x1, x0)  # empty, not negative
    return flat[b, y1, x1] - flat[b, y0, x1] - flat[b, y1, x0] + flat[b, y0, x0]


def box_sum(
    ii: torch.Tensor,
    y0: torch.Tensor,
    x0: torch.Tensor,
    y1: torch.Tensor,
    x1: torch.Tensor,
    batch_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sums of ``N`` half-open boxes ``[y0, y1) x [x0, x1)`` from a summed-area table.

    Boxes are clipped to the map; a box with ``y1 <= y0`` or ``x1 <= x0`` sums to 0.

    Args:
        ii: ``(B, C, H + 1, W + 1)`` from :func:`integral_image`.
        y0, x0, y1, x1: ``(N,)`` integer box corners.
        batch_index: ``(N,)`` integer, the map of each box; may be None when ``B == 1``.

    Returns:
        ``(N, C)``, dtype of ``ii``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors.
    """
    b = _check_boxes(ii, {"y0": y0, "x0": x0, "y1": y1, "x1": x1}, batch_index)
    return _box(ii.permute(0, 2, 3, 1), b, y0.long(), x0.long(), y1.long(), x1.long())


def half_split(size: int, patch_size: int) -> tuple[int, int, int]:
    """``(n, n1, e)``: positions per side, positions strictly in the first half, 1 if one is on
    the centre line (the rule of :func:`dlsr_torch.pooling.quadrant_weights`, stride 1)."""
    if not (1 <= patch_size <= size):
        raise ConfigError(f"need 1 <= patch_size <= size, got size={size}, patch_size={patch_size}")
    n = size - patch_size + 1
    # centre of position r is r + p/2; compare 2r + p with S in integers (no rounding)
    n1 = sum(1 for r in range(n) if 2 * r + patch_size < size)
    e = sum(1 for r in range(n) if 2 * r + patch_size == size)
    return n, n1, e


def quadrant_box_sums(
    ii: torch.Tensor,
    top: torch.Tensor,
    left: torch.Tensor,
    row_range: tuple[torch.Tensor, torch.Tensor],
    col_range: tuple[torch.Tensor, torch.Tensor],
    *,
    size: int = 24,
    patch_size: int = 6,
    batch_index: torch.Tensor | None = None,
    diagonal: bool = False,
) -> torch.Tensor:
    """Quadrant sum pooling of map values over ``N`` windows, as :class:`QuadrantSumPool` weighs.

    Window ``i`` covers map positions ``top[i] + r``, ``left[i] + c`` for ``r, c`` in
    ``[0, n)``, ``n = size - patch_size + 1``; only ``r`` in ``[row_lo, row_hi)`` and ``c`` in
    ``[col_lo, col_hi)`` (window-relative) count. Position ``(r, c)`` gets the quadrant weight
    ``h_a(r) h_b(c)`` of :func:`dlsr_torch.pooling.quadrant_weights` (½ on the centre line), so
    with full ranges the result equals ``quadrant_sum_pool`` of the window's values.

    Args:
        ii: ``(B, C, H + 1, W + 1)`` summed-area table of the values.
        top, left: ``(N,)`` integer window origins in the map.
        row_range, col_range: ``(lo, hi)``, each ``(N,)`` integer, window-relative half-open
            ranges of valid positions.
        size, patch_size: ``S`` and ``p`` of the crop geometry.
        batch_index: ``(N,)`` integer map of each window; may be None when ``B == 1``.
        diagonal: quadrant ``q`` reads only channel ``q`` (``C == 4``: per-quadrant score maps).

    Returns:
        ``(N, 4, C)`` (or ``(N, 4)`` with ``diagonal``), quadrants in the order top-left,
        top-right, bottom-left, bottom-right, dtype of ``ii``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors; ShapeError if ``diagonal`` and ``C != 4``.
        ConfigError: bad ``size`` / ``patch_size``.
    """
    r_lo, r_hi = row_range
    c_lo, c_hi = col_range
    b = _check_boxes(ii, {"top": top, "left": left, "row_lo": r_lo, "row_hi": r_hi, "col_lo": c_lo, "col_hi": c_hi}, batch_index)
    if diagonal and ii.shape[1] != 4:
        raise ShapeError(f"diagonal=True needs ii with C = 4 channels (one score map per quadrant), got {tuple(ii.shape)}")
    n, n1, e = half_split(size, patch_size)
    top, left = top.long(), left.long()
    r_lo, r_hi, c_lo, c_hi = r_lo.long().clamp(0, n), r_hi.long().clamp(0, n), c_lo.long().clamp(0, n), c_hi.long().clamp(0, n)
    # each half = mean of two intervals (the 1/2 weight of the centre line, module docstring)
    flat = ii.permute(0, 2, 3, 1).contiguous()
    halves = [((0, n1), (0, n1 + e)), ((n1, n), (n1 + e, n))]
    out = []
    for row_half in halves:
        for col_half in halves:
            acc = 0.0
            for ra, rb in row_half:
                y0, y1 = top + torch.clamp(r_lo, min=ra), top + torch.clamp(r_hi, max=rb)
                for ca, cb in col_half:
                    x0, x1 = left + torch.clamp(c_lo, min=ca), left + torch.clamp(c_hi, max=cb)
                    acc = acc + _box(flat, b, y0, x0, y1, x1)
            out.append(0.25 * acc)
    res = torch.stack(out, dim=1)  # (N, 4, C)
    if diagonal:
        res = res.diagonal(dim1=1, dim2=2)
    return res


def quadrant_window_sums(
    table: torch.Tensor,
    top: torch.Tensor,
    left: torch.Tensor,
    row_range: tuple[torch.Tensor, torch.Tensor],
    col_range: tuple[torch.Tensor, torch.Tensor],
    *,
    size: int = 24,
    patch_size: int = 6,
) -> torch.Tensor:
    """:func:`quadrant_box_sums` with ``diagonal=True`` on one channel-last table of four
    per-quadrant maps, in a single gather: the fast detector's window sums.

    The four boxes of each quadrant (the ½-weight centre line as the mean of two intervals per
    axis) share their corners: each quadrant is a signed sum of ``3 x 3`` table entries, so all
    ``N`` windows are read with one ``take`` of ``N x 36`` entries, and no copy of the table is
    made, where :func:`quadrant_box_sums` gathers every channel of every box and makes the
    table channel-last first.

    Args:
        table: ``(H + 1, W + 1, 4)`` summed-area table, leading zero row and column, channel
            ``q`` the map of quadrant ``q`` (top-left, top-right, bottom-left, bottom-right):
            ``integral_image(maps[None])[0].permute(1, 2, 0)``, built channel-last.
        top, left: ``(N,)`` integer window origins; every window must lie inside the map
            (``top + n <= H``, ``left + n <= W``, ``n = size - patch_size + 1``).
        row_range, col_range: ``(lo, hi)``, each ``(N,)`` integer, window-relative half-open
            ranges of valid positions (clamped to ``[0, n]``).
        size, patch_size: ``S`` and ``p``.

    Returns:
        ``(N, 4)`` quadrant sums, dtype of ``table``.

    Raises:
        ShapeError, DTypeError: bad tensors. ValueError: a window outside the map.
        ConfigError: bad ``size`` / ``patch_size``.
    """
    check_shape(table, "table", ("H1", "W1", 4))
    check_float(("table", table))
    r_lo, r_hi = row_range
    c_lo, c_hi = col_range
    _check_boxes(table[None], {"top": top, "left": left, "row_lo": r_lo, "row_hi": r_hi, "col_lo": c_lo, "col_hi": c_hi}, None)
    n, n1, e = half_split(size, patch_size)
    h1, w1 = table.shape[0], table.shape[1]
    top, left = top.long(), left.long()
    if top.numel() and (int(top.min()) < 0 or int(left.min()) < 0 or int(top.max()) + n >= h1 or int(left.max()) + n >= w1):
        raise ValueError(f"windows of {n} positions must lie inside the {h1 - 1} x {w1 - 1} map")
    dev = table.device
    # each axis has four boundaries, 0, n1, n1 + e and n (window-relative), clamped to the valid
    # range: the first half is the mean of [b0, b1) and [b0, b2), the second of [b1, b3) and
    # [b2, b3). Summed over its two intervals, a half reads the table at three boundaries with
    # the signs u = (-2, 1, 1) (first half, b0 b1 b2) or (-1, -1, 2) (second half, b1 b2 b3),
    # so a quadrant is 1/4 of a 3 x 3 corner sum weighted u_row u_col: 36 reads per window
    cuts = torch.tensor([0, n1, n1 + e, n], device=dev)

    def bounds(origin, lo, hi):  # (N, 3, 2): each half's three boundaries, as table indices
        lo, hi = lo.long().clamp(0, n)[:, None], hi.long().clamp(0, n)[:, None]
        b = origin[:, None] + torch.minimum(torch.maximum(cuts, lo), hi)
        return torch.stack([b[:, :3], b[:, 1:]], dim=2)

    ys, xs = bounds(top, r_lo, r_hi), bounds(left, c_lo, c_hi)
    quadrant = torch.arange(4, device=dev).reshape(2, 2)  # (row half, col half)
    idx = (ys[:, :, None, :, None] * w1 + xs[:, None, :, None, :]) * 4 + quadrant  # (N, 3 row, 3 col, 2, 2)
    corners = table.reshape(-1).take(idx) if table.is_contiguous() else table.contiguous().reshape(-1).take(idx)
    u = torch.tensor([[-2.0, -1.0], [1.0, -1.0], [1.0, 2.0]], dtype=table.dtype, device=dev)  # (boundary, half)
    # rows first, then columns, each left to right: an empty range (equal boundaries) sums to
    # exactly 0 ((-2a + a) + a, (-a - a) + 2a)
    ur, uc = u[:, :, None], u[:, None, :]
    by_col = corners[:, 0] * ur[0] + corners[:, 1] * ur[1] + corners[:, 2] * ur[2]  # (N, 3 col, 2, 2)
    return (0.25 * (by_col[:, 0] * uc[0] + by_col[:, 1] * uc[1] + by_col[:, 2] * uc[2])).reshape(-1, 4)
