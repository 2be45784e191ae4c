"""Gain-shape vector quantization (Gersho & Gray, "Vector Quantization and Signal Compression",
1992, Section 12.8; spherical k-means with sign, as in Coates & Ng, "Learning Feature
Representations with K-means", 2012, Section 3.2 / Coates & Ng ICML 2011).

Each sample is coded by one atom and a gain: ``x_i ~ g_i d_{j(i)}`` with unit-norm ``d``. The
objective ``sum_i || x_i - g_i d_{j(i)} ||^2`` is minimised by alternating

    j(i) = argmax_j |<x_i, d_j>|,  g_i = <x_i, d_{j(i)}>,
    d_j  = sum_{i: j(i)=j} g_i x_i / || sum_{i: j(i)=j} g_i x_i ||,

the second being the leading eigenvector step of the cluster's scatter matrix. Empty atoms (no
sample, or a zero sum) are re-drawn from the samples with the largest residual energy
``||x||^2 - g^2`` with a counted :class:`~dlsr_torch.errors.NumericalWarning`.
"""

from __future__ import annotations

import torch

from dlsr_torch._linalg import linear
from dlsr_torch.dictionaries.base import Seed, normalize_rows
from dlsr_torch.dictionaries.kmeans import _AssignUpdateLearner

__all__ = ["GainShapeVQ", "gsvq_assign", "gsvq_plusplus"]


def gsvq_plusplus(x: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """k-means++-style seeding for gain-shape VQ (Arthur & Vassilvitskii 2007, with the
    residual energy ``||x||^2 - max_j <x, d_j>^2`` in place of the squared distance).

    Args:
        x: ``(M, P)`` samples, ``M >= k``.
        k: number of atoms.
        generator: CPU generator.

    Returns:
        ``(k, P)`` unit-norm rows of ``x``.
    """
    xx = (x * x).sum(1)
    resid = xx.clone()
    chosen = []
    for _ in range(k):
        total = resid.sum()
        probs = resid / total if float(total) > 0 else torch.full_like(resid, 1.0 / resid.numel())
        i = int(torch.multinomial(probs.double().cpu(), 1, generator=generator))
        chosen.append(i)
        d = x[i] / x[i].norm().clamp_min(1e-300)
        resid = torch.minimum(resid, (xx - (x @ d) ** 2).clamp_min(0.0))
    return normalize_rows(x[torch.tensor(chosen, device=x.device)])


def gsvq_assign(x: torch.Tensor, dictionary: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Atom of largest absolute correlation and its (signed) gain.

    Args:
        x: ``(N, P)``.
        dictionary: ``(K, P)`` unit-norm rows.

    Returns:
        labels ``(N,)`` int64 and gains ``(N,)`` (dtype of x).
    """
    s = linear(x, dictionary)  # x Dᵀ, through oneDNN where faster (dlsr_torch._linalg)
    labels = s.abs().argmax(dim=1)
    return labels, s.gather(1, labels[:, None]).squeeze(1)


class GainShapeVQ(_AssignUpdateLearner):
    """Gain-shape VQ dictionary: one atom per sample, atoms = normalized gain-weighted sums.

    Args:
        n_components: K.
        init: ``"k-means++"`` (default; :func:`gsvq_plusplus` on a uniform ``init_size``
            subsample: plain random samples often start two atoms in one direction and the
            alternation cannot separate them), ``"data"`` (K uniformly drawn samples,
            normalized) or a ``(K, P)`` tensor.
        max_iter: passes for ``fit``.
        tol: stop when the total squared atom change ``sum_j ||d_j^new - d_j^old||^2 <= tol``.
        batch_size: rows per matmul when ``X`` is a tensor.
        seed: int or ``torch.Generator``.

    Attributes (buffers):
        components_ ``(K, P)`` unit-norm; sums_ ``(K, P)`` float64 gain-weighted sums;
        counts_ ``(K,)``; n_iter_; inertia_ (residual energy of the last pass or step).
    """

    def __init__(
        self,
        n_components: int = 300,
        init: str | torch.Tensor = "k-means++",
        max_iter: int = 50,
        tol: float = 1e-6,
        batch_size: int = 8192,
        init_size: int | None = None,
        seed: Seed = 0,
    ):
        super().__init__(n_components, init, max_iter, tol, batch_size, init_size, seed)

    _inits = ("k-means++", "data")

    def _from_samples(self, rows: torch.Tensor) -> torch.Tensor:
        return normalize_rows(rows)

    def _init_from_sample(self, sample, gen):
        if isinstance(self.init, str) and self.init == "k-means++" and sample.shape[0] >= self.n_components:
            return gsvq_plusplus(sample, self.n_components, gen)
        return normalize_rows(super()._init_from_sample(sample, gen))

    def _assign(self, x, state):
        labels, gain = gsvq_assign(x, state)
        return labels, gain, -(gain * gain)

    def _update(self, sums, counts):
        norms = sums.norm(dim=1)
        empty = (counts <= 0) | (norms <= 1e-12 * norms.max().clamp_min(1e-300))
        return normalize_rows(sums), empty

    def _shift(self, old, new):
        return float(((new - old).double() ** 2).sum())
