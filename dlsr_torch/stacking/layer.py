r"""One layer of a greedily stacked DLSR feature network (hierarchical matching pursuit style).

Bo, Ren, Fox, *Unsupervised Feature Learning for RGB-D Based Object Recognition* (ISER 2012)
and *Hierarchical Matching Pursuit for Image Classification* (NIPS 2011) stack sparse-coding
layers: each layer codes the patches of its input maps against a dictionary learned without
labels on those very maps, and max-pools the codes locally; the next layer learns its
dictionary on the pooled maps. Trottier, Giguère, Chaib-draa (WACV 2017, Sec. 6) propose this
for grasp detection. A :class:`DictionaryLayer` is one such stage, built from the pieces of the
one-layer pipeline:

    maps (N, C, n, n) + mask (N, n, n)
      -> p x p patches (N, L, P), P = C p p      dlsr_torch.patches.extract_patches
      -> per-channel standardization, ZCA        dlsr_torch.patches (coding: in one pass, transform_crops)
      -> codes (N, K, m, m), m = n - p + 1       a Table-1 coder (dlsr_torch.coding.natural)
      -> polarity split (N, 2K, m, m)            Coates & Ng 2011
      -> max pool (q x q, stride t)              Bo, Ren, Fox 2011
      -> (N, 2K, m', m'), m' = (m - q) // t + 1, and the pooled validity (N, m', m')

A code position whose patch has no valid entry (all padding or missing depth) is 0 and
invalid, as the recognition pipeline's pooling skips such patches; a pooled position is valid
when any position it pools is. The layer exposes ``standardizer``, ``whitening``,
``dictionary`` ``(K, P)`` and ``config.n_channels`` / ``config.patch_size``, so it folds into a
``Conv2d`` exactly as the recognition features do (:func:`dlsr_torch.detection.folding.whitened_conv`).

Symbols: N maps, C input channels, n map side, p patch side, P = C p p, K atoms.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch.coding.natural import Coder, CoderSpec, check_learner_coder, resolve_coder
from dlsr_torch.errors import ConfigError, NotFittedError, ShapeError, check_config_number, check_float, check_seed, check_shape

__all__ = ["LayerConfig", "DictionaryLayer"]


def _positive_int(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"{name} must be a positive integer, got {v!r}")


@dataclass
class LayerConfig:
    """Hyper-parameters of one :class:`DictionaryLayer`.

    Attributes:
        n_channels: C, channels of the layer's input maps (8 for RGB-D crops, ``2 K`` of the
            layer below for a stacked layer).
        patch_size: p, the side of the patches coded.
        n_components: K, the dictionary size.
        learner, coder, alpha, n_nonzero_coefs, tau: as in
            :class:`~dlsr_torch.pipeline.PipelineConfig` (``coder="n"``: the learner's natural coder).
        pool_size: q, side of the local max pooling after the polarity split (1 = none).
        pool_stride: t, its stride (None: ``pool_size``).
        zca_eps: ZCA eigenvalue regularizer.
        patch_norm, patch_norm_eps: each patch normalized on its own after the standardization
            (``"none"``, ``"center"``, ``"standardize"``), as in
            :class:`~dlsr_torch.pipeline.PipelineConfig`; one conv cannot do it, so the folding
            paths refuse or mark it (:mod:`dlsr_torch.export`).
        max_train_patches: cap of fully valid patches given to ZCA and the learner.
        learner_kwargs: extra keyword arguments of the learner.
        chunk_size: maps per chunk when coding, to bound memory.
        seed: seed of the layer's random draws in ``fit``.
    """

    n_channels: int = 8
    patch_size: int = 6
    n_components: int = 300
    learner: str = "nkm"
    coder: str = "n"
    alpha: float = 0.1
    n_nonzero_coefs: int = 5
    tau: float = 0.0
    pool_size: int = 1
    pool_stride: int | None = None
    zca_eps: float = 0.1
    patch_norm: str = "none"
    patch_norm_eps: float = 0.1
    max_train_patches: int = 200_000
    learner_kwargs: dict = field(default_factory=dict)
    chunk_size: int = 256
    seed: int = 0

    def __post_init__(self) -> None:
        self.learner, self.coder = check_learner_coder(self.learner, self.coder)
        for name in ("n_channels", "patch_size", "n_components", "pool_size", "max_train_patches", "chunk_size", "n_nonzero_coefs"):
            _positive_int(name, getattr(self, name))
        if self.pool_stride is None:
            self.pool_stride = self.pool_size
        _positive_int("pool_stride", self.pool_stride)
        for name in ("alpha", "zca_eps"):
            check_config_number(name, getattr(self, name))
        check_config_number("tau", self.tau, positive=False)
        check_seed(self.seed)
        from dlsr_torch.dictionaries import check_learner_kwargs
        from dlsr_torch.patches.standardize import check_patch_norm

        check_patch_norm(self.patch_norm, self.patch_norm_eps)

        check_learner_kwargs(self.learner, self.learner_kwargs, self.coder)

    @property
    def n_features(self) -> int:
        """P = C p p, the patch length."""
        return self.n_channels * self.patch_size * self.patch_size

    @property
    def n_outputs(self) -> int:
        """Channels of the layer's output maps: ``2 K`` (polarity split)."""
        return 2 * self.n_components

    def coder_spec(self) -> CoderSpec:
        return resolve_coder(self.coder, self.learner, alpha=self.alpha, n_nonzero_coefs=self.n_nonzero_coefs, tau=self.tau)

    def code_side(self, side: int) -> int:
        """Side of the code map of an input map of side ``side``."""
        return side - self.patch_size + 1

    def output_side(self, side: int) -> int:
        """Side of the pooled output map of an input map of side ``side``."""
        m = self.code_side(side)
        return (m - self.pool_size) // self.pool_stride + 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_pipeline(cls, config: Any, **changes: Any) -> "LayerConfig":
        """The first layer equal to a :class:`~dlsr_torch.pipeline.PipelineConfig`'s features."""
        d = {k: getattr(config, k) for k in ("n_channels", "patch_size", "n_components", "learner", "coder", "alpha",
                                             "n_nonzero_coefs", "tau", "zca_eps", "patch_norm", "patch_norm_eps",
                                             "max_train_patches", "chunk_size", "seed")}
        d["learner_kwargs"] = dict(config.learner_kwargs)
        d.update(changes)
        return cls(**d)


class DictionaryLayer(nn.Module):
    """One stacked DLSR layer: ``(N, C, n, n), (N, n, n) -> (N, 2K, m', m'), (N, m', m')``.

    ``fit(maps, mask)`` learns the standardization, the ZCA and the dictionary without labels;
    ``encode`` gives the raw codes and their validity; ``forward`` the polarity-split,
    max-pooled maps the next layer reads. See the module docstring for the method.
    """

    def __init__(self, config: LayerConfig):
        super().__init__()
        from dlsr_torch.patches import ChannelStandardizer, ZCAWhitening

        if not isinstance(config, LayerConfig):
            raise TypeError(f"config must be a LayerConfig, got {type(config).__name__}")
        self.config = config
        self.standardizer = ChannelStandardizer(config.n_channels, config.patch_size, patch_norm=config.patch_norm,
                                                patch_eps=config.patch_norm_eps)
        self.whitening = ZCAWhitening(eps=config.zca_eps)
        self.register_buffer("dictionary", torch.zeros(0, config.n_features))
        self.coder = Coder.from_spec(config.coder_spec())

    @property
    def is_fitted(self) -> bool:
        return self.dictionary.shape[0] > 0

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "dictionary"
        if key in state_dict:
            self.dictionary = torch.empty_like(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _check(self, maps: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        cfg = self.config
        check_shape(maps, "maps", (None, cfg.n_channels, None, None))
        check_float(("maps", maps))
        n, _, h, w = maps.shape
        if h != w or h < cfg.patch_size:
            raise ShapeError(f"maps must be square with side >= patch_size={cfg.patch_size}, got {h}x{w}")
        if mask is None:
            return torch.ones(n, h, w, dtype=torch.bool, device=maps.device)
        check_shape(mask, "mask", (n, h, w))
        return mask.bool()

    def _chunks(self, maps: torch.Tensor, mask: torch.Tensor):
        from dlsr_torch.patches import extract_patches

        step = self.config.chunk_size
        for s in range(0, maps.shape[0], step):
            yield s, extract_patches(maps[s : s + step], mask[s : s + step], self.config.patch_size)

    # -- unsupervised fit ----------------------------------------------------------------------
    def fit(self, maps: torch.Tensor, mask: torch.Tensor | None = None, *, generator: torch.Generator | None = None) -> "DictionaryLayer":
        """Learn the standardization, ZCA and dictionary on ``maps (N, C, n, n)`` (no labels)."""
        from dlsr_torch.dictionaries.unsupervised import fit_whitened_dictionary

        mask = self._check(maps, mask)
        cfg = self.config
        g = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
        chunks = lambda: (xm for _, xm in self._chunks(maps, mask))  # noqa: E731
        self.dictionary = fit_whitened_dictionary(chunks, self.standardizer, self.whitening, cfg, generator=g)
        return self

    # -- coding --------------------------------------------------------------------------------
    def encode(self, maps: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Codes ``(N, K, m, m)`` of every patch position and their validity ``(N, m, m)``.

        Exactly the recognition pipeline's per-patch coding (standardize, whiten, code); an
        invalid position (no valid entry) gets all-zero codes.
        """
        if not self.is_fitted:
            raise NotFittedError("DictionaryLayer is not fitted; call fit(maps, mask) first")
        mask = self._check(maps, mask)
        cfg = self.config
        m_side = cfg.code_side(maps.shape[2])
        k = self.dictionary.shape[0]
        d = self.dictionary.to(device=maps.device, dtype=maps.dtype)
        codes = maps.new_zeros(maps.shape[0], k, m_side, m_side)
        valid = torch.zeros(maps.shape[0], m_side, m_side, dtype=torch.bool, device=maps.device)
        step, with_mask = cfg.chunk_size, self.coder.uses_mask
        for s in range(0, maps.shape[0], step):
            # standardized and per-patch normalized patches in one pass (transform_crops)
            z, counts, m = self.standardizer.transform_crops(maps[s : s + step], mask[s : s + step], with_mask=with_mask)
            n, l, p = z.shape
            w = self.whitening.transform(z.reshape(n * l, p))
            c = self.coder(w, d, m.reshape(n * l, p) if with_mask else None)  # (n L, K)
            ok = counts > 0  # (n, L): a patch with a valid entry
            c = c.reshape(n, l, k) * ok[..., None].to(c.dtype)
            codes[s : s + n] = c.permute(0, 2, 1).reshape(n, k, m_side, m_side)
            valid[s : s + n] = ok.reshape(n, m_side, m_side)
        return codes, valid

    def pool(self, codes: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Polarity split and local max pooling of codes ``(N, K, m, m)``: ``(N, 2K, m', m')``
        and the pooled validity ``(N, m', m')`` (valid when any pooled position is)."""
        split = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=1)
        q, t = self.config.pool_size, self.config.pool_stride
        if q == 1 and t == 1:
            return split, valid
        pooled = F.max_pool2d(split, q, stride=t)
        pooled_valid = F.max_pool2d(valid[:, None].to(codes.dtype), q, stride=t)[:, 0] > 0
        return pooled, pooled_valid

    def forward(self, maps: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The maps the next layer reads: ``(N, 2K, m', m')`` and their validity ``(N, m', m')``."""
        return self.pool(*self.encode(maps, mask))

    def extra_repr(self) -> str:
        c = self.config
        return (
            f"n_channels={c.n_channels}, patch_size={c.patch_size}, n_components={c.n_components}, learner={c.learner}, "
            f"coder={self.coder.extra_repr()}, pool={c.pool_size}/{c.pool_stride}"
        )
