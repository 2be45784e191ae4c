"""The Table 1 coder interface and each learner's natural coder (Trottier et al. 2017)."""

import pytest
import torch

from dlsr_torch.coding import kmeans_triangle, lasso_lars, masked_lasso_lars, masked_omp, omp, soft_threshold
from dlsr_torch.coding.natural import Coder, make_coder, natural_coder_spec, resolve_coder
from dlsr_torch.errors import ConfigError


@pytest.mark.parametrize(
    "learner,name,param",
    [("odl0", "omp", ("n_nonzero_coefs", 7)), ("odl1", "lars", ("alpha", 0.3)), ("gsvq", "omp", ("n_nonzero_coefs", 1)),
     ("r", "st", ("tau", 0.0)), ("rp", "st", ("tau", 0.0)), ("nkm", "kmt", None)],
)
def test_natural_coders(learner, name, param):
    spec = natural_coder_spec(learner, alpha=0.3, n_nonzero_coefs=7)
    assert spec.name == name
    if param is not None:
        assert getattr(spec, param[0]) == param[1]
    assert resolve_coder("n", learner, alpha=0.3, n_nonzero_coefs=7) == spec


def test_coder_module_calls_the_functions():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20, 12, generator=g, dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(16, 12, generator=g, dtype=torch.float64), dim=1)
    mask = torch.rand(20, 12, generator=g) > 0.2
    torch.testing.assert_close(Coder("omp", n_nonzero_coefs=3)(x, d), omp(x, d, 3))
    torch.testing.assert_close(Coder("lars", alpha=0.2)(x, d), lasso_lars(x, d, 0.2))
    torch.testing.assert_close(Coder("st", tau=0.1)(x, d), soft_threshold(x, d, 0.1))
    torch.testing.assert_close(Coder("kmt")(x, d), kmeans_triangle(x, d))
    torch.testing.assert_close(Coder("momp", n_nonzero_coefs=2)(x, d, mask), masked_omp(x, d, 2, mask))
    torch.testing.assert_close(Coder("mlars", alpha=0.2)(x, d, mask), masked_lasso_lars(x, d, 0.2, mask))
    # a masked coder without a mask sees every entry
    torch.testing.assert_close(Coder("momp", n_nonzero_coefs=2)(x, d), omp(x, d, 2))
    assert Coder("momp").uses_mask and not Coder("omp").uses_mask
    assert "alpha=0.2" in repr(make_coder("lars", alpha=0.2))


def test_errors():
    with pytest.raises(ConfigError, match="unknown coder 'fista'"):
        resolve_coder("fista", "nkm")
    with pytest.raises(ConfigError, match="unknown learner 'pca'"):
        natural_coder_spec("pca")
    with pytest.raises(ConfigError, match="alpha"):
        Coder("lars", alpha=0.0)
    with pytest.raises(ConfigError, match="n_nonzero_coefs"):
        Coder("omp", n_nonzero_coefs=0)
    with pytest.raises(ConfigError, match="tau"):
        Coder("st", tau=-1.0)
    with pytest.raises(ConfigError, match="resolve 'n'"):
        Coder("n")
