"""Per-sample reference for (masked) lasso coding: scikit-learn's ``lars_path`` one row at a time.

Slow on purpose: one Python iteration per sample. The masked lasso of a sample is the plain lasso
of its observed entries ``x[n, m_n]`` against ``D[:, m_n]`` (atoms not renormalised).
"""

from __future__ import annotations

import numpy as np
from sklearn.linear_model import lars_path


def lasso_lars_loop(x: np.ndarray, dictionary: np.ndarray, alpha: float, mask: np.ndarray | None = None) -> np.ndarray:
    """Codes ``(N, K)`` minimising ``0.5 ||m_n (x_n - w D)||^2 + alpha ||w||_1`` row by row.

    Args:
        x: ``(N, P)`` float64 patches.
        dictionary: ``(K, P)`` float64 atoms as rows.
        alpha: l1 weight (the un-scaled one of SPAMS ``lambda1``).
        mask: optional ``(N, P)`` bool, ``True`` = observed.
    """
    n, p = x.shape
    k = dictionary.shape[0]
    if mask is None:
        mask = np.ones((n, p), dtype=bool)
    codes = np.zeros((n, k))
    for i in range(n):
        m = mask[i]
        n_obs = int(m.sum())
        if n_obs == 0:
            continue
        design = dictionary[:, m].T  # (n_obs, K): atoms restricted to the observed rows
        target = x[i, m]
        if np.abs(design.T @ target).max() <= alpha:
            continue
        # lars_path scales its alphas by 1 / n_samples (= n_obs here).
        _, _, coefs = lars_path(design, target, method="lasso", alpha_min=alpha / n_obs, max_iter=10 * k, eps=1e-14)
        codes[i] = coefs[:, -1]
    return codes
