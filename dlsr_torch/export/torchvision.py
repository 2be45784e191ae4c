r"""Learned atoms as the first conv of a torchvision model (e.g. ResNet-18's ``conv1`` + ``bn1``).

ResNet-18 starts with ``conv1 = Conv2d(3, 64, 7, stride=2, padding=3, bias=False)`` and
``bn1 = BatchNorm2d(64)``; a DLSR layer is the folded ``Conv2d(8, K, 6)`` with a bias of
:func:`dlsr_torch.export.to_conv2d` (``K = 300`` atoms, 8 channels R, G, B, gray, depth,
Nx, Ny, Nz). :func:`load_into_torchvision` writes the second into the first, adapting four things,
each stated here and returned in the ``adaptation`` dict:

**Out-channels.** ``atoms`` (default: the first ``min(K, out_channels)`` atoms, in dictionary
order) fills out-channels ``0 … len(atoms) - 1`` in that order; out-channels past them keep the
model's own filters and BatchNorm statistics. More atoms than out-channels is an error.

**Kernel size.** A ``p x p`` atom goes into a ``k x k`` kernel (``k >= p``) with
``(k - p) // 2`` zero rows/columns before it and the rest after: for ``6 -> 7``, the atom fills
``[0:6, 0:6]`` and the 7th row and column are zero. The conv's output ``(i, j)`` then is the
atom's response to the patch whose top-left pixel is ``(s i - q + o, s j - q + o)`` (stride
``s``, padding ``q``, offset ``o = (k - p) // 2``) of the *zero-padded* input, and the patch's
centre lies ``shift = (k - 1)/2 - o - (p - 1)/2`` pixels (½ for 6 -> 7) **up and left** of the
kernel's nominal centre. Stride and padding stay the model's, so the map is the DLSR response
subsampled by the stride.

**In-channels** (``channels``). A conv with ``C`` inputs takes the atoms as they are. Otherwise
nothing is adapted unless asked, and the mismatch is a :class:`~dlsr_torch.errors.ConfigError`:

* ``"replace"``: the conv becomes ``Conv2d(C, out, k, stride, padding, bias)`` with the old
  geometry. The model then takes the ``C`` raw channels of
  :func:`dlsr_torch.channels.rgbd_to_channels`, not an RGB image; the kept out-channels keep their
  old filters on the first ``in_channels`` inputs (R, G, B for a torchvision model) and zeros on
  the rest, so they see the colour as before and ignore depth and normals.
* ``"rgb"`` (or a list of channel indices, one per input of the conv): the conv keeps its inputs
  and each atom keeps only the weights of those channels; the dropped channels (gray, depth,
  normals) are taken as missing, i.e. at their training mean, whose contribution moves into the
  bias. The outputs equal the DLSR conv on an 8-channel input whose dropped channels sit at the
  channel mean: the features no longer see depth or shape, only colour.

**Bias.** ``conv1`` has no bias; the folded bias ``b`` goes into ``bn1`` instead: for every
filled out-channel ``running_mean = -b``, ``running_var = 1``, ``weight = sqrt(1 + eps)``,
``bias = 0``, so in ``eval()`` mode ``bn1(conv1(x))`` is exactly the DLSR response ``W x + b``.
In ``train()`` mode BatchNorm normalizes with batch statistics, which removes any constant
offset (the bias included) and rescales each channel: the response up to an affine map per
channel. A conv that has a bias takes ``b`` there instead (and the BatchNorm, if given, is set to
the identity for those channels); a conv with neither is an error.

**Input scale.** The atoms expect raw channel values (R, G, B in ``[0, 1]``, depth in metres).
A model fed normalized inputs ``x' = (x - mean) / std`` (ImageNet's, for instance) gets
``input_mean`` / ``input_std``: the weights are multiplied by ``std`` and ``W mean`` is added to
the bias, so the response to ``x'`` is the DLSR response to ``x``. Zero padding then stands for
the value ``mean``, not 0.

Symbols: C channels, p patch side, K atoms, k kernel side, s stride, q padding.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from dlsr_torch.errors import ConfigError, DataFormatError
from dlsr_torch.export._layer import as_layer, channel_names, layer_metadata, patch_norm_of

__all__ = ["load_into_torchvision", "torchvision_model", "save_torchvision", "load_torchvision", "TORCHVISION_FORMAT"]

TORCHVISION_FORMAT = "dlsr_torch.torchvision"
_VERSION = 1


def _submodule(model: nn.Module, name: str, kind: type, what: str) -> nn.Module:
    try:
        mod = model.get_submodule(name)
    except AttributeError:
        raise ConfigError(f"{what}={name!r}: {type(model).__name__} has no submodule {name!r} (ResNets: conv='conv1', bn='bn1')") from None
    if not isinstance(mod, kind):
        raise ConfigError(f"{what}={name!r} is a {type(mod).__name__}, expected an nn.{kind.__name__}")
    return mod


def _set_submodule(model: nn.Module, name: str, module: nn.Module) -> None:
    parent, _, leaf = name.rpartition(".")
    setattr(model.get_submodule(parent) if parent else model, leaf, module)


def _resolve_channels(channels: Any, names: list[str], target_in: int, conv: str) -> tuple[str, list[int]]:
    """(mode, indices of the layer's channels the conv's inputs take)."""
    n = len(names)
    if channels is None:
        if target_in != n:
            raise ConfigError(
                f"{conv} takes {target_in} input channels but the atoms have {n} ({', '.join(names)}); nothing is adapted "
                f"unless asked: pass channels='replace' to replace {conv} by a {n}-input conv (the model then takes the "
                f"{n} channels of rgbd_to_channels), or channels='rgb' to keep {target_in} inputs and use the atoms' R, G, B "
                "slice (the other channels are taken at their mean)"
            )
        return "as-is", list(range(n))
    if channels == "replace":
        return "replace", list(range(n))
    if channels == "rgb":
        if names[:3] != ["R", "G", "B"]:
            raise ConfigError(f"channels='rgb' needs a layer whose first channels are R, G, B; this one has {', '.join(names)}")
        idx = [0, 1, 2]
    elif isinstance(channels, str) or not isinstance(channels, (list, tuple)) or any(
            isinstance(c, bool) or not isinstance(c, numbers.Integral) for c in channels):
        raise ConfigError(f"channels must be None, 'replace', 'rgb' or a list of channel indices, got {channels!r}")
    else:
        idx = [int(c) for c in channels]
        if len(set(idx)) != len(idx) or any(c < 0 or c >= n for c in idx):
            raise ConfigError(f"channels {list(channels)} must be distinct indices in [0, {n}) of {', '.join(names)}")
    if len(idx) != target_in:
        raise ConfigError(f"{conv} takes {target_in} input channels but channels={channels!r} selects {len(idx)}; pick {target_in} (or use 'replace')")
    return "select", idx


def _per_channel(v: Sequence[float] | torch.Tensor | None, n: int, name: str, default: float) -> torch.Tensor:
    if v is None:
        return torch.full((n,), default, dtype=torch.float64)
    t = torch.as_tensor(v, dtype=torch.float64).flatten()
    if t.numel() != n or not bool(torch.isfinite(t).all()):
        raise ConfigError(f"{name} must hold {n} finite values (one per input channel of the conv), got {t.tolist()}")
    if name == "input_std" and not bool((t > 0).all()):
        raise ConfigError(f"input_std must be > 0, got {t.tolist()}")
    return t


@torch.no_grad()
def load_into_torchvision(
    layer: Any,
    model: nn.Module,
    *,
    conv: str = "conv1",
    bn: str | None = "bn1",
    atoms: Sequence[int] | None = None,
    channels: str | Sequence[int] | None = None,
    input_mean: Sequence[float] | None = None,
    input_std: Sequence[float] | None = None,
    without_patch_norm: bool = False,
) -> dict[str, Any]:
    """Write a fitted layer's folded filters into ``model``'s first conv, in place (see the
    module docstring for every adaptation and its consequence).

    Args:
        layer: a fitted layer or a ``GraspRecognizer``.
        model: e.g. ``torchvision.models.resnet18()``; modified in place.
        conv: dotted name of the ``nn.Conv2d`` to fill (``groups = dilation = 1``).
        bn: dotted name of the ``nn.BatchNorm2d`` after it (None: none; the conv must then have
            a bias).
        atoms: which atoms fill out-channels ``0, 1, …`` (default the first
            ``min(K, out_channels)``).
        channels: None (the conv must take the layer's ``C`` channels), ``"replace"``, ``"rgb"``,
            or the indices of the layer channels the conv's inputs are.
        input_mean, input_std: the normalization of the model's input, one value per conv input.
        without_patch_norm: load a layer that normalizes each patch all the same: the filters are
            then its map with each patch centred but not divided by its spread
            (:func:`dlsr_torch.export.to_conv2d`), a start for fine-tuning rather than the
            layer's features.

    Returns:
        the adaptation: ``conv``, ``bn``, ``atoms``, ``channels`` (mode), ``channel_indices``,
        ``in_channels``, ``kernel_offset``, ``centre_shift_px``, ``stride``, ``padding``,
        ``input_mean``, ``input_std`` (JSON-serialisable).

    Raises:
        ConfigError: an unknown submodule, a channel mismatch not asked to adapt, a kernel smaller
            than the patch, bad ``atoms``, or no bias and no BatchNorm to hold the folded bias.
        TypeError, NotFittedError: not a fitted layer.
    """
    from dlsr_torch.export.conv import to_conv2d

    layer = as_layer(layer, without_patch_norm=without_patch_norm)
    mode_of_patches = patch_norm_of(layer)
    names = channel_names(layer)
    target = _submodule(model, conv, nn.Conv2d, "conv")
    norm = _submodule(model, bn, nn.BatchNorm2d, "bn") if bn is not None else None
    if target.groups != 1 or tuple(target.dilation) != (1, 1):
        raise ConfigError(f"{conv} has groups={target.groups}, dilation={tuple(target.dilation)}; only groups=1, dilation=1 convs take atoms")
    p = int(layer.config.patch_size)
    kh, kw = target.kernel_size
    if kh < p or kw < p:
        raise ConfigError(f"{conv} has a {kh}x{kw} kernel, smaller than the {p}x{p} atoms; pick a conv with a kernel of at least {p}")
    out = target.out_channels
    if norm is not None and norm.num_features != out:
        raise ConfigError(f"{bn} has {norm.num_features} features but {conv} has {out} out-channels")
    if norm is not None and (norm.running_mean is None or norm.running_var is None):
        raise ConfigError(f"{bn} keeps no running statistics (track_running_stats=False), so it cannot hold the folded bias")
    if norm is None and target.bias is None:
        raise ConfigError(f"{conv} has no bias and bn=None: nowhere to put the folded bias; name the BatchNorm after it (bn='bn1')")
    folded = to_conv2d(layer, torch.float64, without_patch_norm=without_patch_norm)
    w, b = folded.weight, folded.bias  # (K, C, p, p), (K,)
    k_atoms = w.shape[0]
    chosen = list(range(min(k_atoms, out))) if atoms is None else [int(a) for a in atoms]
    if not chosen or len(chosen) > out or len(set(chosen)) != len(chosen) or any(a < 0 or a >= k_atoms for a in chosen):
        raise ConfigError(f"atoms must be 1 to {out} distinct indices in [0, {k_atoms}) (one per out-channel of {conv}), got {atoms!r}")
    mode, idx = _resolve_channels(channels, names, target.in_channels, conv)
    n_in = len(idx)
    w, b = w[chosen], b[chosen].clone()
    if mode == "select":
        dropped = [c for c in range(len(names)) if c not in idx]
        mu = layer.standardizer.mean_.double().to(w.device)
        b += (w[:, dropped].sum(dim=(2, 3)) * mu[dropped]).sum(dim=1)  # dropped channels at their mean
        w = w[:, idx]
    mean_in = _per_channel(input_mean, n_in, "input_mean", 0.0).to(w.device)
    std_in = _per_channel(input_std, n_in, "input_std", 1.0).to(w.device)
    b += (w.sum(dim=(2, 3)) * mean_in).sum(dim=1)  # x = std x' + mean
    w = w * std_in[None, :, None, None]

    if mode == "replace":
        old = target
        target = nn.Conv2d(n_in, out, (kh, kw), stride=old.stride, padding=old.padding, bias=old.bias is not None,
                           padding_mode=old.padding_mode, device=old.weight.device, dtype=old.weight.dtype)
        target.weight.zero_()
        keep_in = min(old.in_channels, n_in)
        target.weight[:, :keep_in] = old.weight[:, :keep_in]
        if old.bias is not None:
            target.bias.copy_(old.bias)
        _set_submodule(model, conv, target)
    oy, ox = (kh - p) // 2, (kw - p) // 2
    n = len(chosen)
    kernel = torch.zeros(n, n_in, kh, kw, dtype=torch.float64, device=w.device)
    kernel[:, :, oy : oy + p, ox : ox + p] = w
    dev, dt = target.weight.device, target.weight.dtype
    target.weight[:n] = kernel.to(dev, dt)
    if target.bias is not None:
        target.bias[:n] = b.to(dev, dt)
    if norm is not None:
        norm.running_mean[:n] = 0.0 if target.bias is not None else -b.to(dev, norm.running_mean.dtype)
        norm.running_var[:n] = 1.0
        if norm.affine:
            norm.weight[:n] = math.sqrt(1.0 + norm.eps)  # (y - m) / sqrt(1 + eps) * sqrt(1 + eps) = y - m
            norm.bias[:n] = 0.0
        else:
            norm.running_var[:n] = 1.0 - norm.eps
    return {
        "conv": conv,
        "bn": bn,
        "atoms": chosen,
        "channels": mode,
        "channel_indices": idx,
        "channel_names": [names[c] for c in idx],
        "in_channels": n_in,
        "kernel_size": [kh, kw],
        "kernel_offset": [oy, ox],
        "centre_shift_px": [(kh - 1) / 2 - oy - (p - 1) / 2, (kw - 1) / 2 - ox - (p - 1) / 2],
        "stride": list(target.stride),
        "padding": list(target.padding) if not isinstance(target.padding, str) else target.padding,
        "input_mean": mean_in.tolist(),
        "input_std": std_in.tolist(),
        "without_patch_norm": None if mode_of_patches == "none" else mode_of_patches,
    }


def torchvision_model(layer: Any, arch: str = "resnet18", **kwargs: Any) -> tuple[nn.Module, dict[str, Any]]:
    """A fresh torchvision ``arch`` (random initialisation, no download) with the layer loaded
    into its first conv by :func:`load_into_torchvision` (``kwargs`` go there).

    Returns:
        ``(model, adaptation)``, the adaptation with ``arch`` added.

    Raises:
        ConfigError: an unknown ``arch``; the errors of :func:`load_into_torchvision`.
    """
    import torchvision

    try:
        model = torchvision.models.get_model(arch, weights=None)
    except ValueError:
        raise ConfigError(f"arch={arch!r} is not a torchvision model; e.g. resnet18, resnet34, resnet50") from None
    info = load_into_torchvision(layer, model, **kwargs)
    return model, {"arch": arch, **info}


def save_torchvision(model: nn.Module, adaptation: dict[str, Any], path: str | os.PathLike, *, layer: Any = None) -> Path:
    """Write ``model``'s ``state_dict`` and the adaptation (``torch.save``, weights-only
    loadable); :func:`load_torchvision` rebuilds it when ``adaptation`` has an ``arch``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": TORCHVISION_FORMAT,
        "format_version": _VERSION,
        "adaptation": adaptation,
        "metadata": layer_metadata(as_layer(layer, without_patch_norm=bool(adaptation.get("without_patch_norm"))), folded=True)
        if layer is not None else None,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    torch.save(payload, path)
    return path


def load_torchvision(path: str | os.PathLike, model: nn.Module | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild a model written by :func:`save_torchvision` (its conv replaced again when the
    adaptation was ``"replace"``). Returns ``(model, payload without the state_dict)``.

    Args:
        path: the file.
        model: the network to load into, for a file saved from a network that
            :func:`load_into_torchvision` adapted (its adaptation names no ``arch``); None:
            built from the file's ``arch`` (files of :func:`torchvision_model` and
            ``dlsr-grasp export --format torchvision``).

    Raises:
        DataFormatError: naming the file, when it is missing, of another format, without an
            architecture and no ``model`` given, or the weights do not fit the architecture.
    """
    import torchvision

    path = Path(path)
    if not path.is_file():
        raise DataFormatError("file not found (write one with `dlsr-grasp export --format torchvision`)", path)
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling errors have many types
        raise DataFormatError(f"cannot read the file ({type(exc).__name__}: {exc})", path) from None
    if not isinstance(d, dict) or d.get("format") != TORCHVISION_FORMAT or d.get("format_version") != _VERSION:
        raise DataFormatError(f"not a dlsr_torch torchvision file (format {TORCHVISION_FORMAT!r}, version {_VERSION})", path)
    info = d.get("adaptation")
    if not isinstance(info, dict) or not {"conv", "in_channels"} <= set(info) or not isinstance(d.get("state_dict"), dict):
        raise DataFormatError("the file's adaptation or state_dict is missing or incomplete (it needs 'conv' and 'in_channels')", path)
    if model is None:
        if "arch" not in info:
            raise DataFormatError("the file names no torchvision architecture (it was saved from a network adapted by "
                                  "load_into_torchvision): pass that network as load_torchvision(path, model=...)", path)
        model = torchvision.models.get_model(info["arch"], weights=None)
    old = model.get_submodule(info["conv"])
    if old.in_channels != info["in_channels"]:
        _set_submodule(model, info["conv"], nn.Conv2d(info["in_channels"], old.out_channels, old.kernel_size, stride=old.stride,
                                                      padding=old.padding, bias=old.bias is not None,
                                                      dtype=old.weight.dtype, device=old.weight.device))
    try:
        model.load_state_dict(d["state_dict"], strict=True)
    except RuntimeError as exc:
        raise DataFormatError(f"weights do not fit {info.get('arch', type(model).__name__)}: {exc}", path) from None
    return model, {k: v for k, v in d.items() if k != "state_dict"}
