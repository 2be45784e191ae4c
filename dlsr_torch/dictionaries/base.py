"""Shared machinery of the dictionary learners: estimator habits, seeding, streaming helpers.

Every learner follows scikit-learn's estimator habits: ``fit(X)`` and ``partial_fit(batch)``
return self, learned state ends in ``_`` and is a registered buffer (``components_`` is the
``(K, P)`` dictionary with unit-norm rows), and an unfitted learner raises
:class:`~dlsr_torch.errors.NotFittedError`. ``X`` is an ``(N, P)`` tensor or an iterable of
``(n, P)`` batches; learners never hold more than a few batches, so memory does not grow with
the data. Randomness comes only from ``seed`` (an int or a ``torch.Generator``).
"""

from __future__ import annotations

import warnings
from typing import Callable, Iterable, Iterator

import torch

from dlsr_torch.dictionaries import _distributed as ddp
from dlsr_torch.errors import ConfigError, NotFittedError, NumericalWarning, ShapeError, check_finite, check_float
from dlsr_torch.patches.standardize import FittedModule

__all__ = ["DictionaryLearner", "normalize_rows", "index_keys", "BottomK", "TopK", "as_batches"]

Seed = int | torch.Generator | None

_MOD = 2**31 - 1  # Mersenne prime of the index hash: every product stays below 2**63


def normalize_rows(d: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Rows of ``d`` ``(K, P)`` scaled to unit L2 norm (zero rows stay zero)."""
    return d / d.norm(dim=1, keepdim=True).clamp_min(eps)


def index_keys(index: torch.Tensor, seed: int) -> torch.Tensor:
    """Seeded pseudo-random keys in ``[0, 1)`` that depend only on each sample's global index.

    Keeping the samples with the smallest keys draws a uniform subset without replacement whose
    outcome does not depend on how the data was cut into batches (so ``fit`` on a tensor and on
    an iterable of its chunks pick the same samples). Three rounds of multiplicative hashing
    modulo the prime ``2^31 - 1`` with xor-shifts (Park-Miller multipliers).

    Args:
        index: ``(n,)`` int64 global sample indices.
        seed: int.

    Returns:
        ``(n,)`` float64 keys.
    """
    h = (index.to(torch.int64) % _MOD + (seed % _MOD) * 7919 + 1) % _MOD
    for mult in (48271, 69621, 16807):
        h = (h * mult) % _MOD
        h = h ^ (h >> 13)
        h = (h * mult + 12345) % _MOD
    return h.to(torch.float64) / _MOD


class BottomK:
    """Streaming keeper of the ``k`` rows with the smallest keys (a chunk-invariant sample)."""

    def __init__(self, k: int):
        self.k = k
        self.keys: torch.Tensor | None = None
        self.rows: torch.Tensor | None = None

    def update(self, keys: torch.Tensor, rows: torch.Tensor) -> None:
        if self.keys is not None and self.keys.shape[0] == self.k:
            # Once k rows are kept, a row with a larger key than all of them can never enter:
            # over a long stream almost every batch shrinks to a handful of rows here.
            keep = torch.nonzero(keys <= self.keys[-1]).flatten()
            keys, rows = keys[keep], rows[keep]
        if keys.shape[0] > self.k:  # prune the batch first: copy k rows, not the batch
            keys, order = torch.topk(keys, self.k, largest=False, sorted=False)
            rows = rows[order]
        if self.keys is not None:
            keys = torch.cat([self.keys, keys])
            rows = torch.cat([self.rows, rows])
        if keys.shape[0] > self.k:
            keys, order = torch.topk(keys, self.k, largest=False, sorted=True)
            rows = rows[order]
        else:
            keys, order = torch.sort(keys, stable=True)
            rows = rows[order]
        self.keys, self.rows = keys, rows


class TopK:
    """Streaming keeper of the ``k`` rows with the largest scores (re-draw candidates)."""

    def __init__(self, k: int):
        self.k = k
        self.scores: torch.Tensor | None = None
        self.rows: torch.Tensor | None = None

    def update(self, scores: torch.Tensor, rows: torch.Tensor) -> None:
        if scores.shape[0] > self.k:  # prune the batch first: copy k rows, not the batch
            scores, order = torch.topk(scores, self.k, largest=True, sorted=False)
            rows = rows[order]
        if self.scores is not None:
            scores = torch.cat([self.scores, scores])
            rows = torch.cat([self.rows, rows])
        if scores.shape[0] > self.k:
            scores, order = torch.topk(scores, self.k, largest=True, sorted=True)
        else:
            scores, order = torch.sort(scores, descending=True, stable=True)
        self.scores, self.rows = scores, rows[order]

    def gather(self) -> None:
        """Merge the keepers of all ranks (padding to ``k`` rows so shapes agree)."""
        if not ddp.is_distributed() or self.rows is None:
            return
        pad = self.k - self.scores.shape[0]
        scores = torch.cat([self.scores, self.scores.new_full((pad,), -float("inf"))])
        rows = torch.cat([self.rows, self.rows.new_zeros(pad, self.rows.shape[1])])
        scores, rows = ddp.all_gather_cat(scores), ddp.all_gather_cat(rows)
        self.scores = self.rows = None
        keep = torch.isfinite(scores)
        self.update(scores[keep], rows[keep])


def as_batches(x: torch.Tensor, batch_size: int) -> list[torch.Tensor]:
    """Cut an ``(N, P)`` tensor into consecutive batches (views, no copy)."""
    return list(torch.split(x, batch_size))


def _is_reiterable(x: object) -> bool:
    try:
        return iter(x) is not x  # type: ignore[call-overload]
    except TypeError:
        return False


class DictionaryLearner(FittedModule):
    """Base class: hyper-parameter checks, seeding, input checks, the fitted state.

    Args:
        n_components: K, number of atoms.
        seed: int or ``torch.Generator``; the only source of randomness.
    """

    def __init__(self, n_components: int, seed: Seed = 0):
        super().__init__()
        if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components <= 0:
            raise ConfigError(f"n_components must be a positive int, got {n_components!r}")
        if seed is not None and not isinstance(seed, (int, torch.Generator)):
            raise ConfigError(f"seed must be an int, a torch.Generator or None, got {type(seed).__name__}")
        self.n_components = n_components
        self.seed = seed
        self.register_buffer("components_", torch.empty(0))
        self._dirty = False
        self._gen: torch.Generator | None = None

    # --- randomness -------------------------------------------------------------------------
    def _generator(self) -> torch.Generator:
        """The learner's generator (CPU), created from ``seed`` on first use after a reset."""
        if self._gen is None:
            if isinstance(self.seed, torch.Generator):
                self._gen = self.seed
            else:
                self._gen = torch.Generator().manual_seed(0 if self.seed is None else int(self.seed))
        return self._gen

    def _int_seed(self) -> int:
        if isinstance(self.seed, int):
            return self.seed
        return int(torch.randint(0, _MOD, (1,), generator=self._generator()))

    # --- checks -----------------------------------------------------------------------------
    @property
    def n_features_(self) -> int | None:
        return self.components_.shape[1] if self.components_.dim() == 2 else None

    def _check_batch(self, x: torch.Tensor, name: str = "X") -> torch.Tensor:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor (N, P) or an iterable of them, got {type(x).__name__}")
        if x.dim() != 2:
            raise ShapeError(f"{name} must have shape (N, P), got {tuple(x.shape)}; flatten patches with x.reshape(-1, P)")
        check_float((name, x))
        p = self.n_features_
        if p is not None and x.shape[1] != p:
            raise ShapeError(f"{name} has P={x.shape[1]} features but the learner was fitted with P={p}")
        if x.shape[0] == 0:
            raise ShapeError(f"{name} is empty (0 rows); pass at least one patch")
        # a NaN patch would turn atoms it touches into NaN (k-means centroids, ODL's statistics)
        check_finite(x, name, "learn from fully valid patches only (those whose mask is all True)")
        return x

    def _check_fitted(self) -> None:
        if self.components_.dim() != 2:
            raise NotFittedError(f"{type(self).__name__} is not fitted; call fit(X) or partial_fit(batch) first")

    def reset(self) -> "DictionaryLearner":
        """Forget everything learned (``fit`` calls it)."""
        for name, buf in list(self._buffers.items()):
            if name.endswith("_"):
                self._buffers[name] = torch.empty(0, device=buf.device if buf is not None else None)
        self._gen = None
        return self

    def _batches(self, X: torch.Tensor | Iterable[torch.Tensor], batch_size: int) -> tuple[Callable[[], Iterator[torch.Tensor]], bool]:
        """A factory of batch iterators and whether it can be replayed (tensor or re-iterable)."""
        if isinstance(X, torch.Tensor):
            self._check_batch(X)
            chunks = as_batches(X, batch_size)
            return (lambda: iter(chunks)), True
        if _is_reiterable(X):
            return (lambda: (self._check_batch(b) for b in X)), True  # type: ignore[union-attr]
        try:
            it = iter(X)  # type: ignore[call-overload]
        except TypeError:
            raise TypeError(f"X must be a torch.Tensor (N, P) or an iterable of (n, P) batches, got {type(X).__name__}") from None
        return (lambda: (self._check_batch(b) for b in it)), False

    @staticmethod
    def _warn_redrawn(what: str, count: int, total: int) -> None:
        if count:
            warnings.warn(f"{count} {what} re-drawn from the data (of {total} atoms)", NumericalWarning, stacklevel=3)

    def _set_components(self, d: torch.Tensor) -> None:
        self._buffers["components_"] = normalize_rows(d)

    def extra_repr(self) -> str:
        return f"n_components={self.n_components}"


def draw_rows(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """``k`` rows of ``x`` ``(n, P)`` drawn without replacement (with replacement if ``n < k``),
    preferring rows with non-zero norm."""
    n = x.shape[0]
    nz = (x.norm(dim=1) > 0).cpu()
    pool = torch.nonzero(nz).flatten() if bool(nz.any()) else torch.arange(n)
    if pool.numel() >= k:
        idx = pool[torch.randperm(pool.numel(), generator=gen)[:k]]
    else:
        idx = pool[torch.randint(0, pool.numel(), (k,), generator=gen)]
    return x[idx.to(x.device)]


def all_reduce_(*tensors: torch.Tensor) -> None:
    ddp.all_reduce_sum(*tensors)
