import pytest
import torch

from dlsr_torch.dictionaries import LEARNERS, ODL1, GainShapeVQ, NormalizedKMeans, RandomPatches, RandomUniform, make_learner
from dlsr_torch.errors import ConfigError, ShapeError


def test_random_patches_are_normalized_training_rows():
    x = torch.randn(500, 7, dtype=torch.float64)
    x[::3] = 0.0  # zero patches are never drawn
    m = RandomPatches(20, seed=0).fit(x)
    rows = torch.nn.functional.normalize(x, dim=1)
    sim = m.components_ @ rows.T
    assert torch.allclose(sim.max(1).values, torch.ones(20, dtype=torch.float64))
    assert len(set(sim.argmax(1).tolist())) == 20  # without replacement
    chunked = RandomPatches(20, seed=0).fit(iter(x.split(41)))
    torch.testing.assert_close(chunked.components_, m.components_)
    assert not torch.allclose(RandomPatches(20, seed=1).fit(x).components_, m.components_)
    # batches smaller than K: the same draw, filled over several batches
    torch.testing.assert_close(RandomPatches(20, seed=0).fit(list(x.split(10))).components_, m.components_)
    torch.testing.assert_close(RandomPatches(20, seed=0, batch_size=10).fit(x).components_, m.components_)
    stream = RandomPatches(20, seed=0).partial_fit(x[:12])  # 8 non-zero rows so far: not fitted yet
    assert stream.components_.dim() != 2
    stream.partial_fit(x[12:])
    torch.testing.assert_close(stream.components_, m.components_)
    with pytest.raises(ConfigError, match="n_components=20 non-zero samples, got 14"):
        RandomPatches(20, seed=0).fit(x[:21])


def test_random_uniform():
    m = RandomUniform(30, 12, seed=0).fit()
    assert m.components_.shape == (30, 12) and m.components_.dtype == torch.float32
    torch.testing.assert_close(m.components_.norm(dim=1), torch.ones(30))
    torch.testing.assert_close(RandomUniform(30, seed=0).fit(torch.zeros(3, 12)).components_, m.components_)
    assert not torch.allclose(RandomUniform(30, 12, seed=1).fit().components_, m.components_)
    # U([-1, 1]) direction: raw draw recovered up to each row's scale
    raw = torch.rand(30, 12, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 1
    torch.testing.assert_close(m.components_, torch.nn.functional.normalize(raw, dim=1).float())


def test_registry():
    assert set(LEARNERS) == {"odl0", "odl1", "gsvq", "nkm", "rp", "r"}
    assert isinstance(make_learner("NKM", n_components=4), NormalizedKMeans)
    assert isinstance(make_learner("gsvq", n_components=4), GainShapeVQ)
    assert isinstance(make_learner("odl1", n_components=4, alpha=0.2), ODL1)
    x = torch.randn(64, 5)
    for name in LEARNERS:
        kw = {"code_fn": lambda a, d: a @ d.T} if name.startswith("odl") else {}
        d = make_learner(name, n_components=4, **kw).fit(x).components_
        assert d.shape == (4, 5)
        torch.testing.assert_close(d.norm(dim=1), torch.ones(4))


def test_errors():
    with pytest.raises(ConfigError, match="valid names: odl0, odl1, gsvq, nkm, rp, r"):
        make_learner("pca")
    with pytest.raises(ConfigError, match="n_features"):
        RandomUniform(3).fit()
    with pytest.raises(ConfigError, match="n_features"):
        RandomUniform(3, n_features=0)
    with pytest.raises(ShapeError, match="n_features=4"):
        RandomUniform(3, 4).fit(torch.randn(2, 5))
    with pytest.raises(ConfigError, match="at least n_components"):
        RandomPatches(10).fit(torch.randn(5, 3))
    with pytest.raises(ConfigError, match="batch_size"):
        RandomPatches(10, batch_size=0)


@pytest.mark.parametrize("name", sorted(LEARNERS))
def test_nan_or_inf_patches_are_refused(name):
    """One NaN in 2400 entries turned k-means centroids and RP atoms into NaN silently."""
    x = torch.randn(200, 12, generator=torch.Generator().manual_seed(0))
    x[5, 3] = float("nan")
    x[9, 0] = float("-inf")
    with pytest.raises(ValueError, match="X has 2 NaN/inf entries"):
        make_learner(name, n_components=6).fit(x)
