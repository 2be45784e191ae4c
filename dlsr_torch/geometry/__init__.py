"""Grasp-rectangle geometry: formats, exact rotated-rectangle IoU and the rectangle metric."""

from dlsr_torch.geometry.formats import centre_to_corners, corners_to_centre, rectangularity_error, wrap_angle

__all__ = ["centre_to_corners", "corners_to_centre", "rectangularity_error", "wrap_angle"]
