"""Trained layers and detectors out of dlsr_torch: a conv, a torchvision first layer, a
self-describing safetensors file, an ONNX graph.

=============  =====================================================  ==========================
format         what is written                                         read back with
=============  =====================================================  ==========================
conv           ``Conv2d(C, K, p)`` with standardization + ZCA folded   :func:`load_conv2d`
torchvision    a torchvision model (ResNet-18) whose ``conv1``/``bn1``  :func:`load_torchvision`
               hold the atoms (adaptations: :mod:`.torchvision`)
safetensors    the folded conv (or the separate steps) with shapes     :func:`load_safetensors`
               and preprocessing in the metadata
onnx           the fast detector's per-position model                  onnxruntime,
               (:class:`~dlsr_torch.detection.scorer.QuadrantScoreNet`) :class:`OnnxScorer`
=============  =====================================================  ==========================

Every function takes "a fitted layer" — anything with ``standardizer``, ``whitening``,
``dictionary`` ``(K, P)``, ``config.n_channels``, ``config.patch_size`` and ``is_fitted`` (a
``DLSRFeatures``, a stacked ``DictionaryLayer``) — or a ``GraspRecognizer`` (its features);
ONNX needs the recognizer (or its ``FastDetector``), since the graph ends in the SVM.
"""

from __future__ import annotations

from dlsr_torch.export.conv import load_conv2d, save_conv2d, to_conv2d
from dlsr_torch.export.safetensors import LoadedLayer, load_safetensors, save_safetensors
from dlsr_torch.export.torchvision import load_into_torchvision, load_torchvision, save_torchvision, torchvision_model

__all__ = [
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
]
