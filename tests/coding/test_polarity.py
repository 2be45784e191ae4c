"""Polarity split shapes and values."""

from __future__ import annotations

import pytest
import torch

from dlsr_torch.coding import PolaritySplit, polarity_split
from dlsr_torch.errors import ConfigError, DTypeError


def test_codes_layout():
    w = torch.tensor([[1.5, -2.0, 0.0]], dtype=torch.float64)
    out = polarity_split(w)
    torch.testing.assert_close(out, torch.tensor([[1.5, 0.0, 0.0, 0.0, 2.0, 0.0]], dtype=torch.float64))


def test_maps_layout_and_reconstruction():
    w = torch.randn(2, 5, 3, 4)
    out = polarity_split(w, dim=1)
    assert out.shape == (2, 10, 3, 4) and out.dtype == torch.float32
    assert (out >= 0).all()
    torch.testing.assert_close(out[:, :5] - out[:, 5:], w)
    torch.testing.assert_close(polarity_split(w, dim=-3), out)


def test_module_equals_function():
    w = torch.randn(4, 6, dtype=torch.float64)
    module = PolaritySplit(dim=1)
    torch.testing.assert_close(module(w), polarity_split(w, 1))
    assert "dim=1" in repr(module)


def test_float32_agrees_with_float64():
    w = torch.randn(4, 6, dtype=torch.float64)
    torch.testing.assert_close(polarity_split(w.float()).double(), polarity_split(w))


def test_errors():
    with pytest.raises(ConfigError, match=r"dim must be an int in \[-2, 2\)"):
        polarity_split(torch.randn(3, 4), dim=2)
    with pytest.raises(DTypeError, match="codes must be float32 or float64"):
        polarity_split(torch.ones(3, 4, dtype=torch.int64))
    with pytest.raises(TypeError, match="codes must be a torch.Tensor"):
        polarity_split([[1.0]])
    with pytest.raises(ConfigError, match="dim must be an int"):
        PolaritySplit(dim=1.0)
