"""Patches: dense extraction from crops, per-channel standardization, ZCA whitening."""

from dlsr_torch.patches.extract import PatchExtractor, extract_patches, patch_grid
from dlsr_torch.patches.standardize import PATCH_NORMS, ChannelStandardizer, channel_sums, normalize_patches, standardize, standardized_crop_patches
from dlsr_torch.patches.whitening import ZCAWhitening, zca_matrices, zca_whiten

__all__ = [
    "PatchExtractor",
    "extract_patches",
    "patch_grid",
    "ChannelStandardizer",
    "PATCH_NORMS",
    "normalize_patches",
    "channel_sums",
    "standardize",
    "standardized_crop_patches",
    "ZCAWhitening",
    "zca_matrices",
    "zca_whiten",
]
