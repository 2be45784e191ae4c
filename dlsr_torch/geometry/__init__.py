"""Grasp-rectangle geometry: formats, exact rotated-rectangle IoU and the rectangle metric."""

from dlsr_torch.geometry.formats import centre_to_corners, corners_to_centre, rectangularity_error, wrap_angle
from dlsr_torch.geometry.iou import RectangleIoU, polygon_area, rectangle_iou, rectangle_iou_matrix
from dlsr_torch.geometry.metric import (
    RectangleMetric,
    angle_difference,
    rectangle_metric,
    rectangle_metric_batch,
    rectangle_metric_matrix,
)

__all__ = [
    "centre_to_corners",
    "corners_to_centre",
    "rectangularity_error",
    "wrap_angle",
    "polygon_area",
    "rectangle_iou",
    "rectangle_iou_matrix",
    "RectangleIoU",
    "angle_difference",
    "rectangle_metric",
    "rectangle_metric_batch",
    "rectangle_metric_matrix",
    "RectangleMetric",
]
