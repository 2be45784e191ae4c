"""Textbook per-sample OMP in numpy (Pati et al. 1993), the slow exact oracle for the tests.

Pick the atom with the largest |D r|, refit all chosen atoms by least squares (np.linalg.lstsq),
update the residual, repeat. Atoms are rows of ``dictionary`` ``(K, P)``.
"""

from __future__ import annotations

import numpy as np
import torch


def omp_one(x: np.ndarray, dictionary: np.ndarray, n_nonzero_coefs: int, tol: float | None = None) -> np.ndarray:
    """Code one sample ``x`` ``(P,)`` against ``dictionary`` ``(K, P)``; returns ``(K,)``."""
    k_atoms = dictionary.shape[0]
    code = np.zeros(k_atoms)
    chosen: list[int] = []
    residual = x.astype(np.float64).copy()
    scale = np.abs(dictionary @ x).max() if x.size else 0.0
    for _ in range(n_nonzero_coefs):
        if tol is not None and residual @ residual <= tol:
            break
        corr = dictionary @ residual
        k = int(np.argmax(np.abs(corr)))
        if corr[k] ** 2 <= np.finfo(np.float64).eps * scale**2:
            break
        chosen.append(k)
        sub = dictionary[chosen].T  # (P, n)
        coef, *_ = np.linalg.lstsq(sub, x, rcond=None)
        residual = x - sub @ coef
        code[:] = 0.0
        code[chosen] = coef
    return code


def omp_loop(x: np.ndarray, dictionary: np.ndarray, n_nonzero_coefs: int, tol: float | None = None) -> np.ndarray:
    """Code every row of ``x`` ``(N, P)``; returns ``(N, K)``."""
    return np.stack([omp_one(row, dictionary, n_nonzero_coefs, tol) for row in x])


def masked_omp_loop(x: np.ndarray, dictionary: np.ndarray, n_nonzero_coefs: int, mask: np.ndarray) -> np.ndarray:
    """Masked OMP by restriction: code ``x[n, m_n]`` against ``dictionary[:, m_n]`` (no renormalising)."""
    return np.stack([omp_one(row[m], dictionary[:, m], n_nonzero_coefs) for row, m in zip(x, mask)])


# Random and planted problems shared by the coding tests.


def random_problem(n=40, p=32, k=60, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    dictionary = torch.nn.functional.normalize(torch.randn(k, p, generator=g, dtype=dtype), dim=1)
    x = torch.randn(n, p, generator=g, dtype=dtype)
    return x, dictionary


def planted_problem(n=40, p=32, k=60, gamma=4, dtype=torch.float64, seed=0):
    """x = w D with w γ-sparse, coefficients of magnitude in [1, 2] and random sign."""
    g = torch.Generator().manual_seed(seed)
    dictionary = torch.nn.functional.normalize(torch.randn(k, p, generator=g, dtype=dtype), dim=1)
    support = torch.rand(n, k, generator=g).argsort(dim=1)[:, :gamma]
    values = (1 + torch.rand(n, gamma, generator=g, dtype=dtype)) * torch.where(
        torch.rand(n, gamma, generator=g) < 0.5, -1.0, 1.0
    ).to(dtype)
    w = torch.zeros(n, k, dtype=dtype).scatter_(1, support, values)
    return w @ dictionary, dictionary, w
