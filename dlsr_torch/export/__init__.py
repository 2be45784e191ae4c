"""Trained layers and detectors out of dlsr_torch: a conv, a torchvision first layer, a
self-describing safetensors file, an ONNX graph.

* ``conv``: ``Conv2d(C, K, p)`` with standardization and ZCA folded in (:mod:`.conv`;
  read back with :func:`load_conv2d`);
* ``torchvision``: a torchvision model (ResNet-18) whose ``conv1`` / ``bn1`` hold the atoms, every
  adaptation of channels and kernel size stated in :mod:`.torchvision` (:func:`load_torchvision`);
* ``safetensors``: the folded conv, or the separate steps, with the shapes and the preprocessing
  in the metadata (:mod:`.safetensors`; :func:`load_safetensors`);
* ``onnx``: the fast detector's per-position model,
  :class:`~dlsr_torch.detection.scorer.QuadrantScoreNet` (:mod:`.onnx`; run it with
  onnxruntime, or inside the detector with :class:`OnnxScorer`).

Every function takes "a fitted layer" — anything with ``standardizer``, ``whitening``,
``dictionary`` ``(K, P)``, ``config.n_channels``, ``config.patch_size`` and ``is_fitted`` (a
``DLSRFeatures``, a stacked ``DictionaryLayer``) — or a ``GraspRecognizer`` (its features);
ONNX needs the recognizer (or its ``FastDetector``), since the graph ends in the SVM.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from dlsr_torch.errors import ConfigError
from dlsr_torch.export.conv import load_conv2d, save_conv2d, to_conv2d
from dlsr_torch.export.onnx import ONNX_INPUTS, ONNX_OUTPUT, OnnxScorer, export_onnx
from dlsr_torch.export.safetensors import LoadedLayer, load_safetensors, save_safetensors
from dlsr_torch.export.torchvision import load_into_torchvision, load_torchvision, save_torchvision, torchvision_model

__all__ = [
    "FORMATS",
    "export",
    "to_conv2d",
    "save_conv2d",
    "load_conv2d",
    "load_into_torchvision",
    "torchvision_model",
    "save_torchvision",
    "load_torchvision",
    "save_safetensors",
    "load_safetensors",
    "LoadedLayer",
    "export_onnx",
    "OnnxScorer",
]

FORMATS = ("conv", "torchvision", "safetensors", "onnx")


def export(model: Any, format: str, path: str | os.PathLike, **options: Any) -> dict[str, Any]:
    """Write ``model`` to ``path`` in ``format`` (one of :data:`FORMATS`); what ``dlsr-grasp export`` runs.

    Args:
        model: a fitted ``GraspRecognizer`` (or a fitted layer, for conv, torchvision, safetensors).
        format: ``conv``, ``torchvision``, ``safetensors`` or ``onnx``.
        path: the file to write.
        options: ``torchvision``: ``arch`` and the keywords of :func:`load_into_torchvision`;
            ``safetensors``: ``folded``; ``conv``: ``dtype``; conv, torchvision and safetensors:
            ``without_patch_norm`` (export a model that normalizes each patch all the same; see
            :func:`to_conv2d`).

    Returns:
        a JSON-serialisable summary (``format``, ``out``, and what was written).

    Raises:
        ConfigError: an unknown format, or the errors of the chosen export.
    """
    if format not in FORMATS:
        raise ConfigError(f"format: unknown export format {format!r}; expected one of {', '.join(FORMATS)}")
    out: dict[str, Any] = {"format": format, "out": str(Path(path))}
    if format == "conv":
        save_conv2d(model, path, **options)
        conv, _ = load_conv2d(path)
        out["conv"] = {"in_channels": conv.in_channels, "out_channels": conv.out_channels, "kernel_size": conv.kernel_size[0]}
    elif format == "torchvision":
        net, info = torchvision_model(model, **options)
        save_torchvision(net, info, path, layer=model)
        out["adaptation"] = info
    elif format == "safetensors":
        save_safetensors(model, path, **options)
        loaded = load_safetensors(path)
        out["tensors"] = loaded.metadata["tensors"]
        out["folded"] = loaded.folded
    else:
        export_onnx(model, path, **options)
        out["inputs"], out["output"] = list(ONNX_INPUTS), ONNX_OUTPUT
    return out
