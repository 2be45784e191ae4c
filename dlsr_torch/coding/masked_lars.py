"""Masked lasso by LARS (mLARS): only the observed entries of a patch count in its residual.

For a patch ``x_n (P,)`` with observation mask ``m_n (P,)`` (``True`` = observed, e.g. valid
depth) the code ``w (K,)`` minimises

    0.5 * || m_n * (x_n - w D) ||_2^2 + alpha * ||w||_1,

the masked LARS of Trottier, Giguere and Chaib-draa, "Sparse Dictionary Learning for Identifying
Grasp Locations", WACV 2017, solved by the LARS-lasso homotopy of Efron, Hastie, Johnstone and
Tibshirani, "Least Angle Regression", 2004. It is exactly the lasso of ``x_n[m_n]`` against the
restricted atoms ``D[:, m_n]``, and the restricted atoms are NOT renormalised (an atom mostly
hidden by the mask is simply weaker; renormalising would change the objective).

Each sample has its own Gram matrix ``G_n = D diag(m_n) Dᵀ``; it is never formed. The LARS core of
:mod:`dlsr_torch.coding.lars` only needs ``v G_n = ((v D) * m_n) Dᵀ`` (two dense products over the
batch) and the entries ``G_n[j, A] = (D_j * m_n) D_Aᵀ``, so memory stays ``O(N (K + P))``.
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch import _compile
from dlsr_torch.coding._checks import check_codes_input
from dlsr_torch.coding.lars import _CHUNK, _check_alpha, _check_alphas, _check_max_iter, _run_chunks, _SharedGram, _warn_counts

__all__ = ["masked_lasso_lars", "masked_lasso_lars_path", "MaskedLassoLARS"]


class _MaskedGram:
    """Per-sample Gram operator ``G_n = D diag(m_n) Dᵀ`` for ``D (K, P)`` and ``m (n, P)``."""

    def __init__(self, dictionary: torch.Tensor, mask: torch.Tensor):
        self.dictionary = dictionary
        self.mask = mask

    def subset(self, rows: torch.Tensor) -> "_MaskedGram":
        return _MaskedGram(self.dictionary, self.mask[rows])

    def max_active(self) -> torch.Tensor:
        """``(n,)``: at most a sample's observed entries of atoms can be linearly independent."""
        return self.mask.sum(dim=1)

    def matvec(self, v: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """``v G_n`` row by row for ``v (n, K)``."""
        return torch.mm((v @ self.dictionary).mul_(self.mask), self.dictionary.T, out=out)

    def column_at(self, j: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Entries ``G_n[j_n, idx_n]`` ``(n, cap)`` and the diagonal ``G_n[j_n, j_n]`` ``(n,)``."""
        dj = self.dictionary[j] * self.mask  # (n, P)
        # The whole row (d_j * m_n) Dᵀ by one matmul, then gathered: gathering the active atoms
        # D[idx] instead would move n * cap * P values per event.
        row = dj @ self.dictionary.T  # (n, K)
        return row.gather(1, idx), row.gather(1, j.unsqueeze(1)).squeeze(1)


def masked_lasso_lars(
    x: torch.Tensor, dictionary: torch.Tensor, alpha: float, mask: torch.Tensor, *, max_iter: int | None = None,
    compile: bool | None = None,
) -> torch.Tensor:
    """Masked lasso codes by LARS (Trottier et al. 2017's mLARS; Efron et al. 2004).

    For each row ``x_n`` returns the exact minimiser of
    ``0.5 ||m_n * (x_n - w D)||^2 + alpha ||w||_1``: the lasso of the observed entries
    ``x_n[m_n]`` against ``D[:, m_n]`` without renormalising the atoms. A sample with no observed
    entry, or with ``alpha >= max_k |(m_n x_n) d_kᵀ|``, gets the zero code. With an all-True mask
    this is :func:`dlsr_torch.coding.lars.lasso_lars`.

    Args:
        x: ``(N, P)`` patches, float32 or float64; entries where ``mask`` is False are ignored
            (they may hold anything, NaN included).
        dictionary: ``(K, P)`` atoms as rows.
        alpha: the l1 weight, a finite float > 0.
        mask: ``(N, P)`` bool, ``True`` where an entry of ``x`` is observed.
        max_iter: largest number of path events per sample; ``None`` means ``4 K + 10``, a guard
            (a sample that reaches it is finished by coordinate descent), as in
            :func:`dlsr_torch.coding.lars.lasso_lars`.
        compile: each step's joining atoms through ``torch.compile``, as
            :func:`dlsr_torch.coding.lars.lasso_lars` (the same codes; None: its default).

    Returns:
        ``(N, K)`` codes, dtype and device of ``x``.

    Raises:
        ShapeError: ``x``/``mask`` not ``(N, P)`` or ``dictionary`` not ``(K, P)``.
        DTypeError: ``x``/``dictionary`` not float32/float64 of one dtype, or ``mask`` not bool.
        DeviceError: the tensors are on different devices.
        ConfigError: ``alpha`` is not a finite float > 0, or ``max_iter`` is not an int >= 1.

    Warns:
        NumericalWarning: with counts, for dependent atoms (a mask with few observed entries
            makes atoms dependent sooner; codes that then break the optimality conditions are
            finished by coordinate descent), samples that reached ``max_iter``, non-finite codes.
    """
    return masked_lasso_lars_path(x, dictionary, [_check_alpha(alpha)], mask, max_iter=max_iter, compile=compile)[0]


def masked_lasso_lars_path(
    x: torch.Tensor, dictionary: torch.Tensor, alphas, mask: torch.Tensor, *, max_iter: int | None = None,
    compile: bool | None = None,
) -> torch.Tensor:
    """Masked lasso codes at several ``alphas`` from one LARS homotopy per sample.

    As :func:`dlsr_torch.coding.lars.lasso_lars_path`, with each sample's masked objective
    (:func:`masked_lasso_lars`). Samples whose mask is all True are solved with the shared Gram
    ``D Dᵀ`` (their objective is the plain lasso), samples with no observed entry get zero codes,
    and only the partly observed ones pay for the per-sample Gram operator.

    Args:
        x: ``(N, P)`` patches; entries where ``mask`` is False are ignored.
        dictionary: ``(K, P)`` atoms as rows.
        alphas: ``S`` distinct l1 weights, each a finite float > 0, in any order.
        mask: ``(N, P)`` bool, ``True`` where an entry of ``x`` is observed.
        max_iter: largest number of path events per sample; ``None`` means ``4 K + 10``, a guard
            (a sample that reaches it is finished by coordinate descent), as in
            :func:`dlsr_torch.coding.lars.lasso_lars`.
        compile: as :func:`masked_lasso_lars`.

    Returns:
        ``(S, N, K)`` codes; ``[s]`` is ``masked_lasso_lars(x, dictionary, alphas[s], mask)``.
    """
    check_codes_input(x, dictionary, mask)
    alphas = _check_alphas(alphas)
    finish = max_iter is None
    max_iter = _check_max_iter(max_iter, dictionary.shape[0])
    compiled = _compile.resolve(compile, x.device)
    # Zero-fill through where, so unobserved entries (even NaN) never reach the correlations.
    x0 = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))
    out = torch.zeros(len(alphas), x.shape[0], dictionary.shape[0], dtype=x.dtype, device=x.device)
    observed = mask.sum(dim=1)
    full = torch.nonzero(observed == mask.shape[1]).squeeze(1)
    part = torch.nonzero((observed > 0) & (observed < mask.shape[1])).squeeze(1)
    counts = {"dependent": 0, "max_iter": 0, "nonfinite": 0}  # one warning for both groups
    if full.numel():
        gram = _SharedGram(dictionary @ dictionary.T, dictionary.shape[1])
        out[:, full] = _run_chunks(x0[full] @ dictionary.T, gram, alphas, max_iter, _CHUNK, "", counts, compiled, finish)
    if part.numel():
        op = _MaskedGram(dictionary, mask[part].to(x.dtype))
        out[:, part] = _run_chunks(x0[part] @ dictionary.T, op, alphas, max_iter, _CHUNK, "", counts, compiled, finish)
    _warn_counts(counts, max_iter, "masked_lasso_lars")
    return out


class MaskedLassoLARS(nn.Module):
    """Masked lasso coder by LARS: ``forward(x, dictionary, mask)`` is :func:`masked_lasso_lars`.

    Args:
        alpha: the l1 weight, a finite float > 0.
        max_iter: largest number of path events per sample, or ``None`` (``4 K + 10``).
    """

    def __init__(self, alpha: float, *, max_iter: int | None = None):
        super().__init__()
        self.alpha = _check_alpha(alpha)
        if max_iter is not None:
            _check_max_iter(max_iter, 1)
        self.max_iter = max_iter

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Codes ``(N, K)`` of ``x (N, P)`` observed where ``mask (N, P)`` against ``dictionary (K, P)``."""
        return masked_lasso_lars(x, dictionary, self.alpha, mask, max_iter=self.max_iter)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, max_iter={self.max_iter}"
