"""Standardization + ZCA + dictionary folded into convolutions, and the SVM into quadrant weights."""

import copy

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch.detection.folding import folded_affine, svm_quadrant_weights, whitened_conv, whitening_conv
from dlsr_torch.errors import NotFittedError
from dlsr_torch.patches import extract_patches
from dlsr_torch.pipeline import DLSRFeatures, GraspRecognizer, PipelineConfig

from tests.detection.conftest import TINY


@pytest.fixture(scope="module")
def crops(tiny_model):
    """Realistic raw channel values: random mixes of the standardizer's statistics."""
    g = torch.Generator().manual_seed(0)
    st = tiny_model.features.standardizer
    x = torch.randn(3, 8, 24, 24, generator=g, dtype=torch.float64)
    return x * st.std_[None, :, None, None] + st.mean_[None, :, None, None]


def _pipeline_patches(features, crops, mask=None):
    x, m = extract_patches(crops, mask, features.config.patch_size)
    z = features.standardizer.transform(x, m if mask is not None else None)
    return features.whitening.transform(z), m


def test_whitened_conv_equals_pipeline_float64(tiny_model, crops):
    feats = tiny_model.features
    conv = whitened_conv(feats, torch.float64)
    assert isinstance(conv, torch.nn.Conv2d) and conv.weight.shape == (16, 8, 6, 6) and not conv.weight.requires_grad
    out = conv(crops)  # (N, K, 19, 19)
    w, _ = _pipeline_patches(feats, crops)
    ref = w @ feats.dictionary.double().T  # (N, L, K), L row-major as unfold
    got = out.flatten(2).transpose(1, 2)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-5 * ref.abs().max().item())
    assert (got - ref).abs().max() < 1e-9


def test_masked_pixels_filled_with_mean_match_masked_standardization(tiny_model, crops):
    feats = tiny_model.features
    g = torch.Generator().manual_seed(1)
    mask = torch.rand(crops.shape[0], 24, 24, generator=g) > 0.3
    mu = feats.standardizer.mean_.double()
    filled = torch.where(mask[:, None], crops, mu[None, :, None, None])
    got = whitened_conv(feats, torch.float64)(filled).flatten(2).transpose(1, 2)
    w, _ = _pipeline_patches(feats, crops, mask)
    torch.testing.assert_close(got, w @ feats.dictionary.double().T, rtol=0, atol=1e-9)


def test_whitening_conv_gives_whitened_patches(tiny_model, crops):
    feats = tiny_model.features
    y = whitening_conv(feats, torch.float64)(crops).flatten(2).transpose(1, 2)
    w, _ = _pipeline_patches(feats, crops)
    torch.testing.assert_close(y, w, rtol=0, atol=1e-9)
    a, b = folded_affine(feats)
    assert a.shape == (288, 288) and b.shape == (288,) and a.dtype == torch.float64


def test_float32_conv_close_to_float64(tiny_model, crops):
    c32 = whitened_conv(tiny_model.features)
    assert c32.weight.dtype == torch.float32
    o32 = c32(crops.float()).double()
    o64 = whitened_conv(tiny_model.features, torch.float64)(crops)
    torch.testing.assert_close(o32, o64, rtol=1e-4, atol=1e-3 * o64.abs().max().item())


def test_svm_quadrant_weights_reproduce_decision_function(tiny_model, crops):
    mask = torch.ones(crops.shape[0], 24, 24, dtype=torch.bool)
    f = tiny_model.features(crops, mask).double()  # (N, 8K)
    w, b = svm_quadrant_weights(tiny_model)
    assert w.shape == (4, 32) and b.shape == ()
    got = torch.einsum("qf,nqf->n", w, f.reshape(-1, 4, 32)) + b
    torch.testing.assert_close(got, tiny_model.svm.decision_function(f), rtol=1e-10, atol=1e-9)


def test_not_fitted_errors():
    with pytest.raises(NotFittedError, match="not fitted"):
        whitened_conv(DLSRFeatures(TINY))
    with pytest.raises(NotFittedError, match="not fitted"):
        whitening_conv(DLSRFeatures(TINY))
    with pytest.raises(NotFittedError, match="not fitted"):
        svm_quadrant_weights(GraspRecognizer(TINY))
