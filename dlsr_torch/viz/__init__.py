"""Pictures: grasp rectangles drawn on images, detections side by side, dictionary atoms as tiles
(Fig. 6) and accuracy against the dictionary size (Fig. 5).

Pictures are numpy arrays drawn with OpenCV (no matplotlib needed); the ``plot_*`` functions
return matplotlib figures and need the ``plot`` extra (``pip install -e ".[plot]"``), imported
only when called. ``python -m dlsr_torch.viz.figures`` regenerates the README's pictures.
"""

from dlsr_torch.viz.atoms import MODALITIES, atom_mosaics, atom_tiles, atoms_before_whitening, crop_mosaics, plot_atoms
from dlsr_torch.viz.curves import plot_dictionary_size_sweep, sweep_points
from dlsr_torch.viz.detections import (
    detection_picture,
    detection_summary_markdown,
    detector_comparison,
    focus_box,
    split_hits_and_failures,
)
from dlsr_torch.viz.draw import (
    OPENING_COLOUR,
    PLATE_COLOUR,
    depth_picture,
    draw_grasps,
    draw_labelled,
    draw_legend,
    encode_png,
    label_boxes,
    save_png,
)
from dlsr_torch.viz.tiles import contrast_normalize, grid_columns, side_by_side, tile_grid, titled

__all__ = [
    "PLATE_COLOUR",
    "OPENING_COLOUR",
    "draw_grasps",
    "draw_labelled",
    "draw_legend",
    "label_boxes",
    "depth_picture",
    "save_png",
    "encode_png",
    "contrast_normalize",
    "grid_columns",
    "tile_grid",
    "titled",
    "side_by_side",
    "MODALITIES",
    "atom_tiles",
    "atom_mosaics",
    "crop_mosaics",
    "atoms_before_whitening",
    "plot_atoms",
    "sweep_points",
    "plot_dictionary_size_sweep",
    "focus_box",
    "detection_picture",
    "detector_comparison",
    "split_hits_and_failures",
    "detection_summary_markdown",
]
