"""Grasp rectangles -> upright, aspect-preserving S×S crops of the channel images, with a mask."""

from dlsr_torch.crops.rectangles import MASK_TOLERANCE, RectangleCrops, crop_rectangles, rectangle_band
from dlsr_torch.crops.symmetry import AUGMENTATIONS, check_augment, mirror_crops, n_copies, symmetry_copies, turn_crops

__all__ = [
    "crop_rectangles", "RectangleCrops", "rectangle_band", "MASK_TOLERANCE",
    "AUGMENTATIONS", "check_augment", "n_copies", "turn_crops", "mirror_crops", "symmetry_copies",
]
