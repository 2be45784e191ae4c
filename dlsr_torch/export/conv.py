r"""A learned layer as a standalone ``nn.Conv2d`` with standardization and ZCA folded in.

For a fitted layer (standardizer ``μ, σ``, ZCA ``m, W``, dictionary ``D`` ``(K, P)``),
:func:`dlsr_torch.detection.folding.whitened_conv` composes the three affine steps into one
``Conv2d(C, K, p)`` with weight ``D Wᵀ diag(1/σ)`` reshaped to ``(K, C, p, p)`` and bias
``-(μ/σ + m) W Dᵀ`` (see :mod:`dlsr_torch.detection.folding` for the algebra):

.. math::

    \operatorname{conv}(x)[k, i, j] = \operatorname{whiten}(\operatorname{standardize}(x_{ij})) \cdot d_k,

``x_ij`` the ``p x p`` patch whose top-left pixel is ``(i, j)`` (stride 1, no padding: an
``H x W`` input gives ``(H - p + 1) x (W - p + 1)`` outputs). The input is the layer's raw
channels (for the first layer, those of :func:`dlsr_torch.channels.rgbd_to_channels`: R, G, B
in ``[0, 1]``, gray, depth in metres, normals). Missing pixels are not a zero: set them to the
channel mean ``μ_c`` (``channel_mean`` in the files), which standardizes to exactly 0, the way
the pipeline treats a masked entry.

This module builds on ``whitened_conv`` (the folding is not repeated here) and adds a file
format: :func:`save_conv2d` writes a ``torch.save`` dict of tensors, ints and strings only, so
:func:`load_conv2d` reads it with ``weights_only=True``.

Symbols: C channels, p patch side, P = C p², K atoms.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dlsr_torch.errors import DataFormatError, DTypeError
from dlsr_torch.export._layer import as_layer, layer_metadata

__all__ = ["to_conv2d", "save_conv2d", "load_conv2d", "CONV_FORMAT"]

CONV_FORMAT = "dlsr_torch.conv2d"
_VERSION = 1


def _check_dtype(dtype: torch.dtype | None) -> torch.dtype:
    dtype = dtype or torch.float32
    if dtype not in (torch.float32, torch.float64):
        raise DTypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    return dtype


def to_conv2d(layer: Any, dtype: torch.dtype | None = None, *, without_patch_norm: bool = False) -> nn.Conv2d:
    """The fitted layer as ``Conv2d(C, K, p)``: whitened-patch correlations with every atom.

    Args:
        layer: a fitted layer (``DLSRFeatures``, a stacked ``DictionaryLayer``, the layer of an
            unfolded safetensors file) or a ``GraspRecognizer`` (its ``features``).
        dtype: parameter dtype, float32 (default) or float64; the folding runs in float64.
        without_patch_norm: export a layer that normalizes each patch all the same (see
            :func:`~dlsr_torch.export._layer.as_layer`: the conv is its map with each patch
            centred per channel, not divided by its spread).

    Returns:
        a frozen ``nn.Conv2d`` (``requires_grad=False``; call ``requires_grad_()`` to fine-tune)
        with weight ``(K, C, p, p)`` and bias ``(K,)``.

    Raises:
        TypeError: ``layer`` is not a layer. NotFittedError: not fitted. DTypeError: bad dtype.
        ConfigError: the layer normalizes each patch and ``without_patch_norm`` is False.
    """
    from dlsr_torch.detection.folding import whitened_conv

    return whitened_conv(as_layer(layer, without_patch_norm=without_patch_norm), _check_dtype(dtype))


def save_conv2d(layer: Any, path: str | os.PathLike, *, dtype: torch.dtype | None = None, without_patch_norm: bool = False) -> Path:
    """Write :func:`to_conv2d` of ``layer`` to ``path`` (``torch.save``, weights-only loadable).

    The file holds ``weight``, ``bias``, ``channel_mean`` ``(C,)`` (the fill value of missing
    pixels), the conv's sizes and the layer metadata of :func:`layer_metadata` (channel order,
    patch layout, coder, standardization values marked folded, ``patch_norm``, library version).
    ``without_patch_norm`` as in :func:`to_conv2d`.

    Returns:
        ``path``.
    """
    layer = as_layer(layer, without_patch_norm=without_patch_norm)
    conv = to_conv2d(layer, dtype, without_patch_norm=without_patch_norm)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CONV_FORMAT,
        "format_version": _VERSION,
        "in_channels": conv.in_channels,
        "out_channels": conv.out_channels,
        "kernel_size": conv.kernel_size[0],
        "weight": conv.weight.detach().cpu().contiguous(),
        "bias": conv.bias.detach().cpu().contiguous(),
        "channel_mean": layer.standardizer.mean_.detach().cpu().to(conv.weight.dtype),
        "metadata": layer_metadata(layer, folded=True),
    }
    torch.save(payload, path)
    return path


def load_conv2d(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> tuple[nn.Conv2d, dict[str, Any]]:
    """Read a file of :func:`save_conv2d`.

    Returns:
        the ``nn.Conv2d`` (parameters bit-identical to those saved, frozen) and a dict with
        ``channel_mean`` ``(C,)`` and ``metadata``.

    Raises:
        DataFormatError: naming the file, when it is missing, not a dlsr_torch conv file, or its
            tensors do not fit its sizes.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError("conv file not found (write one with `dlsr-grasp export --format conv`)", path)
    try:
        d = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # unpickling errors have many types
        raise DataFormatError(f"cannot read the conv file ({type(exc).__name__}: {exc})", path) from None
    if not isinstance(d, dict) or d.get("format") != CONV_FORMAT:
        raise DataFormatError(f"not a dlsr_torch conv file (no 'format': {CONV_FORMAT!r})", path)
    if d.get("format_version") != _VERSION:
        raise DataFormatError(f"conv file version {d.get('format_version')!r}; this dlsr_torch reads version {_VERSION}", path)
    missing = [key for key in ("in_channels", "out_channels", "kernel_size", "weight", "bias", "channel_mean", "metadata") if key not in d]
    if missing:  # a damaged or hand-made file: named, not a KeyError
        raise DataFormatError(f"conv file lacks {', '.join(repr(m) for m in missing)}", path)
    c, k, p = d["in_channels"], d["out_channels"], d["kernel_size"]
    w, b = d["weight"], d["bias"]
    if tuple(w.shape) != (k, c, p, p) or tuple(b.shape) != (k,) or tuple(d["channel_mean"].shape) != (c,):
        raise DataFormatError(
            f"tensors do not fit the sizes in the file: weight {tuple(w.shape)}, bias {tuple(b.shape)}, "
            f"channel_mean {tuple(d['channel_mean'].shape)} for Conv2d({c}, {k}, {p})", path
        )
    conv = nn.Conv2d(c, k, p, bias=True, device=w.device, dtype=w.dtype)
    with torch.no_grad():
        conv.weight.copy_(w)
        conv.bias.copy_(b)
    conv.requires_grad_(False)
    return conv, {"channel_mean": d["channel_mean"], "metadata": d["metadata"]}
