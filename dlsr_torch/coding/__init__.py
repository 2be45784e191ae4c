"""Sparse coders: patches ``x (N, P)`` against a dictionary ``(K, P)`` give codes ``(N, K)``."""

from dlsr_torch.coding.kmeans_triangle import KMeansTriangle, kmeans_triangle
from dlsr_torch.coding.lars import LassoLARS, lars_lasso_gram, lasso_lars, lasso_lars_path
from dlsr_torch.coding.masked_lars import MaskedLassoLARS, masked_lasso_lars, masked_lasso_lars_path
from dlsr_torch.coding.masked_omp import MaskedOMP, masked_omp
from dlsr_torch.coding.omp import OMP, omp, omp_gram
from dlsr_torch.coding.polarity import PolaritySplit, polarity_split
from dlsr_torch.coding.soft_threshold import SoftThreshold, soft_threshold
from dlsr_torch.coding.unrolled_omp import UnrolledOMP, unrolled_omp

__all__ = [
    "lasso_lars",
    "lasso_lars_path",
    "lars_lasso_gram",
    "LassoLARS",
    "masked_lasso_lars",
    "masked_lasso_lars_path",
    "MaskedLassoLARS",
    "omp",
    "omp_gram",
    "OMP",
    "masked_omp",
    "MaskedOMP",
    "soft_threshold",
    "SoftThreshold",
    "kmeans_triangle",
    "KMeansTriangle",
    "polarity_split",
    "PolaritySplit",
    "unrolled_omp",
    "UnrolledOMP",
]
