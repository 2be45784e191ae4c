"""Data: the Cornell Grasping Dataset reader, K-fold splits and synthetic RGB-D grasp scenes.

* :class:`CornellDataset` reads a Cornell-layout root lazily into :class:`GraspSample` items
  (RGB ``(3, H, W)`` uint8, depth ``(H, W)`` float32 metres with a validity mask, positive and
  negative rectangles ``(N, 4, 2)`` float64, object id and category).
* File readers: :func:`read_rectangles`, :func:`read_rgb`, :func:`read_depth_tiff`,
  :func:`read_pcd` / :func:`write_pcd`, :func:`read_object_mapping`.
* Splits: :func:`image_wise_folds`, :func:`object_wise_folds`.
* Synthetic scenes: :func:`generate_scene`, :func:`write_synthetic_dataset`.
"""

from dlsr_torch.data.cornell import CornellDataset, DepthSource, GraspSample
from dlsr_torch.data.images import check_depth_normals, check_depth_values, depth_from_array, read_depth_tiff, read_rgb, write_depth_tiff, write_rgb
from dlsr_torch.data.mapping import MAPPING_NAMES, find_mapping_file, read_object_mapping, write_object_mapping
from dlsr_torch.data.pcd import CameraIntrinsics, read_pcd, write_pcd
from dlsr_torch.data.rectangles_io import (
    RECTANGULARITY_TOLERANCE,
    RectangleStats,
    dropped_rectangles_message,
    read_rectangles,
    write_rectangles,
)
from dlsr_torch.data.splits import Fold, image_wise_folds, object_wise_folds
from dlsr_torch.data.synthetic import (
    CATEGORIES,
    SHAPES,
    ObjectSpec,
    SyntheticScene,
    generate_scene,
    synthetic_image_ids,
    synthetic_object,
    write_synthetic_dataset,
)

__all__ = [
    "CornellDataset",
    "GraspSample",
    "DepthSource",
    "read_rectangles",
    "write_rectangles",
    "RectangleStats",
    "RECTANGULARITY_TOLERANCE",
    "dropped_rectangles_message",
    "read_rgb",
    "write_rgb",
    "read_depth_tiff",
    "write_depth_tiff",
    "check_depth_values",
    "check_depth_normals",
    "depth_from_array",
    "read_pcd",
    "write_pcd",
    "CameraIntrinsics",
    "read_object_mapping",
    "write_object_mapping",
    "find_mapping_file",
    "MAPPING_NAMES",
    "image_wise_folds",
    "object_wise_folds",
    "Fold",
    "generate_scene",
    "write_synthetic_dataset",
    "synthetic_object",
    "synthetic_image_ids",
    "SyntheticScene",
    "ObjectSpec",
    "SHAPES",
    "CATEGORIES",
]
