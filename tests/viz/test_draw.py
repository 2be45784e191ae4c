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


def test_float_pictures_are_read_as_unit_range_whatever_their_maximum():
    from dlsr_torch.viz import side_by_side

    f = np.full((4, 4, 3), 0.5, np.float32)
    f[0, 0, 0] = 1.0001  # a resize's overshoot: still a [0, 1] picture, not a 0..255 one
    assert draw_grasps(f, torch.zeros(0, 4, 2))[1, 1].tolist() == [128, 128, 128]
    assert side_by_side([f])[1, 1].tolist() == [128, 128, 128]  # the two helpers agree
    assert draw_grasps(f, torch.zeros(0, 4, 2))[0, 0, 0] == 255  # clipped
    with pytest.raises(ShapeError, match="rgb is empty"):
        draw_grasps(np.zeros((0, 0, 3), np.uint8), torch.zeros(0, 4, 2))
    with pytest.raises(ValueError, match="rgb has non-finite values"):
        draw_grasps(np.full((4, 4, 3), np.nan), torch.zeros(0, 4, 2))


def test_draw_grasps_writes_number_labels_and_refuses_far_corners():
    rgb = np.zeros((40, 40, 3), np.uint8)
    corners = centre_to_corners(torch.tensor([[20.0, 20.0, 0.0, 16.0, 8.0]]))
    with_label = draw_grasps(rgb, corners, labels=[0.5])
    np.testing.assert_array_equal(with_label, draw_grasps(rgb, corners, labels=["0.5"]))
    assert not np.array_equal(with_label, draw_grasps(rgb, corners))
    with pytest.raises(ValueError, match=r"corners\[0\] lie more than"):
        draw_grasps(rgb, corners * 1e9)


def test_labels_of_rectangles_sharing_a_corner_do_not_cover_each_other():
    """A detection's top-k often share a centre and a corner: their labels were written on top of
    each other. label_boxes moves each one off those placed before it, inside the image; the
    last rectangle's (drawn on top) keeps its anchor."""
    from dlsr_torch.viz import draw_legend, label_boxes

    anchors = np.array([[30, 50]] * 5 + [[0, 95]])
    sizes = np.array([[12, 10]] * 5 + [[40, 10]])
    tops = label_boxes(anchors, sizes, 100, 60)
    assert tuple(tops[0]) == (30, 50)
    boxes = [(x, y, x + w, y + h) for (x, y), (w, h) in zip(tops, sizes)]
    for i, a in enumerate(boxes):
        assert 0 <= a[0] and a[2] <= 60 and 0 <= a[1] and a[3] <= 100  # inside the image
        for b in boxes[:i]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    # drawn: five rectangles on one corner write five separate labels
    rgb = np.zeros((80, 80, 3), np.uint8)
    corners = centre_to_corners(torch.tensor([[40.0, 40.0, 0.0, w, 10.0] for w in (10.0, 14.0, 18.0, 22.0, 26.0)]))
    shifted = corners - corners[:, :1] + corners[:1, :1]  # every rectangle's p0 on the first's
    pic = draw_grasps(rgb, shifted, labels=["1", "2", "3", "4", "5"], thickness=1)
    yellow = (pic[..., 0] > 200) & (pic[..., 1] > 200) & (pic[..., 2] < 80)
    rows = np.flatnonzero(yellow.any(axis=1))
    assert rows.max() - rows.min() > 4 * 10  # five lines of text, one under another
    legend = draw_legend(np.zeros((100, 160, 3), np.uint8), ["top-2", "1: score 3.42", "2: score 4.06"])
    assert legend[:, :, 1].max() > 200 and not legend[70:].any() and not legend[:, 130:].any()  # in its box, the rest untouched


def test_save_png_checks_name_and_picture_and_writes_float_pictures(tmp_path):
    import cv2

    from dlsr_torch.errors import DataFormatError
    from dlsr_torch.viz import save_png

    gray = np.linspace(0.0, 1.0, 12).reshape(3, 4)  # float64 in [0, 1], as tile_grid gives
    path = save_png(tmp_path / "g.png", gray)
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert back.shape == (3, 4, 3) and back.dtype == np.uint8
    np.testing.assert_array_equal(back[..., 0], np.round(gray * 255).astype(np.uint8))  # not 0/1 values
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)
    np.testing.assert_array_equal(cv2.imread(str(save_png(tmp_path / "c.PNG", rgb)))[0, 0], (0, 0, 255))  # written as BGR
    for name in ("noext", "a.jpg"):
        with pytest.raises(DataFormatError, match="must end in .png"):
            save_png(tmp_path / name, rgb)
    with pytest.raises(ShapeError, match=r"picture must be \(H, W, 3\)"):
        save_png(tmp_path / "x.png", np.zeros((2, 2, 4), np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.PNG", "g.png"]
