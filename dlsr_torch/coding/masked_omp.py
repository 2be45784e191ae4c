"""Masked orthogonal matching pursuit: OMP where only the observed entries of a patch count.

Missing depth (Kinect mask-out noise) makes some entries of a patch unknown. Masked OMP
(mOMP, Trottier, Giguère, Chaib-draa 2017) removes the masked entries from the residual::

    min_w ‖m_n ⊙ (x_n − w D)‖²   subject to   ‖w‖₀ ≤ γ

i.e. plain OMP (Pati et al. 1993) of ``x_n[m_n]`` against the restricted atoms ``D[:, m_n]``.

Choice: the restricted atoms are NOT renormalised. This is the plain restriction of the
objective above (masking the residual changes nothing else), and it keeps the coefficients on
the scale of the full unit-norm atoms, so that ``w D`` fills the masked entries in consistently
and codes of masked and unmasked patches stay comparable for the SVM. The price is that
selection is by the raw masked correlation ``|r (d_k ⊙ m_n)ᵀ|``, which favours atoms with more
energy on the observed entries — the same rule as OMP with non-unit atoms in scikit-learn.

Batched like :func:`dlsr_torch.coding.omp`: the per-sample Gram ``G_n = D diag(m_n) Dᵀ`` is never
formed; the kernel only needs the rows of the atoms it picks, ``(D_k ⊙ m_n) Dᵀ``, which for all
samples together is one ``(N, P) @ (P, K)`` matmul per step.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from dlsr_torch._linalg import linear
from dlsr_torch.coding._checks import check_codes_input, check_n_nonzero_coefs
from dlsr_torch.coding.omp import _check_chunk_size, _check_tol, _omp_kernel, _warn_dependent
from dlsr_torch.errors import ConfigError

__all__ = ["masked_omp", "MaskedOMP"]


def _masked_gram_rows(dictionary: torch.Tensor, mask_f: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]:
    """Rows ``(D_k ⊙ m_n) Dᵀ`` ``(N, K)`` of the per-sample masked Gram for atoms ``k`` ``(N,)``."""

    def rows(k: torch.Tensor, out: torch.Tensor | None) -> torch.Tensor:
        picked = dictionary.index_select(0, k).mul_(mask_f)  # (N, P)
        # through dlsr_torch._linalg (oneDNN for float32 where faster: 2.2x torch's BLAS call on
        # the AMD host, which pays for the copy into the kernel's buffer)
        row = linear(picked, dictionary)
        return row if out is None else out.copy_(row)

    return rows


def masked_omp(
    x: torch.Tensor,
    dictionary: torch.Tensor,
    n_nonzero_coefs: int,
    mask: torch.Tensor,
    *,
    tol: float | None = None,
    chunk_size: int | None = None,
) -> torch.Tensor:
    """Masked OMP (Trottier et al. 2017): OMP on the observed entries of each patch only.

    Per sample: ``min_w ‖m_n ⊙ (x_n − w D)‖²`` s.t. ``‖w‖₀ ≤ γ``, equal to OMP of ``x_n[m_n]``
    against ``D[:, m_n]`` with the atoms not renormalised (see the module docstring for why).
    Values of ``x`` under ``mask == False`` are ignored (they may be anything finite or not).
    A sample with fewer observed entries than γ stops once its observed entries are fitted
    exactly (its residual correlations vanish: no warning), with fewer than γ atoms; a fully
    masked sample gets a zero code.

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms as rows, same dtype and device.
        n_nonzero_coefs: γ, ``1 <= γ <= min(K, P)``.
        mask: ``(N, P)`` bool, ``True`` where the entry is observed.
        tol: optional stop on the squared masked residual norm, see :func:`omp`.
        chunk_size: samples coded together; default 2048.

    Returns:
        ``(N, K)`` codes with at most γ non-zeros per row, dtype of ``x``.

    Raises:
        ShapeError: bad shapes, or ``mask`` not of the shape of ``x``.
        DTypeError: ``x``/``dictionary`` not float32/float64 or mixed, ``mask`` not bool.
        DeviceError: tensors on different devices.
        ConfigError: γ out of range, negative ``tol``, bad ``chunk_size``.

    Warns:
        NumericalWarning: with the count of samples that stopped early on a dependent atom.
    """
    check_codes_input(x, dictionary, mask)
    check_n_nonzero_coefs(n_nonzero_coefs, dictionary.shape[0], dictionary.shape[1])
    _check_tol(tol)
    chunk = _check_chunk_size(chunk_size)
    n, k_atoms = x.shape[0], dictionary.shape[0]
    out = x.new_zeros(n, k_atoms)
    buffer = x.new_empty(n_nonzero_coefs, min(chunk, n), k_atoms)
    n_dependent = 0
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        mask_f = mask[sl].to(x.dtype)
        # where, not multiply: masked entries may hold NaN (missing depth) and must not leak.
        xs = torch.where(mask[sl], x[sl], torch.zeros((), dtype=x.dtype, device=x.device))
        norms_sq = xs.square().sum(dim=1) if tol is not None else None
        index, coef, dep, _ = _omp_kernel(
            linear(xs, dictionary),
            _masked_gram_rows(dictionary, mask_f),
            n_nonzero_coefs,
            norms_sq=norms_sq,
            tol=tol,
            buffer=buffer,
        )
        out[sl].scatter_add_(1, index, coef)
        n_dependent += int(dep)
    _warn_dependent(n_dependent, n)
    return out


class MaskedOMP(nn.Module):
    """Masked OMP as a module: ``forward(x, dictionary, mask)`` is :func:`masked_omp`.

    Args:
        n_nonzero_coefs: γ.
        tol: optional squared-residual-norm stop.
        chunk_size: samples coded together.
    """

    def __init__(self, n_nonzero_coefs: int, *, tol: float | None = None, chunk_size: int | None = None):
        super().__init__()
        if isinstance(n_nonzero_coefs, bool) or not isinstance(n_nonzero_coefs, int) or n_nonzero_coefs < 1:
            raise ConfigError(f"n_nonzero_coefs must be a positive int, got {n_nonzero_coefs!r}")
        _check_tol(tol)
        _check_chunk_size(chunk_size)
        self.n_nonzero_coefs = n_nonzero_coefs
        self.tol = tol
        self.chunk_size = chunk_size

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Code ``x (N, P)`` with ``mask (N, P)`` against ``dictionary (K, P)``; returns ``(N, K)``."""
        return masked_omp(x, dictionary, self.n_nonzero_coefs, mask, tol=self.tol, chunk_size=self.chunk_size)

    def extra_repr(self) -> str:
        return f"n_nonzero_coefs={self.n_nonzero_coefs}, tol={self.tol}, chunk_size={self.chunk_size}"
