import numpy as np
import pytest
import torch

from dlsr_torch._linalg import using_float32_matmul
from dlsr_torch.dictionaries import NormalizedKMeans, kmeans_assign, kmeans_plusplus
from dlsr_torch.errors import ConfigError, NotFittedError, NumericalWarning, ShapeError
from tests.conftest import needs_onednn
from tests.dictionaries._helpers import match_distance, planted_clusters


def test_matches_sklearn_on_planted_clusters():
    sk = pytest.importorskip("sklearn.cluster")
    x, centers = planted_clusters()
    m = NormalizedKMeans(5, init="k-means++", seed=0).fit(x)
    ref = sk.KMeans(5, n_init=10, random_state=0).fit(x.numpy())
    assert match_distance(m.cluster_centers_, torch.tensor(ref.cluster_centers_)).max() < 1e-8
    assert float(m.inertia_) == pytest.approx(ref.inertia_, rel=1e-10)
    assert match_distance(m.cluster_centers_, centers).max() < 0.3
    torch.testing.assert_close(m.components_, torch.nn.functional.normalize(m.cluster_centers_, dim=1))


def test_same_lloyd_as_sklearn_from_same_init():
    sk = pytest.importorskip("sklearn.cluster")
    x, _ = planted_clusters(k=8, sep=1.5)
    init = x[:8].clone()
    m = NormalizedKMeans(8, init=init, max_iter=300, tol=0.0).fit(x)
    ref = sk.KMeans(8, init=init.numpy(), n_init=1, max_iter=300, tol=0.0, algorithm="lloyd").fit(x.numpy())
    np.testing.assert_allclose(m.cluster_centers_.numpy(), ref.cluster_centers_, atol=1e-8)


def test_lloyd_pass_equals_numpy():
    x, _ = planted_clusters(sep=1.0)
    init = x[:5].clone()
    m = NormalizedKMeans(5, init=init, max_iter=1, batch_size=100).fit(x)
    d = ((x.numpy()[:, None] - init.numpy()[None]) ** 2).sum(-1)
    lab = d.argmin(1)
    ref = np.stack([x.numpy()[lab == j].mean(0) for j in range(5)])
    np.testing.assert_allclose(m.cluster_centers_.numpy(), ref, atol=1e-12)
    labels, dist = kmeans_assign(x, init)
    assert np.array_equal(labels.numpy(), lab) and np.allclose(dist.numpy(), d.min(1))


def test_streaming_equals_tensor_with_data_init():
    x, _ = planted_clusters(k=6, sep=2.0)
    a = NormalizedKMeans(6, init="data", seed=3, batch_size=256).fit(x)
    b = NormalizedKMeans(6, init="data", seed=3).fit([c for c in x.split(97)])
    torch.testing.assert_close(a.cluster_centers_, b.cluster_centers_, atol=1e-10, rtol=0)
    assert int(a.n_iter_) == int(b.n_iter_)


def test_one_shot_iterator_and_partial_fit_minibatch():
    x, centers = planted_clusters()
    m = NormalizedKMeans(5, init="k-means++", seed=0).fit(iter(x.split(300)))
    assert match_distance(m.cluster_centers_, centers).max() < 0.5
    p = NormalizedKMeans(5, init="k-means++", seed=0)
    for batch in x.split(300):
        p.partial_fit(batch)
    torch.testing.assert_close(p.cluster_centers_, m.cluster_centers_)
    assert int(p.counts_.sum()) == 1500


def test_empty_cluster_redrawn_with_warning():
    x, _ = planted_clusters()
    init = x[:5].clone()
    init[4] = 1e6  # no sample is ever nearest
    with pytest.warns(NumericalWarning, match="1 empty clusters"):
        m = NormalizedKMeans(5, init=init, max_iter=3).fit(x)
    assert m.cluster_centers_.abs().max() < 1e3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_predict_state_dict(dtype):
    x, _ = planted_clusters(dtype=dtype)
    m = NormalizedKMeans(5, seed=0).fit(x)
    assert m.components_.dtype == dtype and m.cluster_centers_.dtype == dtype
    labels = m.predict(x)
    assert labels.shape == (1500,) and labels.dtype == torch.int64
    m2 = NormalizedKMeans(5)
    m2.load_state_dict(m.state_dict())
    assert torch.equal(m2.predict(x), labels)
    if dtype == torch.float32:
        m64 = NormalizedKMeans(5, seed=0).fit(x.double())
        assert match_distance(m.cluster_centers_, m64.cluster_centers_).max() < 1e-4


def test_kmeans_plusplus_spreads_centres():
    x, centers = planted_clusters(sep=30.0)
    c = kmeans_plusplus(x, 5, torch.Generator().manual_seed(0))
    assert match_distance(c, centers).max() < 6.0  # one seed per planted cluster


def test_errors():
    with pytest.raises(NotFittedError, match="not fitted"):
        NormalizedKMeans(3).predict(torch.randn(4, 2))
    with pytest.raises(ConfigError, match="n_components"):
        NormalizedKMeans(-1)
    with pytest.raises(ConfigError, match="init"):
        NormalizedKMeans(3, init="random")
    with pytest.raises(ShapeError, match="init"):
        NormalizedKMeans(3, init=torch.randn(2, 4))
    with pytest.raises(ConfigError, match="max_iter"):
        NormalizedKMeans(3, max_iter=0)
    with pytest.raises(ConfigError, match="tol"):
        NormalizedKMeans(3, tol=-1.0)
    with pytest.raises(ConfigError, match="init_size"):
        NormalizedKMeans(3, init_size=2)
    with pytest.raises(ConfigError, match="at least n_components"):
        NormalizedKMeans(10, init="data").fit(torch.randn(5, 3))
    with pytest.raises(ConfigError, match="at least n_components"):
        NormalizedKMeans(10).partial_fit(torch.randn(5, 3))
    m = NormalizedKMeans(2).fit(torch.randn(20, 3))
    with pytest.raises(ShapeError, match="P=3"):
        m.predict(torch.randn(4, 2))
    from dlsr_torch.errors import DTypeError

    with pytest.raises(DTypeError, match="X"):
        NormalizedKMeans(2).fit(torch.zeros(20, 3, dtype=torch.int64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_pass_inertia_sums_and_counts_equal_numpy(dtype):
    x, _ = planted_clusters(sep=1.0, dtype=dtype)
    init = x[:5].clone()
    m = NormalizedKMeans(5, init=init, max_iter=1, batch_size=128).fit(x)
    xn, cn = x.double().numpy(), init.double().numpy()
    d = ((xn[:, None] - cn[None]) ** 2).sum(-1)
    lab = d.argmin(1)
    rel = 1e-5 if dtype == torch.float32 else 1e-12
    assert float(m.inertia_) == pytest.approx(d.min(1).sum(), rel=rel)
    np.testing.assert_array_equal(m.counts_.numpy(), np.bincount(lab, minlength=5))
    ref = np.stack([xn[lab == j].sum(0) for j in range(5)])
    np.testing.assert_allclose(m.sums_.numpy(), ref, rtol=rel, atol=rel * np.abs(ref).max())
    assert m.sums_.dtype == torch.float64


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_float32_assignment_on_each_matmul_backend(backend):
    """The float32 assignment product runs through ``dlsr_torch._linalg.linear`` (oneDNN where it
    is faster): on either backend, the float64 nearest centres (wherever the two nearest differ
    by more than float32 rounding) and squared distances, and one Lloyd pass's inertia."""
    x64, _ = planted_clusters(sep=1.0, n=3000)
    x, init = x64.float(), x64[:5].float()
    d = ((x64[:, None] - init.double()[None]) ** 2).sum(-1)
    two = d.topk(2, dim=1, largest=False).values
    clear = (two[:, 1] - two[:, 0]) > 1e-4 * two[:, 1]
    with using_float32_matmul(backend):
        labels, dist = kmeans_assign(x, init)
        m = NormalizedKMeans(5, init=init, max_iter=1, batch_size=512).fit(x)
    assert clear.float().mean() > 0.99
    assert torch.equal(labels[clear], d.argmin(1)[clear])
    torch.testing.assert_close(dist.double(), d.min(1).values, rtol=1e-5, atol=1e-4)
    assert float(m.inertia_) == pytest.approx(float(d.min(1).values.sum()), rel=1e-5)
