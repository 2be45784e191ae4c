"""Pooling of patch codes into rectangle features."""

from dlsr_torch.pooling.quadrants import QuadrantSumPool, quadrant_sum_pool, quadrant_weights

__all__ = ["QuadrantSumPool", "quadrant_sum_pool", "quadrant_weights"]
