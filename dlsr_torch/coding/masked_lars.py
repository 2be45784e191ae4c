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

from dlsr_torch.coding._checks import check_codes_input
from dlsr_torch.coding.lars import _CHUNK, _check_alpha, _check_max_iter, _run_chunks

__all__ = ["masked_lasso_lars", "MaskedLassoLARS"]


class _MaskedGram:
    """Per-sample Gram operator ``G_n = D diag(m_n) Dᵀ`` for ``D (K, P)`` and ``m (n, P)``."""

    def __init__(self, dictionary: torch.Tensor, mask: torch.Tensor):
        self.dictionary = dictionary
        self.mask = mask

    def subset(self, rows: torch.Tensor) -> "_MaskedGram":
        return _MaskedGram(self.dictionary, self.mask[rows])

    def matvec(self, v: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """``v G_n`` row by row for ``v (n, K)``."""
        return torch.mm((v @ self.dictionary).mul_(self.mask), self.dictionary.T, out=out)

    def column_at(self, j: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Entries ``G_n[j_n, idx_n]`` ``(n, cap)`` and the diagonal ``G_n[j_n, j_n]`` ``(n,)``."""
        dj = self.dictionary[j] * self.mask  # (n, P)
        entries = torch.bmm(self.dictionary[idx], dj.unsqueeze(2)).squeeze(2)
        return entries, (dj * self.dictionary[j]).sum(dim=1)


def masked_lasso_lars(
    x: torch.Tensor, dictionary: torch.Tensor, alpha: float, mask: torch.Tensor, *, max_iter: int | None = None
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
        max_iter: largest number of path events per sample; ``None`` means ``4 K + 10``.

    Returns:
        ``(N, K)`` codes, dtype and device of ``x``.

    Raises:
        ShapeError: ``x``/``mask`` not ``(N, P)`` or ``dictionary`` not ``(K, P)``.
        DTypeError: ``x``/``dictionary`` not float32/float64 of one dtype, or ``mask`` not bool.
        DeviceError: the tensors are on different devices.
        ConfigError: ``alpha`` is not a finite float > 0, or ``max_iter`` is not an int >= 1.

    Warns:
        NumericalWarning: with counts, for dependent atoms (a mask with few observed entries
            makes atoms dependent sooner), samples that reached ``max_iter``, non-finite codes.
    """
    check_codes_input(x, dictionary, mask)
    alpha = _check_alpha(alpha)
    max_iter = _check_max_iter(max_iter, dictionary.shape[0])
    maskf = mask.to(x.dtype)
    # Zero-fill through where, so unobserved entries (even NaN) never reach the correlations.
    correlations = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device)) @ dictionary.T
    return _run_chunks(correlations, _MaskedGram(dictionary, maskf), alpha, max_iter, _CHUNK, "masked_lasso_lars")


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
