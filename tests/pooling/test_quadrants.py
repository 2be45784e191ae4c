import pytest
import torch

from dlsr_torch.errors import ConfigError, ShapeError
from dlsr_torch.pooling import QuadrantSumPool, quadrant_sum_pool, quadrant_weights


def _reference_pool(codes, size, p):
    """Plain loop: assign each patch by its centre, half to each side when on the line."""
    n = size - p + 1
    out = torch.zeros(codes.shape[0], 4, codes.shape[2], dtype=codes.dtype)
    for r in range(n):
        for c in range(n):
            cr, cc = r + p / 2, c + p / 2
            wr = [1.0, 0.0] if cr < size / 2 else ([0.0, 1.0] if cr > size / 2 else [0.5, 0.5])
            wc = [1.0, 0.0] if cc < size / 2 else ([0.0, 1.0] if cc > size / 2 else [0.5, 0.5])
            for a in range(2):
                for b in range(2):
                    out[:, 2 * a + b] += wr[a] * wc[b] * codes[:, r * n + c]
    return out.reshape(codes.shape[0], -1)


@pytest.mark.parametrize("size,p", [(24, 6), (24, 5), (10, 3)])
def test_matches_loop(size, p):
    n = size - p + 1
    codes = torch.randn(3, n * n, 7, dtype=torch.float64)
    got = quadrant_sum_pool(codes, quadrant_weights(size, p, dtype=torch.float64))
    torch.testing.assert_close(got, _reference_pool(codes, size, p))


def test_weights_partition_unity_and_symmetry():
    w = quadrant_weights(24, 6, dtype=torch.float64)
    assert w.shape == (4, 19 * 19)
    torch.testing.assert_close(w.sum(0), torch.ones(361, dtype=torch.float64))
    # a turn by pi maps quadrant q onto 3 - q and patch l onto L - 1 - l
    torch.testing.assert_close(w.flip(0).flip(1), w)
    # the middle row r = 9 is split half and half
    assert w.reshape(4, 19, 19)[0, 9, 0] == 0.5


def test_valid_mask_drops_patches_and_module_matches_function():
    codes = torch.randn(2, 361, 4)
    valid = torch.ones(2, 361, dtype=torch.bool)
    valid[1, :100] = False
    pool = QuadrantSumPool(24, 6)
    got = pool(codes, valid)
    want = quadrant_sum_pool(codes * valid[..., None], quadrant_weights(24, 6))
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(pool(codes), quadrant_sum_pool(codes, quadrant_weights(24, 6)))
    assert got.shape == (2, 16) and got.dtype == torch.float32
    assert "patch_size=6" in repr(pool)


def test_errors():
    with pytest.raises(ShapeError, match=r"codes must be \(N, 361, F\)"):
        QuadrantSumPool(24, 6)(torch.randn(2, 360, 4))
    with pytest.raises(ShapeError, match="weights"):
        quadrant_sum_pool(torch.randn(2, 10, 4), quadrant_weights(24, 6))
    with pytest.raises(ConfigError, match="patch_size"):
        quadrant_weights(4, 6)


def test_polarity_pool_equals_split_then_pool():
    from dlsr_torch.pooling import polarity_quadrant_pool

    g = torch.Generator().manual_seed(0)
    codes = torch.randn(5, 361, 7, generator=g, dtype=torch.float64)
    valid = torch.rand(5, 361, generator=g) > 0.3
    w = quadrant_weights(24, 6, dtype=torch.float64)
    split = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=2)
    for v in (valid, None):
        want = quadrant_sum_pool(split, w, v)
        torch.testing.assert_close(polarity_quadrant_pool(codes, w, v), want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(QuadrantSumPool(24, 6).forward_split(codes, v), want, rtol=1e-12, atol=1e-12)
    pos = codes.abs()  # non-negative codes: the shortcut gives the same pools
    want = quadrant_sum_pool(torch.cat([pos, torch.zeros_like(pos)], dim=2), w, valid)
    torch.testing.assert_close(polarity_quadrant_pool(pos, w, valid, nonnegative=True), want, rtol=1e-12, atol=1e-12)
    assert not torch.allclose(polarity_quadrant_pool(codes, w, valid, nonnegative=True), quadrant_sum_pool(split, w, valid))
    with pytest.raises(ShapeError, match="codes must be"):
        QuadrantSumPool(24, 6).forward_split(codes[:, :100], None)


def test_an_invalid_patch_code_never_reaches_the_sums_even_nan():
    from dlsr_torch.pooling.quadrants import polarity_quadrant_pool, quadrant_sum_pool, quadrant_weights

    w = quadrant_weights(24, 6)
    g = torch.Generator().manual_seed(0)
    codes = torch.randn(2, w.shape[1], 5, generator=g, dtype=torch.float64)
    valid = torch.ones(2, w.shape[1], dtype=torch.bool)
    valid[0, 7] = False
    clean = codes.clone()
    clean[0, 7] = 0.0
    codes[0, 7] = float("nan")  # what a coder could leave in a patch it had nothing to code in
    for pool in (quadrant_sum_pool, polarity_quadrant_pool):
        got = pool(codes, w, valid)
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, pool(clean, w, valid))
