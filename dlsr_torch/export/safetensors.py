r"""A learned layer as a ``.safetensors`` file whose metadata says how to use it.

Two layouts, told apart by the metadata key ``folded``:

* **folded** (default): ``weight`` ``(K, C, p, p)`` and ``bias`` ``(K,)`` of the conv of
  :func:`dlsr_torch.export.to_conv2d` (standardization and ZCA folded in), and ``channel_mean``
  ``(C,)``, the value that stands for a missing pixel;
* **unfolded**: the steps themselves, ``standardizer.mean`` / ``standardizer.std`` ``(C,)``,
  ``whitening.mean`` ``(P,)``, ``whitening.matrix`` ``(P, P)`` and ``dictionary`` ``(K, P)``, all in
  their training dtypes; the loaded layer folds into the same conv bit for bit.

safetensors metadata is a flat ``str -> str`` map; every value here is a JSON document:
``format`` (``"dlsr_torch.layer"``), ``format_version``, ``folded``, ``library``, ``version``,
``n_channels``, ``patch_size``, ``n_atoms``, ``n_features``, ``channel_order``, ``patch_layout``,
``coder`` (name and its parameter, e.g. ``{"name": "st", "tau": 0.1}``), ``standardization``
(per-channel ``mean`` and ``std`` and whether they are folded), ``whitening`` (ZCA, ``eps``,
folded or not), ``missing_pixels``, ``conv`` (stride, padding, what an output is) and
``tensors`` (name -> shape and dtype), so a reader without dlsr_torch knows the shapes and the
preprocessing from ``safe_open(path).metadata()`` alone.

Symbols: C channels, p patch side, P = C p², K atoms.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import torch
from torch import nn

from dlsr_torch.errors import DataFormatError, DTypeError
from dlsr_torch.export._layer import as_layer, layer_metadata

__all__ = ["SAFETENSORS_FORMAT", "LoadedLayer", "save_safetensors", "load_safetensors"]

SAFETENSORS_FORMAT = "dlsr_torch.layer"
_VERSION = 1
_FOLDED = ("weight", "bias", "channel_mean")
_UNFOLDED = ("standardizer.mean", "standardizer.std", "whitening.mean", "whitening.matrix", "dictionary")


def save_safetensors(layer: Any, path: str | os.PathLike, *, folded: bool = True, dtype: torch.dtype | None = None,
                     without_patch_norm: bool = False) -> Path:
    """Write a fitted layer to ``path`` with its description in the metadata.

    Args:
        layer: a fitted layer or a ``GraspRecognizer`` (its ``features``).
        path: the ``.safetensors`` file (its folder is created).
        folded: write the folded conv (True) or the separate steps (False).
        dtype: with ``folded``, the dtype of the conv tensors (float32 by default); the unfolded
            layout keeps every tensor in its own dtype, so it reloads bit-identical.
        without_patch_norm: write a layer that normalizes each patch all the same. Folded, the
            conv is its map with each patch centred, not divided by its spread
            (:func:`dlsr_torch.export.to_conv2d`);
            unfolded, the steps are exact and the metadata's ``patch_norm`` says how to
            normalize each patch between them (the loaded layer keeps it).

    Returns:
        ``path``.

    Raises:
        TypeError: not a layer. NotFittedError: not fitted. DTypeError: bad dtype.
        ConfigError: the layer normalizes each patch and ``without_patch_norm`` is False.
    """
    from safetensors.torch import save_file

    from dlsr_torch.export.conv import to_conv2d

    layer = as_layer(layer, without_patch_norm=without_patch_norm)
    if folded:
        conv = to_conv2d(layer, dtype, without_patch_norm=without_patch_norm)
        tensors = {
            "weight": conv.weight.detach(),
            "bias": conv.bias.detach(),
            "channel_mean": layer.standardizer.mean_.detach().to(conv.weight.dtype),
        }
    else:
        if dtype is not None:
            raise DTypeError("dtype applies to the folded layout only; the unfolded one keeps the training dtypes (pass folded=True)")
        tensors = {
            "standardizer.mean": layer.standardizer.mean_.detach(),
            "standardizer.std": layer.standardizer.std_.detach(),
            "whitening.mean": layer.whitening.mean_.detach(),
            "whitening.matrix": layer.whitening.whitening_.detach(),
            "dictionary": layer.dictionary.detach(),
        }
    tensors = {k: v.cpu().contiguous() for k, v in tensors.items()}
    meta = layer_metadata(layer, folded=folded)
    meta.update(
        format=SAFETENSORS_FORMAT,
        format_version=_VERSION,
        folded=bool(folded),
        tensors={k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in tensors.items()},
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata={k: json.dumps(v) for k, v in meta.items()})
    return path


class _Standardizer(SimpleNamespace):
    """The read-only standardizer of a loaded layer (what the folding reads)."""

    def mean_features(self) -> torch.Tensor:
        return self.mean_.repeat_interleave(self.patch_size * self.patch_size)

    def std_features(self) -> torch.Tensor:
        return self.std_.repeat_interleave(self.patch_size * self.patch_size)


@dataclass
class LoadedLayer:
    """What :func:`load_safetensors` gives back.

    Attributes:
        tensors: the file's tensors, bit-identical to those written.
        metadata: the decoded metadata (see the module docstring).
        config: ``n_channels``, ``patch_size``, ``n_features`` of the layer.
        standardizer, whitening, dictionary: the steps, for an unfolded file (None when folded);
            with them the object is itself a fitted layer: :func:`dlsr_torch.export.to_conv2d`
            and :func:`save_safetensors` take it.
    """

    tensors: dict[str, torch.Tensor]
    metadata: dict[str, Any]
    config: SimpleNamespace
    standardizer: Any = None
    whitening: Any = None
    dictionary: torch.Tensor | None = None
    coder: Any = field(default=None, repr=False)

    @property
    def folded(self) -> bool:
        return bool(self.metadata["folded"])

    @property
    def is_fitted(self) -> bool:
        return not self.folded

    @property
    def channel_names(self) -> list[str]:
        return list(self.metadata["channel_order"])

    @property
    def channel_mean(self) -> torch.Tensor:
        """``(C,)`` the fill value of missing pixels."""
        return self.tensors["channel_mean"] if self.folded else self.tensors["standardizer.mean"]

    def conv(self, dtype: torch.dtype | None = None) -> nn.Conv2d:
        """The folded ``Conv2d(C, K, p)``: the stored one (bit-identical) for a folded file, the
        folding of the stored steps for an unfolded one (float32 unless ``dtype``)."""
        if not self.folded:
            from dlsr_torch.export.conv import to_conv2d

            return to_conv2d(self, dtype)
        w, b = self.tensors["weight"], self.tensors["bias"]
        k, c, p, _ = w.shape
        conv = nn.Conv2d(c, k, p, bias=True, dtype=w.dtype)
        with torch.no_grad():
            conv.weight.copy_(w)
            conv.bias.copy_(b)
        conv.requires_grad_(False)
        return conv.to(dtype) if dtype is not None else conv


def load_safetensors(path: str | os.PathLike) -> LoadedLayer:
    """Read a file of :func:`save_safetensors` (CPU tensors).

    Raises:
        DataFormatError: naming the file, when it is missing, unreadable, not a dlsr_torch layer,
            or its tensors disagree with the shapes its metadata lists.
    """
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise DataFormatError("safetensors file not found (write one with `dlsr-grasp export --format safetensors`)", path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            raw = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise DataFormatError(f"cannot read the safetensors file ({exc})", path) from None
    try:
        meta = {k: json.loads(v) for k, v in raw.items()}
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"metadata is not the JSON dlsr_torch writes ({exc})", path) from None
    if meta.get("format") != SAFETENSORS_FORMAT:
        raise DataFormatError(f"not a dlsr_torch layer file (metadata 'format' is {meta.get('format')!r}, expected {SAFETENSORS_FORMAT!r})", path)
    if meta.get("format_version") != _VERSION:
        raise DataFormatError(f"layer file version {meta.get('format_version')!r}; this dlsr_torch reads version {_VERSION}", path)
    folded = bool(meta.get("folded"))
    want = _FOLDED if folded else _UNFOLDED
    manifest = meta.get("tensors", {})
    if set(tensors) != set(want) or set(manifest) != set(want):
        raise DataFormatError(f"a {'folded' if folded else 'unfolded'} layer file holds {list(want)}; this one holds {sorted(tensors)}", path)
    missing = [key for key in ("n_channels", "patch_size", "n_atoms", "channel_order") if key not in meta]
    if missing or any(not isinstance(spec, dict) or not {"shape", "dtype"} <= set(spec) for spec in manifest.values()):
        raise DataFormatError(f"metadata lacks {', '.join(repr(m) for m in missing) or 'a tensor shape or dtype'}", path)
    for k, spec in manifest.items():
        t = tensors[k]
        if list(t.shape) != spec["shape"] or str(t.dtype).removeprefix("torch.") != spec["dtype"]:
            raise DataFormatError(f"tensor {k!r} is {tuple(t.shape)} {t.dtype}, the metadata says {spec}", path)
    c, p, k_atoms = int(meta["n_channels"]), int(meta["patch_size"]), int(meta["n_atoms"])
    expected = {"weight": [k_atoms, c, p, p], "bias": [k_atoms], "channel_mean": [c], "standardizer.mean": [c], "standardizer.std": [c],
                "whitening.mean": [c * p * p], "whitening.matrix": [c * p * p, c * p * p], "dictionary": [k_atoms, c * p * p]}
    for name in want:
        if list(tensors[name].shape) != expected[name]:
            raise DataFormatError(f"tensor {name!r} is {tuple(tensors[name].shape)}; n_channels={c}, patch_size={p}, n_atoms={k_atoms} need {expected[name]}", path)
    config = SimpleNamespace(n_channels=c, patch_size=p, n_features=c * p * p, n_components=k_atoms)
    out = LoadedLayer(tensors=tensors, metadata=meta, config=config)
    if meta.get("coder"):
        out.coder = SimpleNamespace(**{"alpha": 0.1, "n_nonzero_coefs": 5, "tau": 0.0, **meta["coder"]})
    if not folded:
        norm = meta.get("patch_norm") or {"mode": "none"}
        out.standardizer = _Standardizer(mean_=tensors["standardizer.mean"], std_=tensors["standardizer.std"], patch_size=p,
                                         patch_norm=norm["mode"], patch_eps=norm.get("eps"))
        eps = meta.get("whitening", {}).get("eps")
        out.whitening = SimpleNamespace(mean_=tensors["whitening.mean"], whitening_=tensors["whitening.matrix"], eps=eps)
        out.dictionary = tensors["dictionary"]
    return out
