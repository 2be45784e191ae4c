"""A layer as a standalone Conv2d: equal to the exact pipeline's whitened-patch correlations,
duck-typed on "a fitted layer", saved and loaded bit for bit."""

from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch.errors import DataFormatError, DTypeError, NotFittedError
from dlsr_torch.export import load_conv2d, save_conv2d, to_conv2d
from dlsr_torch.patches import extract_patches
from dlsr_torch.pipeline import DLSRFeatures, GraspRecognizer

from tests.export.conftest import TINY


def _pipeline_correlations(features, x, mask=None):
    """The exact pipeline: patches (top-left anchored, row-major), masked standardization, ZCA,
    correlations with the atoms; ``(B, K, H - p + 1, W - p + 1)``."""
    p = features.config.patch_size
    b, _, h, w = x.shape
    patches, m = extract_patches(x, mask, p)  # (B, L, P)
    y = features.whitening.transform(features.standardizer.transform(patches, m if mask is not None else None))
    a = y @ features.dictionary.double().T
    return a.transpose(1, 2).reshape(b, -1, h - p + 1, w - p + 1)


def test_conv_equals_pipeline_correlations(tiny_model, raw_images):
    conv = to_conv2d(tiny_model.features, torch.float64)
    assert conv.weight.shape == (16, 8, 6, 6) and conv.bias.shape == (16,) and not conv.weight.requires_grad
    got = conv(raw_images)
    ref = _pipeline_correlations(tiny_model.features, raw_images)
    assert got.shape == ref.shape == (2, 16, 25, 25)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-9 * ref.abs().max().item())


def test_missing_pixels_at_the_channel_mean_are_masked_entries(tiny_model, raw_images):
    g = torch.Generator().manual_seed(3)
    mask = torch.rand(2, 30, 30, generator=g) > 0.3
    mu = tiny_model.features.standardizer.mean_.double()
    filled = torch.where(mask[:, None], raw_images, mu[None, :, None, None])
    got = to_conv2d(tiny_model, torch.float64)(filled)  # a GraspRecognizer stands for its features
    ref = _pipeline_correlations(tiny_model.features, raw_images, mask)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-9 * ref.abs().max().item())


def test_float32_conv(tiny_model, raw_images):
    c32 = to_conv2d(tiny_model)
    assert c32.weight.dtype == torch.float32
    ref = _pipeline_correlations(tiny_model.features, raw_images)
    torch.testing.assert_close(c32(raw_images.float()).double(), ref, rtol=0, atol=1e-4 * ref.abs().max().item())


def test_duck_typed_layer(tiny_model, raw_images):
    """Any object with the six attributes exports (what a stacked DictionaryLayer exposes)."""
    f = tiny_model.features
    fake = SimpleNamespace(standardizer=f.standardizer, whitening=f.whitening, dictionary=f.dictionary.clone(),
                           config=SimpleNamespace(n_channels=8, patch_size=6), is_fitted=True)
    torch.testing.assert_close(to_conv2d(fake, torch.float64)(raw_images), to_conv2d(f, torch.float64)(raw_images), rtol=0, atol=0)
    # a planted dictionary: the conv's outputs follow the atoms, not the model's
    fake.dictionary = F.normalize(torch.randn(5, 288, generator=torch.Generator().manual_seed(1)), dim=1)
    assert to_conv2d(fake).weight.shape == (5, 8, 6, 6)
    with pytest.raises(TypeError, match="has no whitening, dictionary"):
        to_conv2d(SimpleNamespace(standardizer=f.standardizer, config=fake.config, is_fitted=True))


def test_save_load_bit_identical(tiny_model, tmp_path):
    path = save_conv2d(tiny_model, tmp_path / "sub" / "conv.pt")
    conv, info = load_conv2d(path)
    ref = to_conv2d(tiny_model)
    assert torch.equal(conv.weight, ref.weight) and torch.equal(conv.bias, ref.bias) and not conv.weight.requires_grad
    assert torch.equal(info["channel_mean"], tiny_model.features.standardizer.mean_.float())
    meta = info["metadata"]
    assert meta["channel_order"] == ["R", "G", "B", "K", "D", "Nx", "Ny", "Nz"] and meta["patch_size"] == 6
    assert meta["coder"] == {"name": "kmt"} and meta["standardization"]["folded"] is True
    assert meta["standardization"]["mean"] == tiny_model.features.standardizer.mean_.tolist()


def test_errors(tiny_model, tmp_path):
    with pytest.raises(NotFittedError, match="not fitted"):
        to_conv2d(DLSRFeatures(TINY))
    with pytest.raises(NotFittedError, match="not fitted"):
        save_conv2d(GraspRecognizer(TINY), tmp_path / "x.pt")
    with pytest.raises(TypeError, match="must be a fitted layer"):
        to_conv2d(torch.nn.Linear(2, 2))
    with pytest.raises(DTypeError, match="float32 or torch.float64"):
        to_conv2d(tiny_model, torch.float16)
    with pytest.raises(DataFormatError, match="not found"):
        load_conv2d(tmp_path / "absent.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(DataFormatError, match="other.pt: not a dlsr_torch conv file"):
        load_conv2d(tmp_path / "other.pt")
    # a dlsr_torch conv file with a key removed (a KeyError before)
    good = torch.load(save_conv2d(tiny_model, tmp_path / "good.pt"), weights_only=False)
    del good["bias"]
    torch.save(good, tmp_path / "short.pt")
    with pytest.raises(DataFormatError, match="short.pt: conv file lacks 'bias'"):
        load_conv2d(tmp_path / "short.pt")
