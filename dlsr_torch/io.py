"""Trained models on disk: a folder with ``model.safetensors`` and ``model.json``.

``model.json`` holds the library version, the model kind, the full
:class:`~dlsr_torch.pipeline.PipelineConfig`, and a manifest of every tensor (name, shape,
dtype) plus the SHA-256 of the weights file, so that a corrupt, truncated or mismatched folder
is refused with an error that says what is wrong instead of failing deep inside ``torch``.
Loading gives back tensors that are bit-identical to those saved.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import torch

import dlsr_torch
from dlsr_torch.errors import DataFormatError, resolve_device

__all__ = ["save_model", "load_model", "model_extra", "weights_checksum", "strict_json", "WEIGHTS_FILE", "CONFIG_FILE", "FORMAT_VERSION"]

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "model.json"
FORMAT_VERSION = 1


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, torch.Tensor) and value.numel() == 1 and value.dim() == 0:
        value = value.item()
    elif type(value).__module__ == "numpy" and hasattr(value, "item") and getattr(value, "shape", None) == ():
        value = value.item()  # NumPy scalars (np.float32, np.int64, np.bool_) as Python numbers
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def strict_json(payload: Any, indent: int | None = 2) -> str:
    """JSON text of ``payload`` with every NaN or infinite float written as ``null``.

    Python's :func:`json.dumps` writes them as bare ``NaN`` / ``Infinity``, which RFC 8259 does
    not allow and strict readers (``jq``, JavaScript's ``JSON.parse``) refuse. Used for the
    results the CLI and the table scripts write for other programs to read.
    """
    return json.dumps(_finite_or_none(payload), indent=indent, allow_nan=False)


def _replace_atomically(path: Path, write) -> None:
    """``write(tmp)`` to a temporary file beside ``path``, then rename it over ``path``: a
    reader never sees a half-written file, and a failed write leaves the old file as it was."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _config_sha256(config: dict) -> str:
    """SHA-256 of a config dict in a canonical JSON form (sorted keys): the weights were learned
    with exactly this pipeline, so an edit of ``model.json``'s ``config`` is caught at load."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def save_model(model: torch.nn.Module, folder: str | os.PathLike, *, extra: dict[str, Any] | None = None) -> Path:
    """Save a fitted :class:`~dlsr_torch.pipeline.GraspRecognizer` to ``folder``.

    Args:
        model: the fitted model.
        folder: created if absent; existing model files in it are replaced.
        extra: JSON-serialisable metadata stored under ``"extra"`` (e.g. training data, timings);
            NaN and infinite floats are stored as ``null``, NumPy and 0-d tensor scalars as numbers.

    Returns:
        The folder.

    Raises:
        TypeError: ``extra`` holds something JSON cannot write; checked before any file is
            written, so an existing model in ``folder`` is left intact.

    The weights and ``model.json`` are each written to a temporary file and renamed into place,
    the weights first: a save that fails part-way leaves a folder that :func:`load_model`
    refuses (checksum) or the old model, never a mix it accepts.
    """
    from safetensors.torch import save_file

    from dlsr_torch.pipeline import GraspRecognizer

    if not isinstance(model, GraspRecognizer):
        raise TypeError(f"save_model takes a GraspRecognizer, got {type(model).__name__}")
    if not model.is_fitted:
        raise ValueError("the model is not fitted; train it before saving")
    try:
        strict_json(extra or {})
    except (TypeError, ValueError) as exc:
        raise TypeError(f"save_model: extra is not JSON-serialisable ({exc})") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    weights = folder / WEIGHTS_FILE
    metadata = {"library": "dlsr_torch", "version": dlsr_torch.__version__}
    digest: dict[str, str] = {}

    def write_weights(tmp: Path) -> None:
        save_file(tensors, str(tmp), metadata=metadata)
        digest["sha256"] = _sha256(tmp)

    _replace_atomically(weights, write_weights)
    meta = {
        "library": "dlsr_torch",
        "version": dlsr_torch.__version__,
        "format_version": FORMAT_VERSION,
        "kind": type(model).__name__,
        "config": model.config.to_dict(),
        "tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in tensors.items()},
        "weights_sha256": digest["sha256"],
        "config_sha256": _config_sha256(model.config.to_dict()),
        "extra": extra or {},
    }
    text = strict_json(meta) + "\n"
    _replace_atomically(folder / CONFIG_FILE, lambda tmp: tmp.write_text(text))
    return folder


def _read_meta(cfg_path: Path) -> Any:
    """The parsed ``model.json`` (a DataFormatError naming it when it is not JSON)."""
    try:
        return json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"not valid JSON ({exc})", cfg_path) from None


def model_extra(folder: str | os.PathLike) -> dict[str, Any]:
    """The ``extra`` metadata :func:`save_model` stored in a model folder's ``model.json``
    (``{}`` when it has none).

    Raises:
        DataFormatError: naming the file, when ``model.json`` is missing, not JSON, or its
            ``extra`` is not a mapping.
    """
    cfg_path = Path(folder) / CONFIG_FILE
    if not cfg_path.is_file():
        raise DataFormatError(f"missing {CONFIG_FILE}; a model folder holds {CONFIG_FILE} and {WEIGHTS_FILE}", cfg_path)
    meta = _read_meta(cfg_path)
    if not isinstance(meta, dict):
        raise DataFormatError(f"holds a JSON {type(meta).__name__}, not an object; not a dlsr_torch model file", cfg_path)
    extra = meta.get("extra", {})
    if extra is None:
        return {}
    if not isinstance(extra, dict):
        raise DataFormatError(f"'extra' is {type(extra).__name__}, not a mapping", cfg_path)
    return extra


def weights_checksum(folder: str | os.PathLike) -> str | None:
    """The SHA-256 of a model folder's weights as its ``model.json`` records it (None if absent).

    Raises:
        DataFormatError: naming the file, when ``model.json`` is missing or not JSON.
    """
    cfg_path = Path(folder) / CONFIG_FILE
    if not cfg_path.is_file():
        raise DataFormatError(f"missing {CONFIG_FILE}; a model folder holds {CONFIG_FILE} and {WEIGHTS_FILE}", cfg_path)
    meta = _read_meta(cfg_path)
    return meta.get("weights_sha256") if isinstance(meta, dict) else None


def load_model(folder: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> torch.nn.Module:
    """Load a model saved by :func:`save_model`.

    Raises:
        DataFormatError: naming the file, when the folder, ``model.json`` or the weights are
            missing, unreadable, corrupt (checksum), truncated, or do not match the config, or
            when the config was edited after saving (its own checksum; folders saved before
            it existed have none and are not checked).
        DeviceError: ``map_location`` is not a device torch can use here (:func:`dlsr_torch.errors.resolve_device`).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig

    map_location = resolve_device(map_location, "map_location")  # before reading anything
    folder = Path(folder)
    cfg_path, weights = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if folder.is_file():
        raise DataFormatError(f"is a file; a model is a folder holding {CONFIG_FILE} and {WEIGHTS_FILE}", folder)
    if not folder.is_dir():
        raise DataFormatError("model folder does not exist (train one with `dlsr-grasp train`)", folder)
    for p in (cfg_path, weights):
        if not p.is_file():
            raise DataFormatError(f"missing {p.name}; a model folder holds {CONFIG_FILE} and {WEIGHTS_FILE}", p)
    meta = _read_meta(cfg_path)
    if not isinstance(meta, dict) or meta.get("library") != "dlsr_torch":
        raise DataFormatError("not a dlsr_torch model file (no 'library': 'dlsr_torch')", cfg_path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise DataFormatError(f"model format version {meta.get('format_version')!r}; this dlsr_torch reads version {FORMAT_VERSION}", cfg_path)
    if meta.get("kind") != "GraspRecognizer":
        raise DataFormatError(f"unknown model kind {meta.get('kind')!r}", cfg_path)
    if _sha256(weights) != meta.get("weights_sha256"):
        raise DataFormatError("weights do not match the checksum in model.json (corrupt, truncated or from another model)", weights)
    try:
        tensors = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise DataFormatError(f"cannot read the weights ({exc})", weights) from None
    manifest = meta.get("tensors", {})
    if not isinstance(manifest, dict):
        raise DataFormatError(f"'tensors' is {type(manifest).__name__}, not a mapping of tensor names to their shape and dtype", cfg_path)
    if not isinstance(meta.get("extra", {}), dict):
        raise DataFormatError(f"'extra' is {type(meta['extra']).__name__}, not a mapping", cfg_path)
    if set(manifest) != set(tensors):
        raise DataFormatError(
            f"weights hold tensors {sorted(set(tensors) ^ set(manifest))} that model.json does not list (or the reverse)", weights
        )
    for k, spec in manifest.items():
        if not isinstance(spec, dict) or not {"shape", "dtype"} <= set(spec):
            raise DataFormatError(f"tensor manifest entry {k!r} is {spec!r}, not {{'shape': [...], 'dtype': ...}}", cfg_path)
        t = tensors[k]
        if list(t.shape) != spec["shape"] or str(t.dtype).removeprefix("torch.") != spec["dtype"]:
            raise DataFormatError(f"tensor {k!r} is {tuple(t.shape)} {t.dtype}, model.json says {spec}", weights)
    if "config_sha256" in meta and (not isinstance(meta.get("config"), dict) or _config_sha256(meta["config"]) != meta["config_sha256"]):
        raise DataFormatError(
            "the config does not match its checksum: model.json was edited after training, and the weights were "
            "learned with another pipeline (coder, crop size, ...); train a model with the config you want",
            cfg_path,
        )
    try:
        config = PipelineConfig.from_dict(meta["config"])
    except (TypeError, KeyError, ValueError) as exc:
        raise DataFormatError(f"bad config: {exc}", cfg_path) from None
    # buffers resize on load, so check the learned shapes against the config explicitly
    expected = {
        "features.dictionary": [config.n_components, config.n_features],
        "svm.coef_": [8 * config.n_components],
    }
    for k, shape in expected.items():
        if k not in tensors or list(tensors[k].shape) != shape:
            got = list(tensors[k].shape) if k in tensors else "absent"
            raise DataFormatError(f"weights do not fit the model of this config: {k} is {got}, the config needs {shape}", weights)
    model = GraspRecognizer(config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise DataFormatError(f"weights do not fit the model of this config: {exc}", weights) from None
    return model.to(map_location)
