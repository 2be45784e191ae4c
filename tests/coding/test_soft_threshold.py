"""Soft threshold against its closed form computed naively."""

from __future__ import annotations

import pytest
import torch

from dlsr_torch.coding import SoftThreshold, soft_threshold
from dlsr_torch.errors import ConfigError, DTypeError, ShapeError
from tests._reference.omp_loop import random_problem


def _naive(x, d, tau):
    z = torch.stack([torch.stack([(xi * dk).sum() for dk in d]) for xi in x])
    return torch.sign(z) * torch.clamp(z.abs() - tau, min=0)


@pytest.mark.parametrize("tau", [0.0, 0.5, 2.0])
def test_matches_closed_form(tau):
    x, d = random_problem(n=12, p=16, k=20)
    out = soft_threshold(x, d, tau)
    assert out.shape == (12, 20) and out.dtype == torch.float64
    torch.testing.assert_close(out, _naive(x, d, tau), atol=1e-12, rtol=0)


def test_zero_tau_is_linear_code_and_large_tau_is_zero():
    x, d = random_problem()
    torch.testing.assert_close(soft_threshold(x, d, 0.0), x @ d.T)
    assert (soft_threshold(x, d, 1e6) == 0).all()


def test_module_equals_function():
    x, d = random_problem()
    module = SoftThreshold(0.5)
    torch.testing.assert_close(module(x, d), soft_threshold(x, d, 0.5))
    assert "tau=0.5" in repr(module)


def test_float32_agrees_with_float64():
    x, d = random_problem()
    out32 = soft_threshold(x.float(), d.float(), 0.5)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), soft_threshold(x, d, 0.5), atol=1e-5, rtol=0)


def test_errors():
    x, d = random_problem()
    with pytest.raises(ConfigError, match="tau must be a finite float >= 0"):
        soft_threshold(x, d, -0.1)
    with pytest.raises(ConfigError, match="tau must be"):
        soft_threshold(x, d, float("nan"))
    with pytest.raises(ConfigError, match="tau must be"):
        SoftThreshold(-1.0)
    with pytest.raises(ShapeError, match="P differs"):
        soft_threshold(x, d.T.contiguous(), 0.5)
    with pytest.raises(DTypeError, match="x must be float32 or float64"):
        soft_threshold(x.long(), d, 0.5)
