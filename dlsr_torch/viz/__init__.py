"""Pictures: grasp rectangles drawn on images."""

from dlsr_torch.viz.draw import PLATE_COLOUR, OPENING_COLOUR, draw_grasps, save_png

__all__ = ["PLATE_COLOUR", "OPENING_COLOUR", "draw_grasps", "save_png"]
