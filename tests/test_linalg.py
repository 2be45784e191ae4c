"""The float32 product's backends (dlsr_torch._linalg): the same values as F.linear on both,
the choice ("auto" by timing, fixed by name or $DLSR_FLOAT32_MATMUL), and the paths that must
stay on F.linear (float64, gradients)."""

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch import _linalg
from dlsr_torch._linalg import float32_matmul, linear, set_float32_matmul
from dlsr_torch.errors import ConfigError
from tests.conftest import needs_onednn


@pytest.fixture(autouse=True)
def _restore(monkeypatch):
    monkeypatch.delenv("DLSR_FLOAT32_MATMUL", raising=False)
    saved = dict(_linalg._STATE, resolved=dict(_linalg._STATE["resolved"]))
    yield
    _linalg._STATE.clear()
    _linalg._STATE.update(saved)


def _data(n=300, p=40, k=70, dtype=torch.float32):
    g = torch.Generator().manual_seed(1)
    base = torch.randn(n, p + 5, generator=g, dtype=dtype)
    return base[:, 5:], torch.randn(k, p, generator=g, dtype=dtype), torch.randn(k, generator=g, dtype=dtype)


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_linear_equals_f_linear_on_each_backend(backend):
    set_float32_matmul(backend)
    assert float32_matmul() == backend
    x, w, b = _data()
    assert not x.is_contiguous()  # a column slice, as the fast detector's norm blocks read
    for bias in (b, None):
        got = linear(x, w, bias)
        assert got.shape == (300, 70) and got.dtype == torch.float32
        torch.testing.assert_close(got, F.linear(x, w, bias), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(linear(x, w.T.contiguous().T, b), F.linear(x, w, b), rtol=1e-5, atol=1e-4)  # a strided weight
    assert linear(x[:0], w, b).shape == (0, 70)


@needs_onednn
def test_float64_and_gradients_stay_on_f_linear(monkeypatch):
    set_float32_matmul("onednn")
    called = []
    monkeypatch.setattr(_linalg, "_onednn_linear", lambda *a: called.append(1) or F.linear(*a))
    x, w, b = _data(dtype=torch.float64)
    assert torch.equal(linear(x, w, b), F.linear(x, w, b)) and not called
    x, w, b = _data()
    xg = x.clone().requires_grad_(True)
    out = linear(xg, w, b)
    out.sum().backward()  # F.linear's autograd
    torch.testing.assert_close(xg.grad, w.sum(0).expand_as(x))
    assert not called
    with torch.no_grad():
        linear(xg, w, b)
    linear(x, w, b)
    assert len(called) == 2  # no autograd needed: oneDNN


def test_auto_times_once_per_thread_count(monkeypatch):
    calls = []
    monkeypatch.setattr(_linalg, "onednn_available", lambda: True)
    monkeypatch.setattr(_linalg, "_speedup", lambda: calls.append(1) or 2.0)
    _linalg._STATE.update(setting=None, resolved={})
    assert float32_matmul() == "onednn" and float32_matmul() == "onednn" and calls == [1]
    monkeypatch.setattr(_linalg, "_speedup", lambda: 1.05)  # within the noise: the BLAS call stays
    _linalg._STATE["resolved"] = {}
    assert float32_matmul() == "aten"
    monkeypatch.setattr(_linalg, "onednn_available", lambda: False)
    _linalg._STATE["resolved"] = {}
    assert float32_matmul() == "aten"


def test_backend_names_are_checked(monkeypatch):
    with pytest.raises(ConfigError, match="one of"):
        set_float32_matmul("mkl")
    monkeypatch.setenv("DLSR_FLOAT32_MATMUL", "fast")
    with pytest.raises(ConfigError, match=r"\$DLSR_FLOAT32_MATMUL.*'fast'"):
        float32_matmul()
    monkeypatch.setenv("DLSR_FLOAT32_MATMUL", "aten")
    assert float32_matmul() == "aten"
    set_float32_matmul(None)
    assert float32_matmul() == "aten"
    monkeypatch.setattr(_linalg, "onednn_available", lambda: False)
    with pytest.raises(ConfigError, match="no oneDNN"):
        set_float32_matmul("onednn")


@needs_onednn
def test_speedup_measures_both():
    assert _linalg._speedup(n=256, p=32, k=64, repeats=1) > 0


def test_using_float32_matmul_restores_the_previous_setting():
    from dlsr_torch._linalg import using_float32_matmul

    set_float32_matmul(None)
    with using_float32_matmul("aten"):
        assert float32_matmul() == "aten"
    assert _linalg._STATE["setting"] is None  # back to $DLSR_FLOAT32_MATMUL / auto, not a fixed name
    set_float32_matmul("aten")
    with pytest.raises(RuntimeError, match="inside"):
        with using_float32_matmul("auto"):
            raise RuntimeError("inside")
    assert _linalg._STATE["setting"] == "aten"
    with pytest.raises(ConfigError, match="one of"):
        with using_float32_matmul("mkl"):
            pass
    assert _linalg._STATE["setting"] == "aten"
