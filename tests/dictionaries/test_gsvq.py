import numpy as np
import pytest
import torch

from dlsr_torch._linalg import using_float32_matmul
from dlsr_torch.dictionaries import GainShapeVQ, gsvq_assign
from dlsr_torch.errors import ConfigError, NotFittedError, NumericalWarning
from tests.conftest import needs_onednn
from tests.dictionaries._helpers import match_abs_cosine


def _planted(n=2000, p=10, k=6, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(k, p, generator=g, dtype=dtype), dim=1)
    labels = torch.randint(0, k, (n,), generator=g)
    gains = torch.randn(n, generator=g, dtype=dtype) * 3  # random signs and sizes
    return gains[:, None] * d[labels] + 0.05 * torch.randn(n, p, generator=g, dtype=dtype), d


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_recovers_planted_directions(dtype):
    x, d = _planted(dtype=dtype)
    m = GainShapeVQ(6, seed=0).fit(x)
    assert m.components_.dtype == dtype
    assert match_abs_cosine(m.components_, d).min() > 0.99
    torch.testing.assert_close(m.components_.norm(dim=1), torch.ones(6, dtype=dtype))


def test_one_pass_equals_numpy_loop():
    x, _ = _planted(n=300)
    init = torch.nn.functional.normalize(x[:6].clone(), dim=1)
    m = GainShapeVQ(6, init=init, max_iter=1).fit(x)
    s = x.numpy() @ init.numpy().T
    ref = np.zeros((6, x.shape[1]))
    for i in range(len(x)):
        j = np.abs(s[i]).argmax()
        ref[j] += s[i, j] * x[i].numpy()
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(m.components_.numpy(), ref, atol=1e-12)
    labels, gains = gsvq_assign(x, init)
    assert np.array_equal(labels.numpy(), np.abs(s).argmax(1))


def test_streaming_and_empty_redraw():
    x, d = _planted()
    a = GainShapeVQ(6, init="data", seed=1).fit(x)
    b = GainShapeVQ(6, init="data", seed=1).fit(list(x.split(333)))
    torch.testing.assert_close(a.components_, b.components_, atol=1e-10, rtol=0)
    init = torch.nn.functional.normalize(x[:6].clone(), dim=1)
    init[5] = 0.0  # scores 0 for every sample: never chosen, empty
    with pytest.warns(NumericalWarning, match="empty clusters"):
        GainShapeVQ(6, init=init, max_iter=2).fit(x)
    p = GainShapeVQ(6, seed=0)
    for batch in x.split(500):
        p.partial_fit(batch)
    assert match_abs_cosine(p.components_, d).min() > 0.9


def test_errors():
    with pytest.raises(ConfigError, match="init"):
        GainShapeVQ(3, init="random")
    with pytest.raises(ConfigError, match="n_components"):
        GainShapeVQ(0)
    m = GainShapeVQ(3)
    assert m.components_.numel() == 0
    with pytest.raises(NotFittedError, match="not fitted"):
        m._check_fitted()


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_float32_assignment_on_each_matmul_backend(backend):
    """The float32 correlations run through ``dlsr_torch._linalg.linear`` (oneDNN where faster):
    on either backend, float64's atom of largest |correlation| (where the two largest differ by
    more than float32 rounding) and its signed gain."""
    x64, d64 = _planted(n=3000, p=40, k=30)
    s = x64 @ d64.T
    two = s.abs().topk(2, dim=1).values
    clear = (two[:, 0] - two[:, 1]) > 1e-4 * two[:, 0]
    with using_float32_matmul(backend):
        labels, gains = gsvq_assign(x64.float(), d64.float())
    assert clear.float().mean() > 0.99
    assert torch.equal(labels[clear], s.abs().argmax(1)[clear])
    torch.testing.assert_close(gains[clear].double(), s.gather(1, labels[:, None]).squeeze(1)[clear], rtol=1e-5, atol=1e-4)
