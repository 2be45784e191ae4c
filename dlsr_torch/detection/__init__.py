"""Grasp detection: a search region, the paper's candidate grid, and two detectors that share one
trained model — the exact per-rectangle detector and the fast convolutional one."""

from dlsr_torch.detection.candidates import candidate_grid, grid_shape
from dlsr_torch.detection.exact import ExactDetector
from dlsr_torch.detection.region import SearchRegion, search_region
from dlsr_torch.detection.scorer import QuadrantScoreNet
from dlsr_torch.detection.types import Detections

__all__ = ["Detections", "ExactDetector", "QuadrantScoreNet", "SearchRegion", "candidate_grid", "grid_shape", "search_region"]
