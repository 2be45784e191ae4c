"""Atoms in ResNet-18's conv1 + bn1: the documented adaptation (atoms -> out-channels, 6x6 in
7x7 with the zero row/column after, stride 2 / padding 3 kept, folded bias in bn1) reproduces
our conv on the same input; channel mismatches not asked to adapt are errors."""

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch.errors import ConfigError, DataFormatError, NotFittedError
from dlsr_torch.export import load_into_torchvision, load_torchvision, save_torchvision, to_conv2d, torchvision_model
from dlsr_torch.pipeline import GraspRecognizer

from tests.export.conftest import TINY

torchvision = pytest.importorskip("torchvision")


_RESNET = []


def _resnet():
    """A fresh float64 ResNet-18 in eval mode (random init, built once, then copied: faster)."""
    if not _RESNET:
        torch.manual_seed(0)
        _RESNET.append(torchvision.models.resnet18(weights=None).double().eval())
    return copy.deepcopy(_RESNET[0])


def _reference(tiny_model, x, atoms, stride=2, pad=3, offset=0):
    """Our conv on the zero-padded input, at the conv1 output positions (kernel offset 0)."""
    ours = to_conv2d(tiny_model, torch.float64)(F.pad(x, (pad,) * 4))[:, atoms]
    return ours[:, :, offset::stride, offset::stride]


def test_replace_conv1_by_an_8_channel_conv(tiny_model, raw_images):
    model = _resnet()
    old = model.conv1.weight.detach().clone()
    atoms = [3, 0, 15, 7]
    info = load_into_torchvision(tiny_model, model, channels="replace", atoms=atoms)
    assert isinstance(model.conv1, nn.Conv2d) and model.conv1.weight.shape == (64, 8, 7, 7) and model.conv1.bias is None
    assert model.conv1.stride == (2, 2) and model.conv1.padding == (3, 3)
    assert info["kernel_offset"] == [0, 0] and info["centre_shift_px"] == [0.5, 0.5] and info["atoms"] == atoms
    w = model.conv1.weight
    assert bool((w[:4, :, 6, :] == 0).all() and (w[:4, :, :, 6] == 0).all())  # the 7th row and column
    got = model.bn1(model.conv1(raw_images))  # eval mode: bn1 holds the folded bias
    ref = _reference(tiny_model, raw_images, atoms)
    assert got.shape[2:] == (15, 15)
    ref = ref[:, :, : got.shape[2], : got.shape[3]]
    torch.testing.assert_close(got[:, :4], ref, rtol=0, atol=1e-10 * ref.abs().max().item())
    # the other 60 filters keep their RGB weights, see nothing of depth or normals
    torch.testing.assert_close(w[4:, :3], old[4:], rtol=0, atol=0)
    assert bool((w[4:, 3:] == 0).all())
    assert model(raw_images).shape == (2, 1000)  # the whole network runs on 8 channels


def test_default_atoms_fill_the_first_out_channels(tiny_model, raw_images):
    model = _resnet()
    info = load_into_torchvision(tiny_model, model, channels="replace")
    assert info["atoms"] == list(range(16))  # K = 16 < 64
    got = model.bn1(model.conv1(raw_images))[:, :16]
    ref = _reference(tiny_model, raw_images, list(range(16)))[:, :, :15, :15]
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-10 * ref.abs().max().item())


def test_rgb_slice_keeps_three_inputs(tiny_model, raw_images):
    """Dropped channels are taken at their training mean: equal to our conv on an input whose
    gray, depth and normal channels sit at the channel mean (also under the zero padding)."""
    model = _resnet()
    info = load_into_torchvision(tiny_model, model, channels="rgb")
    assert model.conv1.weight.shape == (64, 3, 7, 7) and info["channel_names"] == ["R", "G", "B"]
    rgb = raw_images[:, :3]
    got = model.bn1(model.conv1(rgb))[:, :16]
    mu = tiny_model.features.standardizer.mean_.double()
    padded = F.pad(rgb, (3,) * 4)
    full = torch.cat([padded, mu[3:, None, None].expand(2, 5, *padded.shape[2:])], dim=1)
    ref = to_conv2d(tiny_model, torch.float64)(full)[:, :, ::2, ::2][:, :, :15, :15]
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-10 * ref.abs().max().item())


def test_imagenet_normalized_input(tiny_model, raw_images):
    mean, std = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
    model = _resnet()
    load_into_torchvision(tiny_model, model, channels="rgb", input_mean=mean, input_std=std)
    rgb = raw_images[:, :3]
    m, s = torch.tensor(mean, dtype=torch.float64)[:, None, None], torch.tensor(std, dtype=torch.float64)[:, None, None]
    got = model.bn1(model.conv1((rgb - m) / s))[:, :16]
    ref_model = _resnet()
    load_into_torchvision(tiny_model, ref_model, channels="rgb")
    # zero padding of x' stands for the value `mean`: compare away from the border
    ref = ref_model.bn1(ref_model.conv1(rgb))[:, :16]
    torch.testing.assert_close(got[:, :, 2:-2, 2:-2], ref[:, :, 2:-2, 2:-2], rtol=0, atol=1e-9 * ref.abs().max().item())


def test_conv_with_bias_and_no_bn(tiny_model, raw_images):
    model = nn.Sequential(nn.Conv2d(8, 20, 8, stride=1, padding=0, bias=True)).double()
    info = load_into_torchvision(tiny_model, model, conv="0", bn=None)
    assert info["kernel_offset"] == [1, 1] and info["centre_shift_px"] == [0.0, 0.0]  # 6 in 8: one before, one after
    got = model(raw_images)[:, :16]
    ref = to_conv2d(tiny_model, torch.float64)(raw_images)[:, :, 1:, 1:][:, :, : got.shape[2], : got.shape[3]]
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-10 * ref.abs().max().item())


def test_save_load_round_trip(tiny_model, raw_images, tmp_path):
    model, info = torchvision_model(tiny_model, "resnet18", channels="replace")
    assert info["arch"] == "resnet18"
    path = save_torchvision(model, info, tmp_path / "r18.pt", layer=tiny_model)
    again, payload = load_torchvision(path)
    assert payload["adaptation"] == info and payload["metadata"]["coder"] == {"name": "kmt"}
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k
    x = raw_images.float()
    torch.testing.assert_close(again.eval()(x), model.eval()(x), rtol=0, atol=0)


def test_round_trip_of_an_adapted_network(tiny_model, tmp_path):
    """A network the caller built and load_into_torchvision adapted has no arch in its
    adaptation: the file names that, and loads into a network the caller passes."""
    net = _resnet()
    info = load_into_torchvision(tiny_model, net, channels="replace")
    assert "arch" not in info
    path = save_torchvision(net, info, tmp_path / "own.pt", layer=tiny_model)
    with pytest.raises(DataFormatError, match=r"own.pt.*names no torchvision architecture.*model=\.\.\."):
        load_torchvision(path)
    again, payload = load_torchvision(path, model=_resnet())
    assert payload["adaptation"] == info
    for (k, a), (_, b) in zip(net.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k


def test_errors(tiny_model, tmp_path):
    with pytest.raises(ConfigError, match=r"conv1 takes 3 input channels but the atoms have 8 \(R, G, B, K, D, Nx, Ny, Nz\).*channels='replace'.*channels='rgb'"):
        load_into_torchvision(tiny_model, _resnet())
    with pytest.raises(ConfigError, match="selects 2"):
        load_into_torchvision(tiny_model, _resnet(), channels=[0, 4])
    with pytest.raises(ConfigError, match="channels must be None, 'replace', 'rgb'"):
        load_into_torchvision(tiny_model, _resnet(), channels="depth")
    for bad in (4, [0, 1.5, 2], [True, 1, 2]):  # an int gave a bare TypeError
        with pytest.raises(ConfigError, match="channels must be None, 'replace', 'rgb'"):
            load_into_torchvision(tiny_model, _resnet(), channels=bad)
    with pytest.raises(ConfigError, match="atoms must be 1 to 64 distinct indices in \\[0, 16\\)"):
        load_into_torchvision(tiny_model, _resnet(), channels="replace", atoms=[0, 16])
    with pytest.raises(ConfigError, match="no submodule 'stem'"):
        load_into_torchvision(tiny_model, _resnet(), conv="stem", channels="replace")
    with pytest.raises(ConfigError, match="3x3 kernel, smaller than the 6x6 atoms"):
        load_into_torchvision(tiny_model, nn.Sequential(nn.Conv2d(8, 4, 3)), conv="0", bn=None)
    with pytest.raises(ConfigError, match="no bias and bn=None"):
        load_into_torchvision(tiny_model, nn.Sequential(nn.Conv2d(8, 4, 7, bias=False)), conv="0", bn=None)
    with pytest.raises(ConfigError, match="not a torchvision model"):
        torchvision_model(tiny_model, "resnet_nope", channels="replace")
    with pytest.raises(NotFittedError, match="not fitted"):
        load_into_torchvision(GraspRecognizer(TINY), _resnet(), channels="replace")
    with pytest.raises(DataFormatError, match="not found"):
        load_torchvision(tmp_path / "absent.pt")
