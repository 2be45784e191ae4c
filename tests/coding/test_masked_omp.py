"""Masked OMP against the per-sample reference coded on the observed entries."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dlsr_torch._linalg import using_float32_matmul
from dlsr_torch.coding import MaskedOMP, masked_omp, omp
from dlsr_torch.errors import ConfigError, DTypeError, NumericalWarning, ShapeError
from tests._reference.omp_loop import masked_omp_loop, random_problem
from tests.conftest import needs_onednn


def _mask(n, p, keep=0.7, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, p, generator=g) < keep


@pytest.mark.parametrize("gamma", [1, 4, 8])
def test_matches_restricted_reference(gamma):
    x, d = random_problem(n=30, p=40, k=60)
    mask = _mask(30, 40)
    ref = masked_omp_loop(x.numpy(), d.numpy(), gamma, mask.numpy())
    np.testing.assert_allclose(masked_omp(x, d, gamma, mask).numpy(), ref, atol=1e-8)


def test_full_mask_is_plain_omp():
    x, d = random_problem()
    mask = torch.ones_like(x, dtype=torch.bool)
    torch.testing.assert_close(masked_omp(x, d, 5, mask), omp(x, d, 5), atol=1e-12, rtol=0)


def test_masked_values_are_ignored_even_nan():
    x, d = random_problem(n=20)
    mask = _mask(20, 32, seed=1)
    dirty = torch.where(mask, x, torch.full_like(x, float("nan")))
    torch.testing.assert_close(masked_omp(dirty, d, 4, mask), masked_omp(x, d, 4, mask))
    assert torch.isfinite(masked_omp(dirty, d, 4, mask)).all()


def test_fully_masked_sample_gets_zero_code_and_few_observed_entries_stop():
    x, d = random_problem(n=6, p=32, k=60)
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[1] = False
    mask[2, 2:] = False  # two observed entries: at most two independent restricted atoms
    # Two atoms already fit the two observed entries exactly: the zero-residual stop, no warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        codes = masked_omp(x, d, 4, mask)
    assert (codes[1] == 0).all()
    assert (codes[2] != 0).sum() <= 2 and torch.isfinite(codes).all()
    restricted = (codes[2] @ d)[:2]
    torch.testing.assert_close(restricted, x[2, :2], atol=1e-8, rtol=0)


def test_chunking_does_not_change_codes():
    x, d = random_problem(n=23)
    mask = _mask(23, 32, seed=2)
    torch.testing.assert_close(masked_omp(x, d, 5, mask, chunk_size=4), masked_omp(x, d, 5, mask), atol=1e-12, rtol=0)


def test_module_equals_function():
    x, d = random_problem()
    mask = _mask(40, 32)
    module = MaskedOMP(3)
    torch.testing.assert_close(module(x, d, mask), masked_omp(x, d, 3, mask))
    assert "n_nonzero_coefs=3" in repr(module)


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_float32_agrees_with_float64(backend):
    """On either float32 product backend (the masked Gram rows go through dlsr_torch._linalg)."""
    x, d = random_problem(n=30, p=64, k=100)
    mask = _mask(30, 64, keep=0.8)
    c64 = masked_omp(x, d, 4, mask)
    with using_float32_matmul(backend):
        c32 = masked_omp(x.float(), d.float(), 4, mask)
    assert c32.dtype == torch.float32
    torch.testing.assert_close(c32.double(), c64, atol=1e-4, rtol=0)


def test_errors():
    x, d = random_problem()
    mask = _mask(40, 32)
    with pytest.raises(ShapeError, match="mask must have the shape of x"):
        masked_omp(x, d, 3, mask[:10])
    with pytest.raises(DTypeError, match="mask must be a bool tensor"):
        masked_omp(x, d, 3, mask.float())
    with pytest.raises(ShapeError, match="P differs"):
        masked_omp(x, d[:, :20], 3, mask)
    with pytest.raises(DTypeError, match="x must be float32 or float64"):
        masked_omp(x.int(), d, 3, mask)
    with pytest.raises(ConfigError, match="exceeds the patch length"):
        masked_omp(x, d, 33, mask)
    bad = x.clone()
    bad[~mask] = 0
    bad[mask.nonzero()[0, 0], mask.nonzero()[0, 1]] = float("inf")
    with pytest.raises(ValueError, match="x has 1 NaN/inf"):
        masked_omp(bad, d, 3, mask)
    with pytest.raises(ConfigError, match="positive int"):
        MaskedOMP(-1)
