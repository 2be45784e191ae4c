"""Data-free and data-sampled baseline dictionaries (Coates, Lee, Ng, AISTATS 2011, Section 3.2:
"random" and "random patches" dictionaries, which they find surprisingly competitive once the
data is whitened)."""

from __future__ import annotations

from typing import Iterable

import torch

from dlsr_torch.dictionaries import _distributed as ddp
from dlsr_torch.dictionaries.base import BottomK, DictionaryLearner, Seed, index_keys
from dlsr_torch.errors import ConfigError, ShapeError

__all__ = ["RandomPatches", "RandomUniform"]


class RandomPatches(DictionaryLearner):
    """K whitened training patches drawn uniformly without replacement, normalized.

    The draw keeps the K samples with the smallest seeded hash of their global index, so it is
    the same whether ``X`` is a tensor or any chunking of it into batches, and it streams with
    memory O(K P). Zero patches (e.g. fully masked) are never drawn. Under DDP rank 0's draw is
    broadcast.

    Args:
        n_components: K.
        batch_size: rows per chunk when ``X`` is a tensor.
        seed: int or ``torch.Generator``.
    """

    def __init__(self, n_components: int = 300, batch_size: int = 65536, seed: Seed = 0):
        super().__init__(n_components, seed)
        if not isinstance(batch_size, int) or batch_size <= 0:
            raise ConfigError(f"batch_size must be a positive int, got {batch_size!r}")
        self.batch_size = batch_size
        self._sampler: BottomK | None = None
        self._seen = 0

    def reset(self) -> "RandomPatches":
        super().reset()
        self._sampler, self._seen = None, 0
        return self

    def fit(self, X: torch.Tensor | Iterable[torch.Tensor], y: None = None) -> "RandomPatches":
        self.reset()
        factory, _ = self._batches(X, self.batch_size)
        for batch in factory():
            self.partial_fit(batch)
        if self.components_.dim() != 2:
            n = 0 if self._sampler is None else int(torch.isfinite(self._sampler.keys).sum())
            raise ConfigError(
                f"RandomPatches needs at least n_components={self.n_components} non-zero samples, got {n}; fit on more data"
            )
        return self

    def partial_fit(self, batch: torch.Tensor, y: None = None) -> "RandomPatches":
        """Offer a batch to the running uniform draw; ``components_`` is updated once the draw
        holds ``n_components`` non-zero rows (until then the learner stays unfitted: a stream
        of batches smaller than K fills it over several calls)."""
        x = self._check_batch(batch, "batch")
        if self._sampler is None:
            self._sampler, self._int = BottomK(self.n_components), self._int_seed()
        keys = index_keys(torch.arange(self._seen, self._seen + x.shape[0]), self._int).to(x.device)
        keys = torch.where(x.norm(dim=1) > 0, keys, torch.full_like(keys, float("inf")))
        self._seen += x.shape[0]
        self._sampler.update(keys, x)
        rows = self._sampler.rows[torch.isfinite(self._sampler.keys)]
        if rows.shape[0] >= self.n_components:
            self._set_components(ddp.broadcast(rows.clone()))
        return self


class RandomUniform(DictionaryLearner):
    """K draws of ``U([-1, 1]^P)``, normalized: the data-free baseline.

    Args:
        n_components: K.
        n_features: P; if None, taken from the data given to ``fit``.
        seed: int or ``torch.Generator``.
    """

    def __init__(self, n_components: int = 300, n_features: int | None = None, seed: Seed = 0):
        super().__init__(n_components, seed)
        if n_features is not None and (isinstance(n_features, bool) or not isinstance(n_features, int) or n_features <= 0):
            raise ConfigError(f"n_features must be a positive int or None, got {n_features!r}")
        self.n_features = n_features

    def fit(self, X: torch.Tensor | Iterable[torch.Tensor] | None = None, y: None = None) -> "RandomUniform":
        """Draw the dictionary; ``X`` only supplies P (and dtype / device) when given."""
        self.reset()
        dtype, device, p = torch.float32, None, self.n_features
        if X is not None:
            first = X if isinstance(X, torch.Tensor) else next(iter(X))
            first = self._check_batch(first)
            if p is not None and first.shape[1] != p:
                raise ShapeError(f"X has P={first.shape[1]} features but n_features={p}")
            dtype, device, p = first.dtype, first.device, first.shape[1]
        if p is None:
            raise ConfigError("RandomUniform needs n_features or data to fit on; pass n_features=P")
        d = torch.rand(self.n_components, p, generator=self._generator(), dtype=torch.float64) * 2.0 - 1.0
        self._set_components(d.to(device=device, dtype=dtype))
        return self

    def partial_fit(self, batch: torch.Tensor, y: None = None) -> "RandomUniform":
        """Draws once (the first call); later calls only check the batch."""
        if self.components_.dim() != 2:
            return self.fit(batch)
        self._check_batch(batch, "batch")
        return self

    def extra_repr(self) -> str:
        return f"n_components={self.n_components}, n_features={self.n_features}"
