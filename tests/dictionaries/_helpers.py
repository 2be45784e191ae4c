import numpy as np
import torch
from scipy.optimize import linear_sum_assignment


def soft_codes(x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """A simple deterministic coder (soft-thresholded correlations) for update-logic tests."""
    c = x @ d.T
    return torch.sign(c) * (c.abs() - 0.3).clamp_min(0.0)


def match_abs_cosine(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """|cos| between rows of a and b after the best one-to-one matching (Hungarian)."""
    an = a / a.norm(dim=1, keepdim=True)
    bn = b / b.norm(dim=1, keepdim=True)
    sim = (an @ bn.T).abs().double().numpy()
    r, c = linear_sum_assignment(-sim)
    return sim[r, c]


def match_distance(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    dist = torch.cdist(a.double(), b.double()).numpy()
    r, c = linear_sum_assignment(dist)
    return dist[r, c]


def planted_clusters(k=5, p=6, n=1500, sep=12.0, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    centers = torch.randn(k, p, generator=g, dtype=dtype) * sep
    labels = torch.randint(0, k, (n,), generator=g)
    x = centers[labels] + torch.randn(n, p, generator=g, dtype=dtype)
    return x, centers
