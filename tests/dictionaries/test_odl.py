import warnings

import numpy as np
import pytest
import torch

from dlsr_torch.dictionaries import ODL0, ODL1, OnlineDictionaryLearning, odl_beta, odl_dictionary_update, odl_step
from dlsr_torch.errors import ConfigError, NotFittedError, NumericalWarning, ShapeError
from tests._reference import odl_step as ref
from tests.dictionaries._helpers import match_abs_cosine, soft_codes


def _data(n=256, p=10, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, p, generator=g, dtype=dtype)


@pytest.mark.parametrize("rho", [None, 2.0])
def test_steps_equal_paper_transcription(rho):
    x = _data()
    d0 = torch.nn.functional.normalize(_data(6, 10, seed=1), dim=1)
    k, p = d0.shape
    A, B, d = torch.zeros(k, k, dtype=torch.float64), torch.zeros(k, p, dtype=torch.float64), d0
    An, Bn, Dn = np.zeros((k, k)), np.zeros((p, k)), d0.numpy().T.copy()
    for t, batch in enumerate(x.split(32), start=1):
        c = soft_codes(batch, d)
        d, A, B, dead = odl_step(batch, c, d, A, B, t, rho=rho)
        Dn, An, Bn = ref.odl_step(batch.numpy(), c.numpy(), Dn, An, Bn, t, rho=rho)
        assert not dead.any()
        np.testing.assert_allclose(d.numpy(), Dn.T, atol=1e-10)
        np.testing.assert_allclose(A.numpy(), An, atol=1e-12)
        np.testing.assert_allclose(B.numpy(), Bn.T, atol=1e-12)
    assert odl_beta(1, 32) == pytest.approx(ref.beta(1, 32)) and odl_beta(40, 32) == pytest.approx(ref.beta(40, 32))


def test_learner_equals_odl_step():
    x = _data()
    d0 = torch.nn.functional.normalize(_data(6, 10, seed=1), dim=1)
    m = OnlineDictionaryLearning(6, dict_init=d0, code_fn=soft_codes, batch_size=64, shuffle=False).fit(x)
    A, B, d = torch.zeros(6, 6, dtype=torch.float64), torch.zeros(6, 10, dtype=torch.float64), d0
    for t, batch in enumerate(x.split(64), start=1):
        d, A, B, _ = odl_step(batch, soft_codes(batch, d), d, A, B, t)
    torch.testing.assert_close(m.components_, d)
    torch.testing.assert_close(m.A_, A)
    assert int(m.n_steps_) == 4


def _planted(n=1500, p=12, k=8, s=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(k, p, generator=g, dtype=torch.float64), dim=1)
    codes = torch.zeros(n, k, dtype=torch.float64)
    idx = torch.stack([torch.randperm(k, generator=g)[:s] for _ in range(n)])
    codes.scatter_(1, idx, torch.randn(n, s, generator=g, dtype=torch.float64).sign() * (1 + torch.rand(n, s, generator=g, dtype=torch.float64)))
    return codes @ d, d


def test_odl0_recovers_planted_dictionary():
    x, d = _planted()
    m = ODL0(8, n_nonzero_coefs=2, batch_size=16, max_iter=4, seed=0).fit(x)
    cos = match_abs_cosine(m.components_, d)
    assert np.median(cos) > 0.98 and cos.min() > 0.8
    torch.testing.assert_close(m.components_.norm(dim=1), torch.ones(8, dtype=torch.float64))


def test_odl1_reconstruction_decreases_and_dtypes():
    x, d = _planted(n=256)
    m32 = ODL1(8, alpha=0.05, batch_size=64, max_iter=2, seed=0).fit(x.float())
    assert m32.components_.dtype == torch.float32
    m = ODL1(8, alpha=0.05, batch_size=64, max_iter=2, seed=0).fit(x)
    init = ODL1(8, alpha=0.05, batch_size=256, max_steps=1, seed=0)
    init._initialise(x)
    err = lambda dd: float(((x - m.codes(x, dd) @ dd) ** 2).sum())
    assert err(m.components_) < 0.5 * err(init.components_)
    torch.testing.assert_close(m32.components_.double(), m.components_, atol=1e-2, rtol=1e-2)


def test_streaming_iterable_and_partial_fit():
    x = _data()
    d0 = torch.nn.functional.normalize(_data(6, 10, seed=1), dim=1)
    a = OnlineDictionaryLearning(6, dict_init=d0, code_fn=soft_codes, batch_size=64, shuffle=False).fit(x)
    b = OnlineDictionaryLearning(6, dict_init=d0, code_fn=soft_codes).fit(iter(x.split(64)))
    c = OnlineDictionaryLearning(6, dict_init=d0, code_fn=soft_codes)
    for batch in x.split(64):
        c.partial_fit(batch)
    torch.testing.assert_close(a.components_, b.components_)
    torch.testing.assert_close(a.components_, c.components_)


def test_dead_atoms_redrawn_with_warning():
    x = _data()
    x[:, 5:] = 0.0  # data lives in the first 5 coordinates
    d0 = torch.nn.functional.normalize(_data(4, 10, seed=1), dim=1)
    d0[3] = 0.0
    d0[3, 9] = 1.0  # an atom orthogonal to every sample: never used, A_33 = 0
    m = OnlineDictionaryLearning(4, dict_init=d0, code_fn=soft_codes)
    with pytest.warns(NumericalWarning, match="1 dead atoms"):
        m.partial_fit(x[:64])
    assert int(m.n_redrawn_) == 1 and m.components_[3, 5:].abs().max() == 0


def test_update_function_leaves_dead_atoms():
    d = torch.nn.functional.normalize(_data(3, 5), dim=1)
    A = torch.diag(torch.tensor([1.0, 0.0, 2.0], dtype=torch.float64))
    new, dead = odl_dictionary_update(d, A, torch.randn(3, 5, dtype=torch.float64))
    assert dead.tolist() == [False, True, False] and torch.equal(new[1], d[1])


def test_state_dict_and_repr():
    x = _data()
    m = ODL1(6, code_fn=soft_codes, batch_size=64).fit(x)
    m2 = ODL1(6, code_fn=soft_codes)
    m2.load_state_dict(m.state_dict())
    torch.testing.assert_close(m2.components_, m.components_)
    m2.partial_fit(x[:64])  # resumes streaming from the loaded statistics
    assert int(m2.n_steps_) == int(m.n_steps_) + 1
    assert "sparsity='l1'" in repr(m) and "n_nonzero_coefs=5" in repr(ODL0(6))


def test_seeded_not_global():
    x = _data()
    a = ODL1(6, code_fn=soft_codes, batch_size=64, seed=3).fit(x).components_
    torch.manual_seed(123)
    b = ODL1(6, code_fn=soft_codes, batch_size=64, seed=torch.Generator().manual_seed(3)).fit(x).components_
    c = ODL1(6, code_fn=soft_codes, batch_size=64, seed=4).fit(x).components_
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_errors():
    with pytest.raises(NotFittedError, match="not fitted"):
        ODL1(4).codes(torch.randn(3, 5))
    with pytest.raises(ConfigError, match="n_components"):
        ODL1(0)
    with pytest.raises(ConfigError, match="sparsity"):
        OnlineDictionaryLearning(4, sparsity="l2")
    with pytest.raises(ConfigError, match="alpha"):
        ODL1(4, alpha=0.0)
    with pytest.raises(ConfigError, match="n_nonzero_coefs"):
        ODL0(4, n_nonzero_coefs=0)
    with pytest.raises(ConfigError, match="batch_size"):
        ODL1(4, batch_size=0)
    with pytest.raises(ConfigError, match="rho"):
        ODL1(4, rho=-1.0)
    with pytest.raises(ConfigError, match="seed"):
        ODL1(4, seed="a")
    with pytest.raises(ShapeError, match="dict_init"):
        ODL1(4, dict_init=torch.randn(3, 5))
    m = ODL1(4, code_fn=soft_codes).fit(torch.randn(40, 5))
    with pytest.raises(ShapeError, match="P=6"):
        m.partial_fit(torch.randn(8, 6))
    with pytest.raises(ShapeError, match=r"\(N, P\)"):
        m.partial_fit(torch.randn(8))
    with pytest.raises(TypeError, match="iterable"):
        ODL1(4).fit(3)
