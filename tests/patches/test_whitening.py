import numpy as np
import pytest
import torch

from dlsr_torch.errors import ConfigError, NotFittedError, ShapeError
from dlsr_torch.patches import ZCAWhitening, zca_whiten


def _correlated(n=4000, p=12, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(p, p, generator=g, dtype=dtype)
    return torch.randn(n, p, generator=g, dtype=dtype) @ mix + 3.0


def test_covariance_identity_small_eps():
    x = _correlated()
    zca = ZCAWhitening(eps=1e-8).fit(x)
    y = zca.transform(x)
    cov = np.cov(y.numpy(), rowvar=False, bias=True)
    np.testing.assert_allclose(cov, np.eye(12), atol=1e-6)
    np.testing.assert_allclose(y.mean(0).numpy(), 0, atol=1e-9)


def test_covariance_with_eps_matches_formula():
    x = _correlated()
    eps = 0.1
    y = ZCAWhitening(eps=eps).fit(x).transform(x)
    c = np.cov(x.numpy(), rowvar=False, bias=True)
    lam, u = np.linalg.eigh(c)
    expected = (u * (lam / (lam + eps))) @ u.T
    np.testing.assert_allclose(np.cov(y.numpy(), rowvar=False, bias=True), expected, atol=1e-9)
    # ZCA is symmetric: the whitening closest to the identity.
    w = ZCAWhitening(eps=eps).fit(x).whitening_
    torch.testing.assert_close(w, w.T)


def test_streaming_masked_inverse_state_dict():
    x = _correlated()
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[::7, 3] = False
    full = ZCAWhitening().fit(x[mask.all(1)])
    stream = ZCAWhitening()
    for i in range(0, len(x), 999):
        stream.partial_fit(x[i : i + 999], mask[i : i + 999])
    torch.testing.assert_close(stream.transform(x), full.transform(x))
    assert int(stream.count_) == int(mask.all(1).sum())
    torch.testing.assert_close(stream.inverse_transform(stream.transform(x)), x)
    fresh = ZCAWhitening()
    fresh.load_state_dict(stream.state_dict())
    torch.testing.assert_close(fresh(x), stream(x))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_and_function(dtype):
    x = _correlated(dtype=dtype)
    zca = ZCAWhitening().fit(x)
    y = zca(x)
    assert y.dtype == dtype
    torch.testing.assert_close(y, zca_whiten(x, zca.mean_.to(dtype), zca.whitening_.to(dtype)))
    if dtype == torch.float32:
        y64 = ZCAWhitening().fit(x.double()).transform(x.double())
        torch.testing.assert_close(y.double(), y64, atol=1e-4, rtol=1e-4)


def test_errors():
    zca = ZCAWhitening()
    with pytest.raises(NotFittedError, match="not fitted"):
        zca.transform(torch.randn(3, 4))
    with pytest.raises(NotFittedError, match="at least 2"):
        ZCAWhitening().fit(torch.randn(1, 4))
    zca.fit(torch.randn(50, 4))
    with pytest.raises(ShapeError, match="P=4"):
        zca.transform(torch.randn(3, 5))
    with pytest.raises(ShapeError, match="P=4"):
        zca.partial_fit(torch.randn(3, 5))
    with pytest.raises(ConfigError, match="eps"):
        ZCAWhitening(eps=-1)
    assert "eps=0.1" in repr(ZCAWhitening())


def test_eps_zero_on_singular_patches_is_refused_not_infinite():
    from dlsr_torch.errors import NumericalError

    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 6, generator=g, dtype=torch.float64)
    x = x - x.mean(dim=1, keepdim=True)  # every patch sums to 0 (patch_norm "center"): rank 5 of 6
    with pytest.raises(NumericalError, match=r"singular .* eps = 0.0: .* set eps > 0"):
        ZCAWhitening(eps=0.0).fit(x)
    w = ZCAWhitening(eps=0.1).fit(x).whitening_
    assert torch.isfinite(w).all()
    full = torch.randn(500, 6, generator=g, dtype=torch.float64)  # full rank: eps = 0 is plain ZCA
    y = ZCAWhitening(eps=0.0).fit(full).transform(full)
    torch.testing.assert_close(torch.cov(y.T, correction=0), torch.eye(6, dtype=torch.float64), atol=1e-10, rtol=0)


def test_nan_patches_refused_masked_ones_ignored_and_streamed_state_saved():
    """A NaN in a fully valid patch made linalg.eigh fail on an "ill-conditioned" matrix, not
    naming the NaN; a masked one is left out. A streamed whitening saved before its first
    transform (its matrices not yet computed) loads fitted."""
    x = _correlated()
    x[4, 1] = float("nan")
    with pytest.raises(ValueError, match=r"fully valid patches\) has 1 NaN/inf"):
        ZCAWhitening().fit(x)
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[4, 1] = False
    stream = ZCAWhitening().partial_fit(x, mask)
    fresh = ZCAWhitening()
    fresh.load_state_dict(stream.state_dict())
    torch.testing.assert_close(fresh.transform(x[5:]), ZCAWhitening().fit(x[mask.all(1)]).transform(x[5:]))
