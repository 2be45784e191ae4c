"""FeatureScaler: statistics against scikit-learn's StandardScaler, constant features, state."""

from __future__ import annotations

import pytest
import torch

from dlsr_torch.errors import DTypeError, NotFittedError, ShapeError
from dlsr_torch.heads import FeatureScaler, feature_stats, standardize


def _features(n=50, f=6, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, f, generator=g, dtype=dtype) * torch.arange(1, f + 1, dtype=dtype) + 3.0


def test_smoke_shapes_and_standardized_moments():
    x = _features()
    scaler = FeatureScaler().fit(x)
    assert scaler.mean_.shape == (6,) and scaler.scale_.shape == (6,)
    z = scaler.transform(x)
    assert z.shape == x.shape and z.dtype == x.dtype
    torch.testing.assert_close(z.mean(0), torch.zeros(6, dtype=x.dtype), atol=1e-12, rtol=0)
    torch.testing.assert_close(z.std(0, correction=0), torch.ones(6, dtype=x.dtype))
    assert scaler.n_features_in_ == 6
    assert "n_features=6" in repr(scaler)


def test_matches_sklearn_standard_scaler():
    preprocessing = pytest.importorskip("sklearn.preprocessing")
    x = _features(n=80, f=9, seed=3)
    ref = preprocessing.StandardScaler().fit(x.numpy())
    scaler = FeatureScaler().fit(x)
    torch.testing.assert_close(scaler.mean_, torch.from_numpy(ref.mean_))
    torch.testing.assert_close(scaler.scale_, torch.from_numpy(ref.scale_))
    x_new = _features(n=7, f=9, seed=4)
    torch.testing.assert_close(scaler.transform(x_new), torch.from_numpy(ref.transform(x_new.numpy())))


def test_constant_feature_gets_scale_one():
    x = _features()
    x[:, 2] = 5.0  # constant
    x[:, 4] = 0.0  # all-zero, like a dead atom's pooled feature
    scaler = FeatureScaler().fit(x)
    assert scaler.scale_[2] == 1.0 and scaler.scale_[4] == 1.0
    z = scaler.transform(x)
    assert torch.isfinite(z).all()
    assert torch.all(z[:, 2].abs() < 1e-12) and torch.all(z[:, 4] == 0)
    # Non-constant features keep their population std.
    assert scaler.scale_[0] == pytest.approx(float(x[:, 0].std(correction=0)))


def test_module_equals_functions_and_forward():
    x = _features()
    scaler = FeatureScaler().fit(x)
    mean, scale = feature_stats(x)
    torch.testing.assert_close(scaler.mean_, mean, rtol=0, atol=0)
    torch.testing.assert_close(scaler.scale_, scale, rtol=0, atol=0)
    torch.testing.assert_close(scaler(x), standardize(x, mean, scale), rtol=0, atol=0)
    torch.testing.assert_close(FeatureScaler().fit_transform(x), scaler.transform(x), rtol=0, atol=0)


def test_float32_matches_float64():
    x64 = _features()
    x32 = x64.float()
    s32 = FeatureScaler().fit(x32)
    assert s32.mean_.dtype == torch.float32 and s32.transform(x32).dtype == torch.float32
    s64 = FeatureScaler().fit(x64)
    torch.testing.assert_close(s32.transform(x32).double(), s64.transform(x64), atol=1e-5, rtol=1e-5)


def test_state_dict_round_trip_into_unfitted():
    x = _features()
    fitted = FeatureScaler().fit(x)
    state = fitted.state_dict()
    assert set(state) == {"mean_", "scale_"}
    fresh = FeatureScaler()
    fresh.load_state_dict(state)
    assert fresh.is_fitted
    torch.testing.assert_close(fresh.transform(x), fitted.transform(x), rtol=0, atol=0)


def test_not_fitted():
    with pytest.raises(NotFittedError, match="not fitted"):
        FeatureScaler().transform(torch.zeros(2, 3))
    assert "unfitted" in repr(FeatureScaler())


def test_errors():
    scaler = FeatureScaler()
    with pytest.raises(ShapeError, match="x must have shape"):
        scaler.fit(torch.zeros(5))
    with pytest.raises(ShapeError, match="N >= 1"):
        scaler.fit(torch.zeros(0, 3))
    with pytest.raises(DTypeError, match="float32 or float64"):
        scaler.fit(torch.zeros(4, 3, dtype=torch.int64))
    bad = _features()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf in 1 of 50 rows"):
        scaler.fit(bad)
    scaler.fit(_features())
    with pytest.raises(ShapeError, match="axis 1 is 5, expected 6"):
        scaler.transform(torch.zeros(2, 5, dtype=torch.float64))
    with pytest.raises(DTypeError, match="float32 or float64"):
        scaler.transform(torch.zeros(2, 6, dtype=torch.int32))
