"""Layers in safetensors files: tensors reload bit-identical, the metadata carries the shapes and
the preprocessing and reads without dlsr_torch, an unfolded file folds into the same conv."""

import json

import pytest
import torch

import dlsr_torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from dlsr_torch.errors import ConfigError, DataFormatError, DTypeError, NotFittedError
from dlsr_torch.export import load_safetensors, save_safetensors, to_conv2d
from dlsr_torch.pipeline import DLSRFeatures

from tests.export.conftest import TINY, variant


def test_folded_round_trip(tiny_model, raw_images, tmp_path):
    path = save_safetensors(tiny_model, tmp_path / "layer.safetensors")
    loaded = load_safetensors(path)
    ref = to_conv2d(tiny_model)
    assert loaded.folded and set(loaded.tensors) == {"weight", "bias", "channel_mean"}
    conv = loaded.conv()
    assert torch.equal(conv.weight, ref.weight) and torch.equal(conv.bias, ref.bias)
    torch.testing.assert_close(conv(raw_images.float()), ref(raw_images.float()), rtol=0, atol=0)
    assert torch.equal(loaded.channel_mean, tiny_model.features.standardizer.mean_.float())
    # a plain safetensors reader sees the same bits and the whole description
    assert all(torch.equal(v, loaded.tensors[k]) for k, v in load_file(str(path)).items())
    with safe_open(str(path), framework="pt") as fh:
        meta = {k: json.loads(v) for k, v in fh.metadata().items()}
    assert meta == loaded.metadata
    st = tiny_model.features.standardizer
    assert meta["format"] == "dlsr_torch.layer" and meta["folded"] is True and meta["version"] == dlsr_torch.__version__
    assert meta["channel_order"] == ["R", "G", "B", "K", "D", "Nx", "Ny", "Nz"]
    assert (meta["n_channels"], meta["patch_size"], meta["n_atoms"], meta["n_features"]) == (8, 6, 16, 288)
    assert meta["coder"] == {"name": "kmt"}
    assert meta["standardization"] == {"kind": "per-channel", "mean": st.mean_.tolist(), "std": st.std_.tolist(), "folded": True}
    assert meta["whitening"] == {"kind": "zca", "eps": 0.1, "folded": True}
    assert meta["tensors"]["weight"] == {"shape": [16, 8, 6, 6], "dtype": "float32"}
    with pytest.raises(ConfigError, match="folded safetensors file"):
        to_conv2d(loaded)  # a folded file has no steps left to fold


def test_unfolded_round_trip_folds_into_the_same_conv(tiny_model, tmp_path):
    path = save_safetensors(tiny_model.features, tmp_path / "u.safetensors", folded=False)
    loaded = load_safetensors(path)
    f = tiny_model.features
    assert not loaded.folded and loaded.is_fitted
    assert torch.equal(loaded.tensors["standardizer.std"], f.standardizer.std_)
    assert torch.equal(loaded.tensors["whitening.matrix"], f.whitening.whitening_)
    assert torch.equal(loaded.dictionary, f.dictionary) and loaded.dictionary.dtype == torch.float32
    assert loaded.metadata["standardization"]["folded"] is False
    for dtype in (torch.float32, torch.float64):
        a, b = loaded.conv(dtype), to_conv2d(f, dtype)
        assert torch.equal(a.weight, b.weight) and torch.equal(a.bias, b.bias)
    # the loaded layer is itself a fitted layer: it re-exports with its metadata intact
    again = load_safetensors(save_safetensors(loaded, tmp_path / "again.safetensors", folded=False))
    assert again.metadata == loaded.metadata
    assert all(torch.equal(again.tensors[k], v) for k, v in loaded.tensors.items())


@pytest.mark.parametrize("coder, expected", [("st", {"name": "st", "tau": 0.1}), ("omp", {"name": "omp", "n_nonzero_coefs": 3}),
                                             ("lars", {"name": "lars", "alpha": 0.05})])
def test_coder_and_its_parameter(tiny_model, tmp_path, coder, expected):
    m = variant(tiny_model, coder)
    meta = load_safetensors(save_safetensors(m, tmp_path / f"{coder}.safetensors", dtype=torch.float64)).metadata
    assert meta["coder"] == expected and meta["tensors"]["weight"]["dtype"] == "float64"


def test_errors(tiny_model, tmp_path):
    with pytest.raises(NotFittedError, match="not fitted"):
        save_safetensors(DLSRFeatures(TINY), tmp_path / "x.safetensors")
    with pytest.raises(DTypeError, match="folded layout only"):
        save_safetensors(tiny_model, tmp_path / "x.safetensors", folded=False, dtype=torch.float32)
    with pytest.raises(DataFormatError, match="not found"):
        load_safetensors(tmp_path / "absent.safetensors")
    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(DataFormatError, match="plain.safetensors: not a dlsr_torch layer file"):
        load_safetensors(tmp_path / "plain.safetensors")
    # tensors that disagree with the metadata's manifest
    path = save_safetensors(tiny_model, tmp_path / "ok.safetensors")
    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata()
    tensors = load_file(str(path))
    tensors["bias"] = tensors["bias"][:-1]
    save_file(tensors, str(tmp_path / "bad.safetensors"), metadata=meta)
    with pytest.raises(DataFormatError, match="tensor 'bias' is \\(15,\\)"):
        load_safetensors(tmp_path / "bad.safetensors")
    # metadata without a size it names (a KeyError before)
    short = {k: v for k, v in meta.items() if k != "n_atoms"}
    save_file(load_file(str(path)), str(tmp_path / "short.safetensors"), metadata=short)
    with pytest.raises(DataFormatError, match="metadata lacks 'n_atoms'"):
        load_safetensors(tmp_path / "short.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(DataFormatError, match="cannot read"):
        load_safetensors(tmp_path / "junk.safetensors")
