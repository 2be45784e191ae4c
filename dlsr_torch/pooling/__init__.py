"""Pooling of patch codes into rectangle features."""

from dlsr_torch.pooling.quadrants import QuadrantSumPool, polarity_quadrant_pool, quadrant_sum_pool, quadrant_weights

__all__ = ["QuadrantSumPool", "polarity_quadrant_pool", "quadrant_sum_pool", "quadrant_weights"]
