"""Detections drawn on their images: the top-k grasps of a detector over the labelled ones, and
several detectors side by side, hits and failures.

A picture shows the image's labelled positive rectangles in thin gray, a detector's ranks 2..k
in thin colour, and its top-1 thick (plates red, opening blue, see :mod:`dlsr_torch.viz.draw`)
with its score; a frame says whether the top-1 is a correct grasp under the rectangle metric
(green: hit, red: miss), the success criterion of :mod:`dlsr_torch.evaluation.detection`.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from dlsr_torch.errors import ConfigError, ShapeError
from dlsr_torch.viz.draw import draw_grasps
from dlsr_torch.viz.tiles import side_by_side

__all__ = [
    "HIT_COLOUR",
    "MISS_COLOUR",
    "detection_picture",
    "focus_box",
    "detector_comparison",
    "split_hits_and_failures",
    "detection_summary_markdown",
]

HIT_COLOUR = (40, 170, 60)  # RGB: frame of a picture whose top-1 is a correct grasp
MISS_COLOUR = (220, 40, 40)  # RGB: frame of a miss
_TRUTH = dict(plate_colour=(170, 170, 170), opening_colour=(110, 110, 110), thickness=1)
_RUNNER_UP = dict(plate_colour=(240, 150, 150), opening_colour=(150, 180, 240), thickness=1)


def focus_box(
    corners: Sequence[torch.Tensor],
    image_size: tuple[int, int],
    *,
    margin: int = 30,
    min_side: int = 160,
) -> tuple[int, int, int, int]:
    """A box ``(x0, y0, x1, y1)`` (pixels, ``x1``/``y1`` exclusive) round every rectangle of
    ``corners`` (each ``(N_i, 4, 2)``), grown by ``margin`` and to at least ``min_side`` on each
    axis (a box that would cross the image's edge is moved inside it, so it keeps ``min_side``
    where the image is that large), then clipped to the image ``(H, W)``; the whole image when
    no rectangle reaches it. Used to zoom every detector's picture of one image on the same part
    of it."""
    h, w = image_size
    pts = [c.reshape(-1, 2).double() for c in corners if c.numel()]
    if not pts:
        return 0, 0, w, h
    xy = torch.cat(pts)
    lo, hi = xy.min(dim=0).values, xy.max(dim=0).values
    box = []
    for axis, size in ((0, w), (1, h)):
        a, b = float(lo[axis]) - margin, float(hi[axis]) + margin
        if b - a < min_side:
            mid = 0.5 * (a + b)
            a, b = mid - min_side / 2, mid + min_side / 2
        if b - a <= size:  # shift inside the image rather than cut the zoom short
            shift = max(0.0, -a) - max(0.0, b - size)
            a, b = a + shift, b + shift
        a, b = max(0, int(np.floor(a))), min(size, int(np.ceil(b)))
        if a >= b:  # every rectangle off the image on this axis
            a, b = 0, size
        box.append((a, b))
    (x0, x1), (y0, y1) = box
    return x0, y0, x1, y1


def detection_picture(
    rgb: torch.Tensor | np.ndarray,
    truths: torch.Tensor,
    corners: torch.Tensor,
    scores: torch.Tensor | Sequence[float] | None = None,
    *,
    success: bool | None = None,
    top_k: int | None = None,
    box: tuple[int, int, int, int] | None = None,
    frame: int = 4,
) -> np.ndarray:
    """Draw a detector's top rectangles over the labelled ones.

    Args:
        rgb: ``(3, H, W)`` or ``(H, W, 3)`` image, uint8 or float in [0, 1].
        truths: ``(M, 4, 2)`` labelled positive rectangles (gray).
        corners: ``(k, 4, 2)`` detections, best first (the top-1 thick, with its score).
        scores: ``(k,)`` their scores, written beside them (None: no text).
        success: the top-1's verdict, drawn as a green (hit) or red (miss) frame; None: no frame.
        top_k: draw at most this many detections (default: all).
        box: ``(x0, y0, x1, y1)`` crop of the picture (e.g. :func:`focus_box`), None: whole image.
        frame: frame width in pixels.

    Returns:
        ``(H', W', 3)`` uint8 RGB.
    """
    if corners.dim() != 3 or corners.shape[1:] != (4, 2):
        raise ShapeError(f"corners must be (k, 4, 2), got {tuple(corners.shape)}")
    if scores is not None and len(scores) != corners.shape[0]:
        raise ShapeError(f"scores has {len(scores)} entries but corners has {corners.shape[0]} rectangles")
    k = corners.shape[0] if top_k is None else min(int(top_k), corners.shape[0])
    picture = draw_grasps(rgb, truths, **_TRUTH)
    score_list = None if scores is None else [float(s) for s in scores][:k]
    if k > 1:  # the runners-up first, so the top-1 is drawn over them
        labels = None if score_list is None else [f"{i + 1}" for i in range(1, k)]
        picture = draw_grasps(picture, corners[1:k].flip(0), labels=None if labels is None else labels[::-1], **_RUNNER_UP)
    if k >= 1:
        labels = None if score_list is None else [f"1: {score_list[0]:.2f}"]
        picture = draw_grasps(picture, corners[:1], labels=labels, thickness=3)
    if box is not None:
        x0, y0, x1, y1 = box
        if not (0 <= x0 < x1 <= picture.shape[1] and 0 <= y0 < y1 <= picture.shape[0]):
            raise ConfigError(f"box {box} is not inside the {picture.shape[1]}x{picture.shape[0]} image")
        picture = picture[y0:y1, x0:x1]
    if success is not None and frame > 0:
        picture = picture.copy()
        colour = HIT_COLOUR if success else MISS_COLOUR
        picture[:frame], picture[-frame:], picture[:, :frame], picture[:, -frame:] = colour, colour, colour, colour
    return np.ascontiguousarray(picture)


def split_hits_and_failures(results: Mapping[str, Mapping[str, Any]]) -> tuple[list[str], list[str]]:
    """Image ids where every detector of ``results`` hits, and those where at least one misses.

    Args:
        results: ``{detector: evaluate_detection(...) result}`` over the same images.

    Returns:
        ``(hits, failures)``, image ids in the order of the first result.
    """
    if not results:
        raise ConfigError("results is empty: give at least one detector's evaluate_detection result")
    verdicts: dict[str, list[bool]] = {}
    for res in results.values():
        for p in res["per_image"]:
            verdicts.setdefault(p["image_id"], []).append(bool(p["success"]))
    n = len(results)
    hits = [i for i, v in verdicts.items() if len(v) == n and all(v)]
    fails = [i for i, v in verdicts.items() if len(v) == n and not all(v)]
    return hits, fails


def detector_comparison(
    dataset,
    results: Mapping[str, Mapping[str, Any]],
    image_ids: Sequence[str] | None = None,
    *,
    top_k: int = 3,
    zoom: bool = True,
    height: int | None = 240,
) -> np.ndarray:
    """One row per image, one column per detector: :func:`detection_picture` of each.

    Args:
        dataset: the dataset the detections were made on (items with ``image_id``, ``rgb``,
            ``positives``; a :class:`dlsr_torch.data.CornellDataset` or a list of samples).
        results: ``{detector: result}`` of
            :func:`dlsr_torch.evaluation.detection.evaluate_detection` with
            ``keep_detections=True``.
        image_ids: which images, in order (default: every image of the first result).
        top_k: detections drawn per picture.
        zoom: crop each row to :func:`focus_box` of its truths and detections.
        height: scale every picture to this many pixels high (None: as drawn), so rows of
            different zooms line up.

    Returns:
        ``(H, W, 3)`` uint8 RGB; each cell titled ``<detector> <image id>: hit`` (or ``miss``);
        the times are in ``results``, not in the picture (they depend on the machine's load).
    """
    if not results:
        raise ConfigError("results is empty: give at least one detector's evaluate_detection result")
    per_detector = {}
    for name, res in results.items():
        rows = {p["image_id"]: p for p in res["per_image"]}
        if any("detections" not in p for p in rows.values()):
            raise ConfigError(f"results[{name!r}] has no detections; run evaluate_detection(..., keep_detections=True)")
        per_detector[name] = rows
    ids = list(image_ids) if image_ids is not None else [p["image_id"] for p in next(iter(results.values()))["per_image"]]
    if not ids:
        raise ConfigError("no image to draw: image_ids is empty")
    known = dataset.image_ids if hasattr(dataset, "image_ids") else [getattr(dataset[i], "image_id", str(i)) for i in range(len(dataset))]
    index = {str(v): i for i, v in enumerate(known)}
    pictures, titles = [], []
    for image_id in ids:
        missing = [n for n, rows in per_detector.items() if image_id not in rows]
        if image_id not in index:
            raise ConfigError(f"image {image_id!r} is not in the dataset (it has {len(index)} images)")
        if missing:
            raise ConfigError(f"image {image_id!r} has no detection from {missing}")
        sample = dataset[index[image_id]]
        dets = {n: rows[image_id]["detections"] for n, rows in per_detector.items()}
        box = None
        if zoom:
            box = focus_box([sample.positives] + [d.corners[:top_k] for d in dets.values()], tuple(sample.rgb.shape[-2:]))
        for name, rows in per_detector.items():
            p, d = rows[image_id], dets[name]
            picture = detection_picture(sample.rgb, sample.positives, d.corners, d.scores, success=p["success"], top_k=top_k, box=box)
            if height is not None and picture.shape[0] != height:
                width = max(1, round(picture.shape[1] * height / picture.shape[0]))
                picture = cv2.resize(picture, (width, int(height)), interpolation=cv2.INTER_AREA)
            pictures.append(picture)
            titles.append(f"{name} {image_id}: {'hit' if p['success'] else 'miss'}")
    return side_by_side(pictures, titles, n_cols=len(per_detector))


def detection_summary_markdown(results: Mapping[str, Mapping[str, Any]], split: str = "image") -> str:
    """A markdown table: each detector's top-1 accuracy and time per image on the images of
    ``results`` (``{detector: evaluate_detection result}``), and the paper's Table 2 number for
    ``split`` (:data:`dlsr_torch.evaluation.paper.PAPER_DETECTION`) below them. When a run used
    a consensus top-1, a "highest score" column gives the same run's highest-scoring candidate's
    accuracy beside it (``accuracy_score_top1``)."""
    from dlsr_torch.evaluation.paper import PAPER_DETECTION

    if split not in PAPER_DETECTION:
        raise ConfigError(f"split must be one of {', '.join(PAPER_DETECTION)}, got {split!r}")
    # runs with a consensus top-1 also record their highest-scoring candidate's success: a column beside it
    by_score = any("accuracy_score_top1" in r for r in results.values())
    extra = (" highest score |", "---|") if by_score else ("", "")
    lines = ["| detector | images | top-1 correct |" + extra[0] + " s / image |", "|---|---|---|" + extra[1] + "---|"]
    for name, r in results.items():
        n_hit = sum(bool(p["success"]) for p in r["per_image"])
        cell = ""
        if by_score and "accuracy_score_top1" in r:
            n_score = sum(bool(p["success_score_top1"]) for p in r["per_image"])
            cell = f" {n_score} ({100 * r['accuracy_score_top1']:.1f} %) |"
        elif by_score:
            cell = " – |"
        lines.append(f"| {name} (ours) | {r['n_images']} | {n_hit} ({100 * r['accuracy']:.1f} %) |{cell} {r['seconds_per_image']:.1f} |")
    paper = PAPER_DETECTION[split]
    lines.append(f"| paper ({paper.note}) | the Cornell dataset | {100 * paper.accuracy:.2f} % |" + (" – |" if by_score else "") + " – |")
    return "\n".join(lines) + "\n"
