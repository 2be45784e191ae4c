"""Summed-area tables, box sums and quadrant pooling over windows, against brute force and
dlsr_torch.pooling.quadrant_sum_pool."""

import pytest
import torch

from dlsr_torch.detection.integral import box_any, box_sum, half_split, integral_image, quadrant_box_sums, quadrant_window_sums
from dlsr_torch.errors import ConfigError, DTypeError, ShapeError
from dlsr_torch.pooling import quadrant_sum_pool, quadrant_weights


def test_box_any_is_the_valid_max_filter():
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(0)
    for h, w, kh, kw, p in ((20, 30, 6, 6, 0.02), (7, 9, 7, 1, 0.1), (40, 25, 3, 11, 0.01), (5, 5, 1, 1, 0.5), (9, 12, 9, 12, 0.01)):
        m = torch.rand(3, h, w, generator=g) < p
        want = F.max_pool2d(m[:, None].float(), (kh, kw), stride=1)[:, 0] > 0
        got = box_any(m, kh, kw)
        assert got.dtype == torch.bool and torch.equal(got, want), (h, w, kh, kw)
        assert torch.equal(box_any(m.int() * 3, kh, kw), want)  # integers: non-zero is True
        assert torch.equal(box_any(m[0], kh, kw), want[0])  # no batch dimension
    assert not box_any(torch.zeros(4, 4, dtype=torch.bool), 2, 2).any()


def test_box_any_errors():
    with pytest.raises(DTypeError, match="bool or integer"):
        box_any(torch.zeros(4, 4), 2, 2)
    with pytest.raises(ShapeError, match=r"\(\.\.\., H, W\)"):
        box_any(torch.zeros(4, dtype=torch.bool), 2, 2)
    for kh, kw in ((5, 1), (1, 5), (0, 1)):
        with pytest.raises(ConfigError, match="must be positive and fit"):
            box_any(torch.zeros(4, 4, dtype=torch.bool), kh, kw)


def test_integral_image_shape_and_values():
    x = torch.randn(2, 3, 7, 9, dtype=torch.float64)
    ii = integral_image(x)
    assert ii.shape == (2, 3, 8, 10) and ii.dtype == torch.float64
    assert torch.all(ii[:, :, 0] == 0) and torch.all(ii[:, :, :, 0] == 0)
    for y in range(8):
        for xx in range(10):
            torch.testing.assert_close(ii[:, :, y, xx], x[:, :, :y, :xx].sum(dim=(2, 3)))


def test_box_sum_brute_force_with_clipping_and_empty_boxes():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 2, 11, 13, dtype=torch.float64, generator=g)
    ii = integral_image(x)
    n = 200
    y0 = torch.randint(-3, 14, (n,), generator=g)
    y1 = torch.randint(-3, 14, (n,), generator=g)
    x0 = torch.randint(-3, 16, (n,), generator=g)
    x1 = torch.randint(-3, 16, (n,), generator=g)
    b = torch.randint(0, 3, (n,), generator=g)
    got = box_sum(ii, y0, x0, y1, x1, batch_index=b)
    assert got.shape == (n, 2)
    for i in range(n):  # reference loop: clip, empty when reversed
        ya, yb = max(int(y0[i]), 0), min(int(y1[i]), 11)
        xa, xb = max(int(x0[i]), 0), min(int(x1[i]), 13)
        ref = x[b[i], :, ya:yb, xa:xb].sum(dim=(1, 2)) if (yb > ya and xb > xa) else torch.zeros(2, dtype=torch.float64)
        torch.testing.assert_close(got[i], ref)


def test_half_split_matches_quadrant_weights():
    for size, p in [(24, 6), (24, 5), (10, 3), (7, 7)]:
        n, n1, e = half_split(size, p)
        q = quadrant_weights(size, p, dtype=torch.float64)
        w = (q[0] + q[1]).reshape(n, n)[:, 0]  # top-left + top-right: the top half's row weights
        assert n == w.shape[0]
        assert int((w == 1).sum()) == n1 and int((w == 0.5).sum()) == e


@pytest.mark.parametrize("size,p", [(24, 6), (10, 3), (9, 4)])
def test_quadrant_box_sums_equal_quadrant_sum_pool(size, p):
    """Full and partial valid ranges against quadrant_sum_pool with the matching valid mask."""
    g = torch.Generator().manual_seed(1)
    n = size - p + 1
    maps = torch.randn(2, 3, n + 8, n + 5, dtype=torch.float64, generator=g)
    ii = integral_image(maps)
    m = 40
    top = torch.randint(0, 9, (m,), generator=g)
    left = torch.randint(0, 6, (m,), generator=g)
    b = torch.randint(0, 2, (m,), generator=g)
    r_lo = torch.randint(0, n, (m,), generator=g)
    r_hi = r_lo + torch.randint(0, n + 1, (m,), generator=g)  # may exceed n: clipped
    c_lo = torch.randint(0, n, (m,), generator=g)
    c_hi = c_lo + torch.randint(0, n + 1, (m,), generator=g)
    r_lo[:5], r_hi[:5], c_lo[:5], c_hi[:5] = 0, n, 0, n  # a few full windows
    got = quadrant_box_sums(ii, top, left, (r_lo, r_hi), (c_lo, c_hi), size=size, patch_size=p, batch_index=b)
    assert got.shape == (m, 4, 3)
    w = quadrant_weights(size, p, dtype=torch.float64)
    for i in range(m):
        win = maps[b[i], :, top[i] : top[i] + n, left[i] : left[i] + n].reshape(3, -1).T[None]  # (1, L, C)
        rows = torch.arange(n)
        valid = ((rows >= r_lo[i]) & (rows < r_hi[i]))[:, None] & ((rows >= c_lo[i]) & (rows < c_hi[i]))[None, :]
        ref = quadrant_sum_pool(win, w, valid.reshape(1, -1)).reshape(4, 3)
        torch.testing.assert_close(got[i], ref)
    diag = quadrant_box_sums(integral_image(maps[:, :3].repeat(1, 2, 1, 1)[:, :4]), top, left, (r_lo, r_hi), (c_lo, c_hi),
                             size=size, patch_size=p, batch_index=b, diagonal=True)
    full = quadrant_box_sums(integral_image(maps[:, :3].repeat(1, 2, 1, 1)[:, :4]), top, left, (r_lo, r_hi), (c_lo, c_hi),
                             size=size, patch_size=p, batch_index=b)
    torch.testing.assert_close(diag, full.diagonal(dim1=1, dim2=2))


@pytest.mark.parametrize("size,p", [(24, 6), (23, 6), (10, 3)])
def test_quadrant_window_sums_is_the_diagonal_quadrant_box_sums(size, p):
    g = torch.Generator().manual_seed(1)
    n = size - p + 1
    maps = torch.randn(1, 4, n + 9, n + 6, dtype=torch.float64, generator=g)
    m = 60
    top = torch.randint(0, 10, (m,), generator=g)
    left = torch.randint(0, 7, (m,), generator=g)
    r_lo = torch.randint(0, n, (m,), generator=g)
    r_hi = r_lo + torch.randint(0, n + 1, (m,), generator=g)  # may exceed n: clipped
    c_lo = torch.randint(-2, n, (m,), generator=g)
    c_hi = c_lo + torch.randint(0, n + 1, (m,), generator=g)
    r_lo[:5], r_hi[:5], c_lo[:5], c_hi[:5] = 0, n, 0, n  # a few full windows
    r_hi[5:8] = r_lo[5:8]  # and empty ones
    ii = integral_image(maps)
    want = quadrant_box_sums(ii, top, left, (r_lo, r_hi), (c_lo, c_hi), size=size, patch_size=p, diagonal=True)
    table = ii[0].permute(1, 2, 0).contiguous()
    got = quadrant_window_sums(table, top, left, (r_lo, r_hi), (c_lo, c_hi), size=size, patch_size=p)
    assert got.shape == (m, 4) and got.dtype == torch.float64
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    assert torch.all(got[5:8] == 0)
    # a non-contiguous table gives the same sums
    torch.testing.assert_close(quadrant_window_sums(ii[0].permute(1, 2, 0), top, left, (r_lo, r_hi), (c_lo, c_hi), size=size, patch_size=p), got)


def test_quadrant_window_sums_errors():
    table = torch.zeros(21, 21, 4, dtype=torch.float64)
    i = torch.zeros(2, dtype=torch.long)
    full = (i, i + 19)
    with pytest.raises(ShapeError, match="table must have shape"):
        quadrant_window_sums(torch.zeros(21, 21, 3), i, i, full, full)
    with pytest.raises(DTypeError, match="integer tensor"):
        quadrant_window_sums(table, i.float(), i, full, full)
    with pytest.raises(ValueError, match="inside the 20 x 20 map"):
        quadrant_window_sums(table, i + 2, i, full, full)
    with pytest.raises(ValueError, match="inside"):
        quadrant_window_sums(table, i, i - 1, full, full)


def test_float32_matches_float64():
    x = torch.rand(1, 4, 30, 30, dtype=torch.float64)
    idx = torch.tensor([0, 3, 6])
    args = (idx, idx, (torch.zeros(3, dtype=torch.long), torch.full((3,), 19)), (torch.zeros(3, dtype=torch.long), torch.full((3,), 19)))
    q64 = quadrant_box_sums(integral_image(x), *args)
    q32 = quadrant_box_sums(integral_image(x.float()), *args)
    assert q32.dtype == torch.float32
    torch.testing.assert_close(q32.double(), q64, rtol=1e-5, atol=1e-4)


def test_errors():
    with pytest.raises(ShapeError, match="x must have shape"):
        integral_image(torch.zeros(3, 4, 5))
    with pytest.raises(DTypeError, match="float32 or float64"):
        integral_image(torch.zeros(1, 1, 3, 3, dtype=torch.int64))
    ii = integral_image(torch.zeros(2, 4, 5, 5))
    i = torch.zeros(2, dtype=torch.long)
    with pytest.raises(ShapeError, match="batch_index is required"):
        box_sum(ii, i, i, i, i)
    with pytest.raises(DTypeError, match="integer tensor"):
        box_sum(ii, i.float(), i, i, i, batch_index=i)
    with pytest.raises(ShapeError, match="x1 must have shape"):
        box_sum(ii, i, i, i, torch.zeros(3, dtype=torch.long), batch_index=i)
    with pytest.raises(ShapeError, match="C = 4"):
        quadrant_box_sums(integral_image(torch.zeros(1, 3, 5, 5)), i[:1], i[:1], (i[:1], i[:1]), (i[:1], i[:1]), diagonal=True)
    with pytest.raises(ConfigError, match="patch_size"):
        half_split(4, 6)
