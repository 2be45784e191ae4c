"""`dlsr-grasp export` on a saved model folder: every format writes a file that loads back, bad
requests (unknown format, channel mismatch, ONNX of LARS) exit with a clear message."""

import copy
import json

import pytest
import torch

from dlsr_torch.cli import main
from dlsr_torch.errors import ConfigError
from dlsr_torch.export import FORMATS, export, load_conv2d, load_safetensors, load_torchvision, to_conv2d
from dlsr_torch.io import save_model


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory):
    return save_model(tiny_model, tmp_path_factory.mktemp("model") / "m")


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_every_format(model_dir, tiny_model, tmp_path, capsys):
    ref = to_conv2d(tiny_model)
    rc, out, _ = _run(["export", "--model", model_dir, "--format", "conv", "--out", tmp_path / "c.pt", "--json", tmp_path / "c.json"], capsys)
    assert rc == 0 and json.loads(out)["conv"] == {"in_channels": 8, "out_channels": 16, "kernel_size": 6}
    assert json.loads((tmp_path / "c.json").read_text())["format"] == "conv"
    assert torch.equal(load_conv2d(tmp_path / "c.pt")[0].weight, ref.weight)

    rc, out, _ = _run(["export", "--model", model_dir, "--format", "safetensors", "--out", tmp_path / "l.safetensors", "--unfolded"], capsys)
    assert rc == 0 and json.loads(out)["folded"] is False
    assert torch.equal(load_safetensors(tmp_path / "l.safetensors").conv().weight, ref.weight)

    rc, out, _ = _run(["export", "--model", model_dir, "--format", "torchvision", "--out", tmp_path / "r.pt", "--channels", "rgb",
                       "--atoms", "2,0,5"], capsys)
    info = json.loads(out)["adaptation"]
    assert rc == 0 and info["arch"] == "resnet18" and info["atoms"] == [2, 0, 5] and info["channels"] == "select"
    net, payload = load_torchvision(tmp_path / "r.pt")
    assert net.conv1.weight.shape == (64, 3, 7, 7) and payload["adaptation"] == info

    pytest.importorskip("onnx")
    rc, out, _ = _run(["export", "--model", model_dir, "--format", "onnx", "--out", tmp_path / "s.onnx"], capsys)
    assert rc == 0 and json.loads(out)["inputs"] == ["samples", "valid"] and (tmp_path / "s.onnx").stat().st_size > 1000


def test_bad_requests(model_dir, tiny_model, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        _run(["export", "--model", model_dir, "--format", "keras", "--out", tmp_path / "x"], capsys)
    assert exc.value.code == 2 and "invalid choice: 'keras'" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="unknown export format 'keras'; expected one of conv, torchvision, safetensors, onnx"):
        export(tiny_model, "keras", tmp_path / "x")
    assert FORMATS == ("conv", "torchvision", "safetensors", "onnx")
    rc, _, err = _run(["export", "--model", model_dir, "--format", "torchvision", "--out", tmp_path / "r.pt"], capsys)
    assert rc == 2 and "conv1 takes 3 input channels but the atoms have 8" in err and not (tmp_path / "r.pt").exists()
    rc, _, err = _run(["export", "--model", tmp_path / "absent", "--format", "conv", "--out", tmp_path / "c.pt"], capsys)
    assert rc == 2 and "model folder does not exist" in err
    lars = copy.deepcopy(tiny_model)
    lars.config = lars.features.config = lars.config.replace(coder="lars")  # the saved config names the coder
    lars_dir = save_model(lars, tmp_path / "lars")
    rc, _, err = _run(["export", "--model", lars_dir, "--format", "onnx", "--out", tmp_path / "l.onnx"], capsys)
    assert rc == 2 and "coder 'lars' is not exportable to ONNX" in err and "st, kmt, omp" in err


def test_flags_of_another_format_are_refused(model_dir, tmp_path, capsys):
    """--unfolded for a conv gave a folded conv with exit 0; such flags are named, nothing written."""
    rc, _, err = _run(["export", "--model", model_dir, "--format", "conv", "--out", tmp_path / "c.pt", "--unfolded",
                       "--channels", "rgb", "--atoms", "1,2"], capsys)
    assert rc == 2 and "--channels, --atoms, --unfolded do not apply to --format conv" in err and not (tmp_path / "c.pt").exists()
    rc, _, err = _run(["export", "--model", model_dir, "--format", "safetensors", "--out", tmp_path / "l.safetensors",
                       "--arch", "resnet34"], capsys)
    assert rc == 2 and "--arch does not apply to --format safetensors" in err
    rc, _, err = _run(["export", "--model", model_dir, "--format", "onnx", "--out", tmp_path / "s.onnx", "--unfolded"], capsys)
    assert rc == 2 and "--unfolded does not apply to --format onnx" in err
