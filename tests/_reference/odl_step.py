"""Plain numpy transcription of one step of Mairal, Bach, Ponce, Sapiro (JMLR 2010), Algorithm 1
with the mini-batch extension (Section 3.4) and Algorithm 2, one atom at a time, in the paper's
column layout (D is (P, K), B is (P, K)). Slow on purpose; the oracle of tests/dictionaries."""

from __future__ import annotations

import numpy as np


def beta(t: int, eta: int, rho: float | None = None) -> float:
    if rho is not None:
        return (1.0 - 1.0 / t) ** rho
    if t < eta:
        theta = t * eta
    else:
        theta = eta**2 + t - eta
    return (theta + 1.0 - eta) / (theta + 1.0)


def odl_step(X, codes, D, A, B, t, rho=None, n_iter=1):
    """X (eta, P) rows = samples; codes (eta, K); D (P, K) columns = atoms; A (K, K); B (P, K)."""
    eta = X.shape[0]
    b = beta(t, eta, rho)
    A = b * A
    B = b * B
    for i in range(eta):  # the paper's sums over the mini-batch, sample by sample
        a = codes[i][:, None]
        x = X[i][:, None]
        A = A + (a @ a.T) / eta
        B = B + (x @ a.T) / eta
    D = D.copy()
    k = D.shape[1]
    for _ in range(n_iter):
        for j in range(k):
            if A[j, j] <= 1e-12 * A.diagonal().max():
                continue
            u = (B[:, j] - D @ A[:, j]) / A[j, j] + D[:, j]
            D[:, j] = u / max(np.linalg.norm(u), 1.0)
    for j in range(k):  # the project's unit-norm convention, after the pass
        n = np.linalg.norm(D[:, j])
        if n > 0:
            D[:, j] = D[:, j] / n
    return D, A, B
