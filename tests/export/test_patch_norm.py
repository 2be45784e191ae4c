"""Models that normalize each patch (``patch_norm``, as the configs/recognition models do): one
conv cannot, so conv, torchvision and safetensors refuse them unless asked
(``without_patch_norm``), and then hold the model's map with each patch centred but not divided
by its spread, recorded in the metadata."""

import json

import pytest
import torch

from dlsr_torch.cli import main
from dlsr_torch.errors import ConfigError
from dlsr_torch.export import (load_conv2d, load_safetensors, load_torchvision, save_conv2d, save_safetensors, to_conv2d,
                               torchvision_model)
from dlsr_torch.io import save_model
from dlsr_torch.patches import extract_patches


def _centred_correlations(features, x):
    """The pipeline's correlations with each standardized patch centred per channel (and not
    divided by its spread), ``(B, K, H - p + 1, W - p + 1)``; every pixel valid."""
    p = features.config.patch_size
    b, _, h, w = x.shape
    patches, _ = extract_patches(x, None, p)
    mode = features.standardizer.patch_norm
    try:
        features.standardizer.patch_norm = "center"
        z = features.standardizer.transform(patches, None)
    finally:
        features.standardizer.patch_norm = mode
    a = features.whitening.transform(z) @ features.dictionary.double().T
    return a.transpose(1, 2).reshape(b, -1, h - p + 1, w - p + 1)


@pytest.fixture()
def images(tiny_normed_model):
    g = torch.Generator().manual_seed(0)
    st = tiny_normed_model.features.standardizer
    x = torch.randn(2, 8, 20, 20, generator=g, dtype=torch.float64)
    return x * st.std_[None, :, None, None] + st.mean_[None, :, None, None]


def test_refused_unless_asked(tiny_normed_model, tmp_path):
    mode = tiny_normed_model.config.patch_norm
    for write in (lambda: to_conv2d(tiny_normed_model), lambda: save_conv2d(tiny_normed_model, tmp_path / "c.pt"),
                  lambda: save_safetensors(tiny_normed_model, tmp_path / "l.safetensors"),
                  lambda: save_safetensors(tiny_normed_model, tmp_path / "u.safetensors", folded=False),
                  lambda: torchvision_model(tiny_normed_model, channels="replace")):
        with pytest.raises(ConfigError, match=rf"patch_norm='{mode}'.*without-patch-norm"):
            write()
    assert not any(tmp_path.iterdir())


def test_conv_is_the_map_on_centred_patches(tiny_normed_model, images):
    """Exact for ``center`` (every pixel valid); for ``standardize`` the per-patch division is what
    is left out, so the conv differs from the model's own correlations."""
    feats = tiny_normed_model.features
    got = to_conv2d(feats, torch.float64, without_patch_norm=True)(images)
    ref = _centred_correlations(feats, images)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-9 * ref.abs().max().item())
    p = feats.config.patch_size
    patches, _ = extract_patches(images, None, p)
    own = (feats.whitening.transform(feats.standardizer.transform(patches, None)) @ feats.dictionary.double().T)
    own = own.transpose(1, 2).reshape(got.shape)
    gap = float((own - got).abs().max() / own.abs().max())
    assert (gap < 1e-9) if feats.standardizer.patch_norm == "center" else (gap > 1e-2)


def test_files_record_the_mode(tiny_normed_model, tmp_path):
    mode = tiny_normed_model.config.patch_norm
    conv_path = save_conv2d(tiny_normed_model, tmp_path / "c.pt", without_patch_norm=True)
    meta = load_conv2d(conv_path)[1]["metadata"]
    assert meta["patch_norm"]["mode"] == mode and meta["patch_norm"]["in_file"].startswith("no: the conv")

    # unfolded: the steps are exact, and the loaded layer keeps the mode, so it is refused again
    layer = load_safetensors(save_safetensors(tiny_normed_model, tmp_path / "u.safetensors", folded=False, without_patch_norm=True))
    assert layer.metadata["patch_norm"]["mode"] == mode and layer.metadata["patch_norm"]["eps"] == pytest.approx(0.1)
    assert (layer.standardizer.patch_norm, layer.standardizer.patch_eps) == (mode, pytest.approx(0.1))
    with pytest.raises(ConfigError, match="patch_norm"):
        to_conv2d(layer)
    assert torch.equal(to_conv2d(layer, without_patch_norm=True).weight, to_conv2d(tiny_normed_model, without_patch_norm=True).weight)

    net, info = torchvision_model(tiny_normed_model, channels="replace", without_patch_norm=True)
    assert info["without_patch_norm"] == mode and net.conv1.in_channels == 8


def test_plain_models_record_none(tiny_model, tmp_path):
    meta = load_conv2d(save_conv2d(tiny_model, tmp_path / "c.pt"))[1]["metadata"]
    assert meta["patch_norm"] == {"mode": "none"}
    _, info = torchvision_model(tiny_model, channels="rgb")
    assert info["without_patch_norm"] is None


def test_cli_flag(tiny_normed_model, tmp_path, capsys):
    model_dir = save_model(tiny_normed_model, tmp_path / "m")
    rc = main(["export", "--model", str(model_dir), "--format", "conv", "--out", str(tmp_path / "c.pt")])
    assert rc != 0 and "--without-patch-norm" in capsys.readouterr().err and not (tmp_path / "c.pt").exists()
    rc = main(["export", "--model", str(model_dir), "--format", "conv", "--out", str(tmp_path / "c.pt"), "--without-patch-norm"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["conv"]["out_channels"] == 16
    assert torch.equal(load_conv2d(tmp_path / "c.pt")[0].weight, to_conv2d(tiny_normed_model, without_patch_norm=True).weight)
    rc = main(["export", "--model", str(model_dir), "--format", "torchvision", "--channels", "rgb", "--out", str(tmp_path / "r.pt"),
               "--without-patch-norm"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["adaptation"]["without_patch_norm"] == tiny_normed_model.config.patch_norm
    assert load_torchvision(tmp_path / "r.pt")[1]["metadata"]["patch_norm"]["mode"] == tiny_normed_model.config.patch_norm
    rc = main(["export", "--model", str(model_dir), "--format", "safetensors", "--unfolded", "--out", str(tmp_path / "l.safetensors"),
               "--without-patch-norm"])
    assert rc == 0 and load_safetensors(tmp_path / "l.safetensors").standardizer.patch_norm == tiny_normed_model.config.patch_norm
    capsys.readouterr()
    rc = main(["export", "--model", str(model_dir), "--format", "onnx", "--out", str(tmp_path / "s.onnx"), "--without-patch-norm"])
    assert rc == 2 and "onnx graph normalizes each patch itself" in capsys.readouterr().err and not (tmp_path / "s.onnx").exists()
