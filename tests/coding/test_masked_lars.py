"""masked_lasso_lars: mLARS against a per-sample scikit-learn reference on the observed rows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlsr_torch.coding.lars import lasso_lars
from dlsr_torch.coding.masked_lars import MaskedLassoLARS, masked_lasso_lars, masked_lasso_lars_path
from dlsr_torch.errors import ConfigError, DTypeError, ShapeError
from tests._reference.lars_loop import lasso_lars_loop
from tests.coding.test_lars import planted, standardized, unit_dictionary


def random_mask(n: int, p: int, keep: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, p, generator=g) < keep


def test_smoke_shapes_dtype():
    x, d, m = standardized(6, 12, 0), unit_dictionary(20, 12, 1), random_mask(6, 12, 0.7, 2)
    for dtype in (torch.float32, torch.float64):
        w = masked_lasso_lars(x.to(dtype), d.to(dtype), 0.2, m)
        assert w.shape == (6, 20) and w.dtype == dtype and torch.isfinite(w).all()


@pytest.mark.parametrize("alpha", [0.05, 0.2, 1.0])
def test_equals_per_sample_reference_small(alpha):
    x, d, m = standardized(40, 16, 3), unit_dictionary(30, 16, 4), random_mask(40, 16, 0.75, 5)
    w = masked_lasso_lars(x, d, alpha, m)
    np.testing.assert_allclose(w.numpy(), lasso_lars_loop(x.numpy(), d.numpy(), alpha, m.numpy()), atol=1e-5)


@pytest.mark.parametrize("alpha", [1.0, 2.0])
def test_equals_per_sample_reference_patch_shapes(alpha):
    x, d, m = standardized(8, 288, 6), unit_dictionary(300, 288, 7), random_mask(8, 288, 0.7, 8)
    w = masked_lasso_lars(x, d, alpha, m)
    np.testing.assert_allclose(w.numpy(), lasso_lars_loop(x.numpy(), d.numpy(), alpha, m.numpy()), atol=1e-5)


def test_equals_lasso_on_observed_entries_planted():
    x, d = planted(20, 48, 64, 4, 9)
    m = random_mask(20, 48, 0.6, 10)
    w = masked_lasso_lars(x, d, 0.1, m)
    # Row by row: the plain lasso of x[m] against D[:, m], atoms not renormalised.
    for i in range(0, 20, 5):
        ref = lasso_lars(x[i : i + 1, m[i]], d[:, m[i]].contiguous(), 0.1)
        torch.testing.assert_close(w[i : i + 1], ref)


def test_kkt_on_observed_residual():
    x, d, m = standardized(30, 24, 11), unit_dictionary(40, 24, 12), random_mask(30, 24, 0.6, 13)
    alpha = 0.3
    w = masked_lasso_lars(x, d, alpha, m)
    corr = ((x - w @ d) * m) @ d.T
    assert float(corr.abs().max()) <= alpha + 1e-8
    on = w != 0
    torch.testing.assert_close(corr[on], alpha * torch.sign(w[on]), atol=1e-8, rtol=0)


def test_all_true_mask_is_lasso_lars_and_unobserved_values_are_ignored():
    x, d = standardized(12, 16, 14), unit_dictionary(30, 16, 15)
    full = torch.ones_like(x, dtype=torch.bool)
    torch.testing.assert_close(masked_lasso_lars(x, d, 0.2, full), lasso_lars(x, d, 0.2))
    m = random_mask(12, 16, 0.5, 16)
    garbage = torch.where(m, x, torch.full_like(x, float("nan")))
    torch.testing.assert_close(masked_lasso_lars(garbage, d, 0.2, m), masked_lasso_lars(x, d, 0.2, m))


def test_fully_masked_sample_gets_zero_code():
    x, d = standardized(4, 16, 17), unit_dictionary(30, 16, 18)
    m = random_mask(4, 16, 0.7, 19)
    m[2] = False
    w = masked_lasso_lars(x, d, 0.1, m)
    assert torch.count_nonzero(w[2]) == 0 and torch.count_nonzero(w[0]) > 0


def test_module_equals_function():
    x, d, m = standardized(10, 16, 20), unit_dictionary(30, 16, 21), random_mask(10, 16, 0.7, 22)
    coder = MaskedLassoLARS(0.3)
    torch.testing.assert_close(coder(x, d, m), masked_lasso_lars(x, d, 0.3, m))
    assert "alpha=0.3" in repr(coder)


def test_float32_close_to_float64():
    x, d, m = standardized(10, 288, 23), unit_dictionary(300, 288, 24), random_mask(10, 288, 0.8, 25)
    w64 = masked_lasso_lars(x, d, 1.5, m)
    w32 = masked_lasso_lars(x.float(), d.float(), 1.5, m)
    torch.testing.assert_close(w32.double(), w64, atol=2e-4, rtol=0)


def test_errors():
    x, d, m = standardized(5, 8, 26), unit_dictionary(10, 8, 27), random_mask(5, 8, 0.7, 28)
    with pytest.raises(ConfigError, match="alpha must be a finite float > 0"):
        masked_lasso_lars(x, d, 0.0, m)
    with pytest.raises(DTypeError, match="mask must be a bool"):
        masked_lasso_lars(x, d, 0.1, m.double())
    with pytest.raises(ShapeError, match="mask must have the shape of x"):
        masked_lasso_lars(x, d, 0.1, m[:4])
    with pytest.raises(ShapeError, match="P differs"):
        masked_lasso_lars(x, d[:, :6], 0.1, m)
    with pytest.raises(ConfigError, match="alpha must be a finite float > 0"):
        MaskedLassoLARS(-1.0)


@pytest.mark.slow
def test_equals_reference_many_patches():
    x, d, m = standardized(300, 288, 29), unit_dictionary(300, 288, 30), random_mask(300, 288, 0.7, 31)
    w = masked_lasso_lars(x, d, 1.0, m)
    ref = torch.from_numpy(lasso_lars_loop(x.numpy(), d.numpy(), 1.0, m.numpy()))
    # scikit-learn's lars_path drifts by up to ~3e-5 on a few of these long (~60 atom) paths
    # (it also differs from SPAMS by that much on unmasked ones); ours keeps the KKT conditions
    # to roundoff, so compare loosely and check optimality exactly.
    torch.testing.assert_close(w, ref, atol=1e-4, rtol=0)

    def objective(codes):
        return (0.5 * (((x - codes @ d) * m) ** 2).sum(1) + codes.abs().sum(1)).sum()

    assert float(objective(w)) <= float(objective(ref)) + 1e-9
    corr = ((x - w @ d) * m) @ d.T
    assert float(corr.abs().max()) <= 1.0 + 1e-8


def test_path_equals_one_run_per_alpha_with_full_partial_and_empty_masks():
    x, d = standardized(60, 24, 30), unit_dictionary(50, 24, 31)
    m = random_mask(60, 24, 0.6, 32)
    m[:20] = True  # plain-lasso rows (shared Gram)
    m[20:25] = False  # no observed entry: zero codes
    alphas = [0.1, 0.6]
    path = masked_lasso_lars_path(x, d, alphas, m)
    assert path.shape == (2, 60, 50)
    for a, codes in zip(alphas, path):
        ref = lasso_lars_loop(x.numpy(), d.numpy(), a, m.numpy())
        np.testing.assert_allclose(codes.numpy(), ref, atol=1e-5)
        torch.testing.assert_close(codes[:20], lasso_lars(x[:20], d, a), atol=1e-10, rtol=0)
    assert (path[:, 20:25] == 0).all()


def test_one_counted_warning_for_fully_and_partly_observed_samples():
    import warnings

    from dlsr_torch.errors import NumericalWarning

    x, d = standardized(50, 16, 23), unit_dictionary(40, 16, 24)
    m = random_mask(50, 16, 0.7, 25)
    m[:10] = True  # these go through the shared Gram, the rest through the per-sample one
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        masked_lasso_lars(x, d, 0.01, m, max_iter=2)
    ours = [w for w in caught if issubclass(w.category, NumericalWarning)]
    assert len(ours) == 1 and "50 samples reached max_iter=2" in str(ours[0].message)
