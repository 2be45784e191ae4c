"""K-means triangle against its closed form with explicit (N, K, P) distances."""

from __future__ import annotations

import pytest
import torch

from dlsr_torch.coding import KMeansTriangle, kmeans_triangle
from dlsr_torch.errors import DeviceError, DTypeError, ShapeError
from tests._reference.omp_loop import random_problem


def _naive(x, d):
    z = (x[:, None, :] - d[None, :, :]).square().sum(-1).sqrt()
    return torch.clamp(z.mean(dim=1, keepdim=True) - z, min=0)


def test_matches_closed_form():
    x, d = random_problem(n=25, p=16, k=30)
    out = kmeans_triangle(x, d)
    assert out.shape == (25, 30) and out.dtype == torch.float64
    torch.testing.assert_close(out, _naive(x, d), atol=1e-10, rtol=0)
    assert (out >= 0).all() and (out == 0).any()


def test_sample_on_an_atom_has_zero_distance_there():
    x, d = random_problem(n=3, p=16, k=30)
    x[0] = d[7]
    out = kmeans_triangle(x, d)
    z = (x[0] - d).norm(dim=1)
    torch.testing.assert_close(out[0, 7], z.mean(), atol=1e-6, rtol=0)
    assert torch.isfinite(out).all()


def test_module_equals_function():
    x, d = random_problem()
    torch.testing.assert_close(KMeansTriangle()(x, d), kmeans_triangle(x, d))


def test_float32_agrees_with_float64():
    x, d = random_problem()
    out32 = kmeans_triangle(x.float(), d.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), kmeans_triangle(x, d), atol=1e-4, rtol=0)


def test_errors():
    x, d = random_problem()
    with pytest.raises(ShapeError, match="P differs"):
        kmeans_triangle(x, d[:, :5])
    with pytest.raises(DTypeError, match="dictionary must be float32 or float64"):
        kmeans_triangle(x, d.int())
    with pytest.raises(DeviceError, match="on meta"):
        kmeans_triangle(x, d.to("meta"))
