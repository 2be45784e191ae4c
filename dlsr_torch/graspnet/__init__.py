"""A fully convolutional grasp network whose first layers are stacked DLSR dictionaries.

The future work of Trottier, Giguère, Chaib-draa (WACV 2017): dictionaries learned greedily on
RGB-D patches (:mod:`dlsr_torch.stacking`) initialize the first layers of a CNN that predicts
per-pixel grasp quality, angle and size maps (the map formulation of GG-CNN, Morrison, Corke,
Leitner, RSS 2018); the later layers train end to end.

    image -> view (8, V, V) + mask          views.py     (the search region's centre, no labels)
    labelled rectangles -> target maps      targets.py
    view -> maps (5, V, V)                  network.py   (GraspNet; from_stack folds the dictionaries)
    maps -> grasp rectangles                decode.py
"""

from dlsr_torch.graspnet.decode import decode_grasps
from dlsr_torch.graspnet.network import GraspNet, threshold_crelu
from dlsr_torch.graspnet.targets import MAP_NAMES, grasp_targets
from dlsr_torch.graspnet.views import ImageView, image_to_view, image_view, view_to_image

__all__ = ["GraspNet", "threshold_crelu", "grasp_targets", "MAP_NAMES", "decode_grasps", "ImageView", "image_view", "image_to_view", "view_to_image"]
