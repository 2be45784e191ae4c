"""What every export reads from "a fitted layer", checked once at the public boundary.

A fitted layer is anything with ``standardizer`` (``mean_``, ``std_`` and ``mean_features()`` /
``std_features()``), ``whitening`` (``mean_``, ``whitening_``), ``dictionary`` ``(K, P)``,
``config.n_channels``, ``config.patch_size`` and ``is_fitted`` — what
:func:`dlsr_torch.detection.folding.folded_affine` reads: a
:class:`~dlsr_torch.pipeline.DLSRFeatures`, a stacked ``DictionaryLayer``, or the layer of a
``safetensors`` file written unfolded. A :class:`~dlsr_torch.pipeline.GraspRecognizer` stands
for its ``features``. An optional ``coder`` (a :class:`~dlsr_torch.coding.natural.Coder`) is
recorded in the metadata of the files written.
"""

from __future__ import annotations

from typing import Any

from dlsr_torch.errors import ConfigError, NotFittedError

__all__ = ["LAYER_ATTRIBUTES", "as_layer", "channel_names", "coder_info", "layer_metadata", "patch_norm_of"]

LAYER_ATTRIBUTES = ("standardizer", "whitening", "dictionary", "config.n_channels", "config.patch_size", "is_fitted")


def _missing(obj: Any) -> list[str]:
    out = []
    for name in LAYER_ATTRIBUTES:
        cur = obj
        for part in name.split("."):
            if not hasattr(cur, part):
                out.append(name)
                break
            cur = getattr(cur, part)
    return out


def patch_norm_of(layer: Any) -> str:
    """The layer's per-patch normalization (``"none"``, ``"center"`` or ``"standardize"``)."""
    return str(getattr(layer.standardizer, "patch_norm", "none"))


def as_layer(obj: Any, name: str = "layer", *, without_patch_norm: bool = False) -> Any:
    """The fitted layer behind ``obj`` (``obj`` itself, or a recognizer's ``features``).

    Args:
        obj: a fitted layer or a ``GraspRecognizer``.
        name: what error messages call it.
        without_patch_norm: accept a layer that normalizes each patch (``patch_norm``). The
            exports then hold its folded filters, ``D (Π W)ᵀ diag(1/σ)``
            (:func:`dlsr_torch.detection.folding.folded_affine`): the layer's map with each
            patch centred per channel but not divided by its spread. For ``"center"`` that is the
            layer's own map on every patch with no missing pixel; for ``"standardize"`` the
            per-patch division is left out. The metadata records the mode.

    Raises:
        TypeError: ``obj`` has none of the layer attributes (naming the missing ones).
        NotFittedError: the layer is not fitted.
        ConfigError: the layer normalizes each patch and ``without_patch_norm`` is False: one
            conv cannot.
    """
    layer = obj
    if _missing(obj) and hasattr(obj, "features") and not _missing(obj.features):
        layer = obj.features
    if getattr(layer, "folded", False) is True:
        raise ConfigError(
            f"{name} was loaded from a folded safetensors file: it holds only the conv (use its .conv()); "
            "write the layer with folded=False to keep the steps it can be folded or exported from again"
        )
    missing = _missing(layer)
    if missing:
        raise TypeError(
            f"{name} must be a fitted layer (a DLSRFeatures, a stacked DictionaryLayer or a GraspRecognizer); "
            f"{type(obj).__name__} has no {', '.join(missing)}"
        )
    if not layer.is_fitted:
        raise NotFittedError(f"{name} ({type(layer).__name__}) is not fitted; fit it (or train a model with `dlsr-grasp train`) before exporting")
    norm = patch_norm_of(layer)
    if norm != "none" and not without_patch_norm:
        raise ConfigError(
            f"{name} normalizes each patch (patch_norm={norm!r}): one Conv2d cannot do that (a per-position mean"
            f"{' and scale' if norm == 'standardize' else ' over the valid pixels'}), so it is not exported as one; "
            "the fast detector and export_onnx (QuadrantScoreNet) run it with the patches normalized. To export its "
            "filters all the same (each patch centred, not divided by its spread), pass without_patch_norm=True "
            "(`dlsr-grasp export --without-patch-norm`)"
        )
    return layer


def channel_names(layer: Any) -> list[str]:
    """Names of the input channels: the layer's ``channel_names`` if it has them, the 8 RGB-D
    channels of :data:`dlsr_torch.channels.CHANNEL_NAMES` for an 8-channel layer, else ``c0 …``."""
    from dlsr_torch.channels import CHANNEL_NAMES

    n = int(layer.config.n_channels)
    names = getattr(layer, "channel_names", None)
    if names is not None and len(names) == n:
        return [str(c) for c in names]
    if n == len(CHANNEL_NAMES):
        return list(CHANNEL_NAMES)
    return [f"c{i}" for i in range(n)]


def coder_info(obj: Any) -> dict[str, Any] | None:
    """The coder's name and the one hyper-parameter it reads, or None when there is no coder."""
    coder = getattr(obj, "coder", None)
    if coder is None or not hasattr(coder, "name"):
        return None
    info: dict[str, Any] = {"name": coder.name}
    if coder.name in ("lars", "mlars"):
        info["alpha"] = float(coder.alpha)
    elif coder.name in ("omp", "momp"):
        info["n_nonzero_coefs"] = int(coder.n_nonzero_coefs)
    elif coder.name == "st":
        info["tau"] = float(coder.tau)
    return info


def layer_metadata(layer: Any, *, folded: bool, coder_source: Any = None) -> dict[str, Any]:
    """JSON-serialisable description of an exported layer: shapes, channel order, patch layout,
    coder, standardization and whitening (their values, or the fact they are folded), version.

    Args:
        layer: a fitted layer (checked by the caller).
        folded: whether the file holds the folded conv (True) or the separate steps.
        coder_source: where to read the coder from (default: the layer).
    """
    import dlsr_torch

    cfg = layer.config
    k, p_len = (int(s) for s in layer.dictionary.shape)
    eps = getattr(layer.whitening, "eps", None)
    return {
        "library": "dlsr_torch",
        "version": dlsr_torch.__version__,
        "n_channels": int(cfg.n_channels),
        "patch_size": int(cfg.patch_size),
        "n_atoms": k,
        "n_features": p_len,
        "channel_order": channel_names(layer),
        "patch_layout": "conv order: (C, p, p) flattened, channel slowest (a dictionary row is a conv filter)",
        "coder": coder_info(layer if coder_source is None else coder_source),
        # mean_ / std_ are float64; Python floats print and parse back exactly in JSON
        "standardization": {
            "kind": "per-channel",
            "mean": [float(v) for v in layer.standardizer.mean_.double().cpu()],
            "std": [float(v) for v in layer.standardizer.std_.double().cpu()],
            "folded": bool(folded),
        },
        "whitening": {"kind": "zca", "eps": None if eps is None else float(eps), "folded": bool(folded)},
        "patch_norm": _patch_norm_metadata(layer, folded),
        "missing_pixels": "set invalid pixels to the channel mean (standardized 0, as the pipeline's masked entries)",
        "conv": {"stride": 1, "padding": 0, "dilation": 1,
                 "output": "out[k, i, j] = whiten(standardize(patch with top-left pixel (i, j))) . d_k"},
    }


def _patch_norm_metadata(layer: Any, folded: bool) -> dict[str, Any]:
    """The ``patch_norm`` entry of :func:`layer_metadata`: the mode, its eps, and what the file holds of it."""
    norm = patch_norm_of(layer)
    if norm == "none":
        return {"mode": "none"}
    eps = getattr(layer.standardizer, "patch_eps", None)
    return {
        "mode": norm,
        "eps": None if eps is None else float(eps),
        "in_file": ("no: normalize each standardized patch per channel over its valid pixels before the whitening"
                    if not folded else
                    "no: the conv is the layer's map with each patch centred per channel, not divided by its spread "
                    "(exported with without_patch_norm)"),
    }
