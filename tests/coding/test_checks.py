"""The coders' shared input checks (dlsr_torch.coding._checks)."""

import pytest
import torch

import dlsr_torch.coding as coding

_CODERS = {
    "omp": lambda x, d, m: coding.omp(x, d, 3),
    "masked_omp": lambda x, d, m: coding.masked_omp(x, d, 3, m),
    "lasso_lars": lambda x, d, m: coding.lasso_lars(x, d, 0.1),
    "lasso_lars_path": lambda x, d, m: coding.lasso_lars_path(x, d, [0.5, 0.1]),
    "masked_lasso_lars": lambda x, d, m: coding.masked_lasso_lars(x, d, 0.1, m),
    "masked_lasso_lars_path": lambda x, d, m: coding.masked_lasso_lars_path(x, d, [0.5, 0.1], m),
    "soft_threshold": lambda x, d, m: coding.soft_threshold(x, d, 0.1),
    "kmeans_triangle": lambda x, d, m: coding.kmeans_triangle(x, d),
}


@pytest.mark.parametrize("dtype,huge", [(torch.float32, 1e20), (torch.float64, 1e300)])
@pytest.mark.parametrize("name", sorted(_CODERS))
def test_coders_refuse_finite_values_whose_norms_overflow(name, dtype, huge):
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(12, 20, generator=g, dtype=dtype), dim=1)
    x = torch.randn(5, 20, generator=g, dtype=dtype)
    mask = torch.ones(5, 20, dtype=torch.bool)
    codes = _CODERS[name](x, d, mask)
    assert torch.isfinite(codes).all()
    x[2, 7] = huge  # finite, but its square overflows: before the check, inf/NaN codes came back
    with pytest.raises(ValueError, match=r"x has entries as large as .* squared row norms overflow"):
        _CODERS[name](x, d, mask)
    if name.startswith("masked"):  # an unobserved entry is never read, whatever it holds
        mask[2, 7] = False
        assert torch.isfinite(_CODERS[name](x, d, mask)).all()
