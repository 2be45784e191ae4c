"""Grasp rectangles -> upright, aspect-preserving S×S crops of the channel images, with a mask."""

from dlsr_torch.crops.rectangles import MASK_TOLERANCE, RectangleCrops, crop_rectangles, rectangle_band

__all__ = ["crop_rectangles", "RectangleCrops", "rectangle_band", "MASK_TOLERANCE"]
