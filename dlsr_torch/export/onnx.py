r"""The fast detector's per-position model as an ONNX graph.

The graph is :class:`~dlsr_torch.detection.scorer.QuadrantScoreNet`, the module
:class:`~dlsr_torch.detection.fast.FastDetector` itself runs on every block of lattice samples
(``detector.scorer``): mean fill of invalid samples, the folded conv, the coder, the polarity
split, the per-quadrant SVM weights and the any-valid map. Inputs and output:

* ``samples`` ``(B, C, H, W)`` float32: the layer's raw channels sampled on a map's lattice;
* ``valid`` ``(B, 1, H, W)`` float32: 1 where a sample is valid, 0 where not;
* ``quadrant_scores`` ``(B, 4, H - p + 1, W - p + 1)`` float32,

with ``B``, ``H``, ``W`` dynamic. The lattice resampling before it and the summed-area window
sums after it (candidate score = ``quad_bias`` + the quadrant sums over the candidate's window)
stay in :class:`FastDetector`; ``quad_bias``, the coder, the patch and crop sizes and the channel
order are in the model's ``metadata_props``.

Exportable coders are ``st``, ``kmt`` and ``omp`` (unrolled, γ steps of argmax, gathers and
elementwise Cholesky updates: :func:`dlsr_torch.coding.unrolled_omp`). LARS, masked LARS and
masked OMP run iterative solvers whose steps depend on the data, through the library coder:
asking for them is a :class:`~dlsr_torch.errors.ConfigError`.

The export uses PyTorch's TorchScript-based exporter (``dynamo=False``): the default dynamo
exporter needs ``onnxscript``, which is not a dependency; the graph has no data-dependent control
flow, so tracing records it exactly.
"""

from __future__ import annotations

import copy
import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dlsr_torch.detection.scorer import EXPORTABLE_CODERS, QuadrantScoreNet
from dlsr_torch.errors import ConfigError, DataFormatError, check_shape

__all__ = ["export_onnx", "OnnxScorer", "ONNX_INPUTS", "ONNX_OUTPUT"]

ONNX_INPUTS = ("samples", "valid")
ONNX_OUTPUT = "quadrant_scores"
#: ONNX opset: 17 has every op the graph uses (Conv, Shrink, MaxPool, ArgMax, GatherElements, Where)
_OPSET = 17


def _scorer_of(obj: Any) -> tuple[QuadrantScoreNet, dict[str, Any]]:
    """The QuadrantScoreNet behind a FastDetector, a GraspRecognizer or the net itself, plus
    what the metadata needs (crop size)."""
    if isinstance(obj, QuadrantScoreNet):
        return obj, {}
    if isinstance(getattr(obj, "scorer", None), QuadrantScoreNet):  # a FastDetector
        if getattr(obj, "proposals", None) is not None:
            _check_exportable(obj.model.features.coder.name)  # its scorer is the proposal model's: refused
        return obj.scorer, {"crop_size": obj.size}
    if hasattr(obj, "features") and hasattr(obj, "svm"):  # a GraspRecognizer
        name = obj.features.coder.name
        _check_exportable(name)
        return QuadrantScoreNet.from_recognizer(obj), {"crop_size": obj.config.crop_size}
    raise TypeError(f"model must be a GraspRecognizer, a FastDetector or a QuadrantScoreNet, got {type(obj).__name__}")


def _check_exportable(name: str) -> None:
    if name not in EXPORTABLE_CODERS:
        raise ConfigError(
            f"coder {name!r} is not exportable to ONNX: its codes come from an iterative solver whose steps depend on the data "
            f"(the fast detector runs it through the library coder); exportable coders: {', '.join(EXPORTABLE_CODERS)}. "
            "Detect with FastDetector in PyTorch, or train with coder st, kmt or omp"
        )


def export_onnx(model: Any, path: str | os.PathLike, *, opset_version: int = _OPSET, check: bool = True) -> Path:
    """Write the fast detector's per-position model to ``path`` (float32).

    Args:
        model: a fitted ``GraspRecognizer``, a ``FastDetector`` (its ``scorer`` is exported: the
            very module the detector runs, cast to float32 if the detector is float64) or a
            ``QuadrantScoreNet``.
        path: the ``.onnx`` file (its folder is created).
        opset_version: ONNX opset (17 by default).
        check: run ``onnx.checker.check_model`` on the result.

    Returns:
        ``path``.

    Raises:
        ConfigError: the coder is not exportable (LARS, masked LARS, masked OMP); the message names
            the exportable ones.
        NotFittedError: the model is not fitted. ImportError: ``onnx`` is not installed.
    """
    try:
        import onnx
    except ImportError:
        raise ImportError("export_onnx needs the onnx package: pip install 'dlsr_torch[export]'") from None
    net, extra = _scorer_of(model)
    _check_exportable(net.coder.name)
    if net.weight.dtype != torch.float32 or net.weight.device.type != "cpu":
        net = copy.deepcopy(net).float().cpu()
    net = net.eval()
    p = net.patch_size
    side = 32 + p - 1  # one block of the detector; H and W are dynamic
    g = torch.Generator().manual_seed(0)
    samples = torch.randn(1, net.n_channels, side, side, generator=g)
    valid = (torch.rand(1, 1, side, side, generator=g) > 0.1).float()
    buffer = io.BytesIO()
    # the scores are (B, 4, H - p + 1, W - p + 1): their own size names, so that the graph does
    # not declare them the inputs' H x W
    axes = {name: {0: "B", 2: "H", 3: "W"} for name in ONNX_INPUTS} | {ONNX_OUTPUT: {0: "B", 2: "H_out", 3: "W_out"}}
    with warnings.catch_warnings():
        # the TorchScript exporter's deprecation notice and tracer notes on shape arithmetic
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (samples, valid),
            buffer,
            dynamo=False,
            input_names=list(ONNX_INPUTS),
            output_names=[ONNX_OUTPUT],
            opset_version=opset_version,
            dynamic_axes=axes,
        )
    proto = onnx.load_from_string(buffer.getvalue())
    import dlsr_torch
    from dlsr_torch.export._layer import coder_info

    meta = {
        "library": "dlsr_torch",
        "version": dlsr_torch.__version__,
        "graph": "QuadrantScoreNet: per-position quadrant scores of the fast detector",
        "coder": json.dumps(coder_info(net)),
        "n_atoms": str(net.n_atoms),
        "n_channels": str(net.n_channels),
        "patch_size": str(p),
        "quad_bias": repr(float(net.quad_bias)),
        "quadrant_order": "top-left, top-right, bottom-left, bottom-right",
        "inputs": "samples (B, C, H, W) raw channels on the lattice; valid (B, 1, H, W) 1 = valid, 0 = missing",
        "output": "quadrant_scores (B, 4, H - p + 1, W - p + 1); a candidate scores quad_bias + its window's quadrant sums",
        "flops_per_position": repr(net.flops(1)),
        **{k: str(v) for k, v in extra.items()},
    }
    if net.n_channels == 8:
        from dlsr_torch.channels import CHANNEL_NAMES

        meta["channel_order"] = json.dumps(list(CHANNEL_NAMES))
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    proto.producer_name = "dlsr_torch"
    if check:
        onnx.checker.check_model(proto)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(path))
    return path


class OnnxScorer(nn.Module):
    """An exported graph run by onnxruntime, in the place of ``FastDetector.scorer``.

    ``detector.scorer = OnnxScorer(path)`` makes :class:`FastDetector` score every block with
    onnxruntime instead of PyTorch (what the parity benchmark measures); ``forward`` takes and
    returns torch tensors like :class:`QuadrantScoreNet`'s, and ``quad_bias`` and
    :meth:`flops` come from the model's metadata.

    Args:
        path: an ``.onnx`` file written by :func:`export_onnx`.
        providers: onnxruntime execution providers (default CPU).

    Raises:
        DataFormatError: naming the file, when it is not a dlsr_torch quadrant-score graph.
        ImportError: onnxruntime is not installed.
    """

    def __init__(self, path: str | os.PathLike, providers: list[str] | None = None):
        super().__init__()
        try:
            import onnxruntime as ort
        except ImportError:
            raise ImportError("OnnxScorer needs onnxruntime: pip install 'dlsr_torch[export]'") from None
        path = Path(path)
        if not path.is_file():
            raise DataFormatError("ONNX file not found (write one with `dlsr-grasp export --format onnx`)", path)
        opts = ort.SessionOptions()
        self.session = ort.InferenceSession(str(path), opts, providers=providers or ["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("library") != "dlsr_torch" or "quad_bias" not in meta:
            raise DataFormatError("not a dlsr_torch quadrant-score graph (no dlsr_torch metadata)", path)
        self.metadata = dict(meta)
        self.patch_size = int(meta["patch_size"])
        self.n_channels = int(meta["n_channels"])
        self.register_buffer("quad_bias", torch.tensor(float(meta["quad_bias"])))
        self._flops = float(meta["flops_per_position"])

    def flops(self, n_positions: int) -> float:
        return self._flops * n_positions

    def forward(self, samples: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        check_shape(samples, "samples", (None, self.n_channels, None, None))
        check_shape(valid, "valid", (samples.shape[0], 1, samples.shape[2], samples.shape[3]))
        feed = {
            "samples": np.ascontiguousarray(samples.detach().cpu().float().numpy()),
            "valid": np.ascontiguousarray(valid.detach().cpu().float().numpy()),
        }
        out = self.session.run([ONNX_OUTPUT], feed)[0]
        return torch.from_numpy(out).to(device=samples.device, dtype=samples.dtype)

    def extra_repr(self) -> str:
        return f"coder={self.metadata.get('coder')}, patch_size={self.patch_size}, n_channels={self.n_channels}"
