r"""Greedily stacked DLSR features for grasp recognition (Trottier et al. 2017, Sec. 6 future work).

Layer 1 codes the 6x6x8 patches of a rectangle's 24x24 crop exactly as the one-layer pipeline
does; layer ``k + 1`` learns its dictionary, without labels, on layer ``k``'s coded and
max-pooled maps (hierarchical matching pursuit, Bo, Ren, Fox 2011/2012), and so on. The
rectangle's feature vector sum-pools each chosen layer's polarity-split codes over the four
quadrants of its code map (the pipeline's rule, :mod:`dlsr_torch.pooling`: a position centred on
a centre line counts half in each half), and concatenates the layers:

    crops (N, 8, 24, 24) -> layer 1 codes (N, K1, 19, 19) -> pool -> layer 2 codes -> ...
    features (N, sum over chosen layers of 4 * 2 K_l)

With one layer and no pooling, :class:`StackedDLSR` gives the features of
:class:`~dlsr_torch.pipeline.DLSRFeatures` with the same config (tested).

Symbols: N crops, S crop side, K_l atoms of layer l.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from dlsr_torch.errors import ConfigError, NotFittedError, check_shape
from dlsr_torch.pooling import quadrant_sum_pool, quadrant_weights
from dlsr_torch.stacking.layer import DictionaryLayer, LayerConfig

__all__ = ["StackedDLSR", "StackedRecognizer"]


class StackedDLSR(nn.Module):
    """Any number of :class:`DictionaryLayer` learned greedily, bottom up, without labels.

    Args:
        layers: one :class:`LayerConfig` per layer, bottom first. Layer ``k + 1`` must take
            ``2 K_k`` channels (the polarity-split codes of layer ``k``).
        crop_size: S, the side of the crops layer 1 reads.
        feature_layers: indices of the layers whose quadrant-pooled codes form the features
            (None: every layer, as HMP concatenates its layers' features; ``[-1]``: the top one).

    Raises:
        ConfigError: no layers, channel counts that do not chain, maps that shrink below a
            patch, or bad feature layer indices.
    """

    def __init__(self, layers: Sequence[LayerConfig], *, crop_size: int = 24, feature_layers: Sequence[int] | None = None):
        super().__init__()
        layers = list(layers)
        if not layers:
            raise ConfigError("a stack needs at least one layer")
        side = crop_size
        self.sides: list[int] = []  # code-map side of each layer
        for i, cfg in enumerate(layers):
            if not isinstance(cfg, LayerConfig):
                raise ConfigError(f"layer {i} must be a LayerConfig, got {type(cfg).__name__}")
            if i > 0 and cfg.n_channels != layers[i - 1].n_outputs:
                raise ConfigError(
                    f"layer {i} takes {cfg.n_channels} channels but layer {i - 1} outputs {layers[i - 1].n_outputs} "
                    f"(2 x its {layers[i - 1].n_components} atoms, polarity split); set n_channels={layers[i - 1].n_outputs}"
                )
            if cfg.code_side(side) < 1 or (i < len(layers) - 1 and cfg.output_side(side) < 1):
                raise ConfigError(f"layer {i}: a {side}x{side} input map is smaller than its {cfg.patch_size}x{cfg.patch_size} patch or pooling")
            self.sides.append(cfg.code_side(side))
            side = cfg.output_side(side)
        n = len(layers)
        chosen = list(range(n)) if feature_layers is None else [int(i) % n if -n <= int(i) < n else -1 for i in feature_layers]
        if not chosen or any(i < 0 for i in chosen) or len(set(chosen)) != len(chosen):
            raise ConfigError(f"feature_layers must be distinct indices in [-{n}, {n}), got {feature_layers!r}")
        self.crop_size = crop_size
        self.feature_layers = sorted(chosen)
        self.layers = nn.ModuleList(DictionaryLayer(cfg) for cfg in layers)
        # a layer above the first reads the polarity-split, pooled codes of the one below (positive
        # parts, then negative), not RGB-D channels: named so, for the exports' channel order
        for below, layer in zip(layers[:-1], self.layers[1:]):
            k = below.n_components
            layer.channel_names = [f"code{j}+" for j in range(k)] + [f"code{j}-" for j in range(k)]

    @property
    def is_fitted(self) -> bool:
        return all(layer.is_fitted for layer in self.layers)

    @property
    def n_output_features(self) -> int:
        return sum(8 * self.layers[i].config.n_components for i in self.feature_layers)

    def _check_crops(self, crops: torch.Tensor, crop_mask: torch.Tensor | None) -> None:
        c = self.layers[0].config.n_channels
        check_shape(crops, "crops", (None, c, self.crop_size, self.crop_size))
        if crop_mask is not None:
            check_shape(crop_mask, "crop_mask", (crops.shape[0], self.crop_size, self.crop_size))

    def fit(self, crops: torch.Tensor, crop_mask: torch.Tensor | None = None, *, n_layers: int | None = None,
            keep_fitted: bool = False) -> "StackedDLSR":
        """Greedy layer-wise fit: layer ``k`` learns on the (fitted) layers below's output.

        Args:
            crops: ``(N, C, S, S)`` training crops; crop_mask: ``(N, S, S)`` bool.
            n_layers: fit only the first ``n_layers`` (None: all).
            keep_fitted: keep the layers already fitted and fit only the others, so a deeper
                stack grows from a fitted shallow one (the crops should be those it was fitted
                on). False: every layer up to ``n_layers`` learns from these crops, as a refit
                on other data must.
        """
        self._check_crops(crops, crop_mask)
        if not isinstance(keep_fitted, bool):
            raise ConfigError(f"keep_fitted must be True or False, got {keep_fitted!r}")
        top = len(self.layers) if n_layers is None else n_layers
        maps, mask = crops, crop_mask
        for i, layer in enumerate(self.layers[:top]):
            if not (keep_fitted and layer.is_fitted):
                layer.fit(maps, mask)
            if i + 1 < top:
                maps, mask = layer(maps, mask)
        return self

    def layer_codes(self, crops: torch.Tensor, crop_mask: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every layer's codes ``(N, K_l, m_l, m_l)`` and validity ``(N, m_l, m_l)``, bottom first."""
        if not self.is_fitted:
            raise NotFittedError("StackedDLSR is not fitted; call fit(crops, crop_mask) first")
        self._check_crops(crops, crop_mask)
        out = []
        maps, mask = crops, crop_mask
        for i, layer in enumerate(self.layers):
            codes, valid = layer.encode(maps, mask)
            out.append((codes, valid))
            if i + 1 < len(self.layers):
                maps, mask = layer.pool(codes, valid)
        return out

    def forward(self, crops: torch.Tensor, crop_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Features ``(N, F)``: per chosen layer, the quadrant sums of its polarity-split codes."""
        per_layer = self.layer_codes(crops, crop_mask)
        feats = []
        for i in self.feature_layers:
            codes, valid = per_layer[i]
            n, k, m, _ = codes.shape
            split = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=1)  # (N, 2K, m, m)
            w = quadrant_weights(m, 1, dtype=codes.dtype, device=codes.device)  # (4, m m)
            feats.append(quadrant_sum_pool(split.flatten(2).transpose(1, 2), w, valid.flatten(1)))
        return torch.cat(feats, dim=1)

    def extra_repr(self) -> str:
        return f"crop_size={self.crop_size}, code sides={self.sides}, feature_layers={self.feature_layers}"


class StackedRecognizer(nn.Module):
    """:class:`StackedDLSR` features followed by the pipeline's L2-SVM head (``forward`` = score)."""

    def __init__(self, stack: StackedDLSR, C: float = 1.0):
        super().__init__()
        from dlsr_torch.heads import LinearSVM

        self.stack = stack
        self.svm = LinearSVM(C=C)

    @property
    def is_fitted(self) -> bool:
        return self.stack.is_fitted and self.svm.is_fitted

    def fit(self, crops: torch.Tensor, crop_mask: torch.Tensor, labels: torch.Tensor) -> "StackedRecognizer":
        check_shape(labels, "labels", (crops.shape[0],))
        self.stack.fit(crops, crop_mask)
        return self.fit_head(self.stack(crops, crop_mask), labels)

    def fit_head(self, features: torch.Tensor, labels: torch.Tensor) -> "StackedRecognizer":
        self.svm.fit(features.double(), labels)
        return self

    def decision_function(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        if not self.is_fitted:
            raise NotFittedError("StackedRecognizer is not fitted; call fit(crops, crop_mask, labels) first")
        return self.svm.decision_function(self.stack(crops, crop_mask).double())

    def forward(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        return self.decision_function(crops, crop_mask)

    def predict(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        return self.decision_function(crops, crop_mask) > 0
