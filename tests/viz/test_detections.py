"""Detections drawn on their images, and detectors side by side."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dlsr_torch.detection.types import Detections
from dlsr_torch.errors import ConfigError, ShapeError
from dlsr_torch.evaluation.detection import evaluate_detection
from dlsr_torch.geometry import centre_to_corners
from dlsr_torch.viz import detection_picture, detection_summary_markdown, detector_comparison, focus_box, split_hits_and_failures
from dlsr_torch.viz.detections import HIT_COLOUR, MISS_COLOUR

from tests.detection.conftest import COARSE, tiny_dataset, tiny_model  # noqa: F401 (fixtures)


def _corners(rects):
    return centre_to_corners(torch.tensor(rects, dtype=torch.float64))


def _sample(image_id="0100"):
    rgb = torch.zeros(3, 120, 160, dtype=torch.uint8)
    return SimpleNamespace(image_id=image_id, rgb=rgb, positives=_corners([[80.0, 60.0, 0.0, 30.0, 20.0]]))


def _detections(rects, scores):
    r = torch.tensor(rects, dtype=torch.float64)
    return Detections(rects=r, corners=centre_to_corners(r), scores=torch.tensor(scores), n_candidates=len(rects))


def test_focus_box_covers_the_rectangles_and_stays_inside():
    c = _corners([[80.0, 60.0, 0.0, 30.0, 20.0]])
    x0, y0, x1, y1 = focus_box([c], (120, 160), margin=10, min_side=20)
    assert (x0, y0, x1, y1) == (55, 40, 105, 80)
    assert focus_box([c], (120, 160), margin=10, min_side=100) == (30, 10, 130, 110)
    assert focus_box([c], (120, 160), margin=200) == (0, 0, 160, 120)
    assert focus_box([c[:0]], (120, 160)) == (0, 0, 160, 120)
    # near an edge the zoom is moved inside, keeping min_side; off the image: the whole image
    edge = _corners([[150.0, 110.0, 0.0, 10.0, 10.0]])
    assert focus_box([edge], (120, 160), margin=5, min_side=60) == (100, 60, 160, 120)
    off = _corners([[500.0, 400.0, 0.0, 10.0, 10.0]])
    assert focus_box([off], (120, 160)) == (0, 0, 160, 120)


def test_detection_picture_frame_and_crop():
    s = _sample()
    d = _detections([[80.0, 60.0, 0.0, 30.0, 20.0], [40.0, 40.0, 0.5, 20.0, 20.0]], [1.5, 0.2])
    hit = detection_picture(s.rgb, s.positives, d.corners, d.scores, success=True, frame=3)
    assert hit.shape == (120, 160, 3) and hit.dtype == np.uint8
    assert (hit[0, 0] == HIT_COLOUR).all() and (hit[-1, -1] == HIT_COLOUR).all() and (hit[2, 80] == HIT_COLOUR).all()
    assert (hit[60, 3:157] != 0).any()  # something drawn inside
    miss = detection_picture(s.rgb, s.positives, d.corners, success=False, box=(50, 30, 110, 90))
    assert miss.shape == (60, 60, 3) and (miss[0, 0] == MISS_COLOUR).all()
    plain = detection_picture(s.rgb, s.positives, d.corners[:0])
    assert (plain[0, 0] == 0).all()  # no frame without a verdict, no detection drawn
    assert (plain != 0).any()  # the truth is drawn
    top1_only = detection_picture(s.rgb, s.positives[:0], d.corners, top_k=1)
    second = d.corners[1].round().long()
    assert (top1_only[int(second[0, 1]), int(second[0, 0])] == 0).all()  # rank 2 left out


def test_detection_picture_errors():
    s = _sample()
    with pytest.raises(ShapeError, match=r"\(k, 4, 2\)"):
        detection_picture(s.rgb, s.positives, torch.zeros(2, 4))
    with pytest.raises(ShapeError, match="scores has 1 entries"):
        detection_picture(s.rgb, s.positives, s.positives.repeat(2, 1, 1), [0.1])
    with pytest.raises(ConfigError, match="not inside"):
        detection_picture(s.rgb, s.positives, s.positives, box=(0, 0, 500, 10))


def _results():
    good = _detections([[80.0, 60.0, 0.0, 30.0, 20.0]], [1.0])
    bad = _detections([[20.0, 20.0, 1.0, 10.0, 10.0]], [0.3])
    per = lambda ok: [  # noqa: E731
        {"image_id": "0100", "success": True, "seconds": 0.5, "detections": good},
        {"image_id": "0101", "success": ok, "seconds": 0.7, "detections": good if ok else bad},
    ]
    return {"exact": {"per_image": per(True)}, "fast": {"per_image": per(False)}}


def test_split_hits_and_failures():
    hits, fails = split_hits_and_failures(_results())
    assert hits == ["0100"] and fails == ["0101"]
    with pytest.raises(ConfigError, match="empty"):
        split_hits_and_failures({})


def test_detector_comparison_one_row_per_image_one_column_per_detector():
    ds = [_sample("0100"), _sample("0101")]
    grid = detector_comparison(ds, _results(), zoom=False, height=None)
    # cells: 120 + 22 (title) high, 160 wide, 6 px gaps
    assert grid.shape == (2 * 142 + 6, 2 * 160 + 6, 3)
    assert (grid[22 + 0, 160 + 6] == HIT_COLOUR).all()  # row 1, fast: hit
    assert (grid[142 + 6 + 22, 160 + 6] == MISS_COLOUR).all()  # row 2, fast: miss
    assert (grid[142 + 6 + 22, 0] == HIT_COLOUR).all()  # row 2, exact: hit
    big = [SimpleNamespace(image_id=s.image_id, rgb=torch.zeros(3, 240, 320, dtype=torch.uint8), positives=s.positives) for s in ds]
    zoomed = detector_comparison(big, _results(), ["0101"])
    # one row; both cells cropped to one box round the truth at (80, 60) and the miss at (20, 20),
    # grown to focus_box's 160 px and moved inside the image: (0, 0, 160, 160)
    assert zoomed.shape[0] == 240 + 22  # scaled to the default row height, plus the title
    assert zoomed.shape[1] == 2 * 240 + 6  # a square zoom, narrower than the whole image scaled alike (2 x 320 + 6)
    with pytest.raises(ConfigError, match="keep_detections=True"):
        detector_comparison(ds, {"exact": {"per_image": [{"image_id": "0100", "success": True, "seconds": 0.1}]}})
    with pytest.raises(ConfigError, match="'0999' is not in the dataset"):
        detector_comparison(ds, _results(), ["0999"])


def test_evaluate_detection_keeps_detections_for_pictures(tiny_model, tiny_dataset):
    res = {det: evaluate_detection(tiny_model, tiny_dataset, det, indices=[5, 6], progress=False, keep_detections=True, top_k=3, **COARSE)
           for det in ("exact", "fast")}
    for r in res.values():
        for p in r["per_image"]:
            d = p["detections"]
            assert isinstance(d, Detections) and d.corners.shape[1:] == (4, 2) and 1 <= d.corners.shape[0] <= 3
            assert p["top1"] == d.corners[0].tolist()
    picture = detector_comparison(tiny_dataset, res, top_k=3)
    assert picture.ndim == 3 and picture.shape[2] == 3 and picture.dtype == np.uint8
    without = evaluate_detection(tiny_model, tiny_dataset, "exact", indices=[5], progress=False, **COARSE)
    assert "detections" not in without["per_image"][0]


def test_detection_summary_sets_ours_beside_table_2():
    res = {"exact": {"n_images": 2, "accuracy": 0.5, "seconds_per_image": 1.25, "per_image": [{"success": True}, {"success": False}]}}
    md = detection_summary_markdown(res)
    assert "| exact (ours) | 2 | 1 (50.0 %) | 1.2 |" in md
    assert "89.40 %" in md and "88.79" not in md
    assert "88.79 %" in detection_summary_markdown(res, split="object")
    with pytest.raises(ConfigError, match="split must be one of"):
        detection_summary_markdown(res, split="pixel")
    # a consensus run also has its highest-scoring candidate's success: a column beside the top-1
    res["fast"] = {"n_images": 2, "accuracy": 1.0, "accuracy_score_top1": 0.5, "seconds_per_image": 0.5,
                   "per_image": [{"success": True, "success_score_top1": False}, {"success": True, "success_score_top1": True}]}
    md = detection_summary_markdown(res)
    assert "| detector | images | top-1 correct | highest score | s / image |" in md
    assert "| fast (ours) | 2 | 2 (100.0 %) | 1 (50.0 %) | 0.5 |" in md
    assert "| exact (ours) | 2 | 1 (50.0 %) | – | 1.2 |" in md
    assert all(line.count("|") == 6 for line in md.strip().splitlines())
