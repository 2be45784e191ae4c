"""Labelled rectangles and depth maps as pictures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlsr_torch.errors import ShapeError
from dlsr_torch.geometry import centre_to_corners
from dlsr_torch.viz import depth_picture, draw_grasps, draw_labelled
from dlsr_torch.viz.draw import MISSING_DEPTH_COLOUR, NEGATIVE_COLOURS


def test_depth_picture_near_is_bright_and_missing_is_marked():
    depth = torch.linspace(0.5, 1.5, 100).reshape(10, 10).float()
    mask = torch.ones(10, 10, dtype=torch.bool)
    mask[0, 0] = False
    depth[0, 0] = 0.0
    pic = depth_picture(depth, mask)
    assert pic.shape == (10, 10, 3) and pic.dtype == np.uint8
    assert tuple(pic[0, 0]) == MISSING_DEPTH_COLOUR
    assert pic[0, 1, 0] == 255 and pic[9, 9, 0] == 0  # nearest valid bright, farthest dark (1st / 99th percentile)
    gray = pic[1:, :, 0].astype(int).ravel()
    assert (np.diff(gray) <= 0).all()  # monotone: deeper is never brighter
    assert (pic[1:, :, 0] == pic[1:, :, 1]).all() and (pic[1:, :, 1] == pic[1:, :, 2]).all()
    # without a mask, zeros and non-finite values count as missing
    d = depth.clone()
    d[5, 5] = float("nan")
    auto = depth_picture(d)
    assert tuple(auto[0, 0]) == MISSING_DEPTH_COLOUR and tuple(auto[5, 5]) == MISSING_DEPTH_COLOUR
    assert tuple(depth_picture(torch.zeros(3, 3))[1, 1]) == MISSING_DEPTH_COLOUR  # nothing valid at all
    with pytest.raises(ShapeError, match=r"\(H, W\)"):
        depth_picture(torch.zeros(2, 3, 3))
    with pytest.raises(ShapeError, match="depth_mask"):
        depth_picture(depth, mask[:5])


def test_draw_labelled_draws_negatives_under_positives():
    rgb = torch.zeros(3, 60, 80, dtype=torch.uint8)
    pos = centre_to_corners(torch.tensor([[40.0, 30.0, 0.0, 20.0, 10.0]], dtype=torch.float64))
    neg = centre_to_corners(torch.tensor([[20.0, 15.0, 0.0, 10.0, 10.0]], dtype=torch.float64))
    pic = draw_labelled(rgb, pos, neg)
    np.testing.assert_array_equal(pic, draw_grasps(draw_grasps(rgb, neg, plate_colour=NEGATIVE_COLOURS[0],
                                                               opening_colour=NEGATIVE_COLOURS[1], thickness=1), pos))
    np.testing.assert_array_equal(draw_labelled(rgb, pos), draw_grasps(rgb, pos))
    assert (rgb == 0).all()  # the input is not drawn on
