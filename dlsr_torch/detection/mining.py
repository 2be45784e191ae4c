r"""Hard negative mining for the detection model.

A recognizer trained on the labelled rectangles (and random non-grasps) ranks the few hundred
thousand candidates of a detection grid, most of them unlike any training rectangle; on the
real Cornell images its top-1 was, most often, a 10 x 10 px square on the object's edge. The
standard remedy of sliding-window detectors (Dalal & Triggs, CVPR 2005; Felzenszwalb et al.,
PAMI 2010) is applied here: score many candidates of the *training* images, keep the
highest-scoring ones that are not grasps under the rectangle metric, add them as negatives and
refit the SVM (the dictionary and the whitening are kept: they are unsupervised).

Only training images and their labels are used; the candidates are drawn like the grid
(:func:`dlsr_torch.pipeline.random_negative_rectangles`, centres within ``radius`` px of a
labelled grasp) and scored exactly (:meth:`GraspRecognizer.score_rectangles`).
"""

from __future__ import annotations

from typing import Any, Iterable

import torch

from dlsr_torch.errors import ConfigError

__all__ = ["hard_negative_crops", "fit_with_hard_negatives"]


def hard_negative_crops(
    model: Any,
    sample: Any,
    *,
    n_candidates: int = 300,
    per_image: int = 10,
    generator: torch.Generator,
    radius: float = 60.0,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The ``per_image`` best-scoring non-grasps among ``n_candidates`` random candidates.

    Args:
        model: a fitted :class:`~dlsr_torch.pipeline.GraspRecognizer`.
        sample: a training image (``rgb``, ``depth``, ``depth_mask``, ``positives``).
        n_candidates: candidates drawn (non-grasps only, see
            :func:`~dlsr_torch.pipeline.random_negative_rectangles`).
        per_image: how many of them to keep.
        generator: the source of randomness.
        radius: candidate centres lie within this many pixels of a labelled grasp's centre.

    Returns:
        ``crops (n, C, S, S)``, ``crop_mask (n, S, S)`` and the number of kept candidates that
        the model scored as grasps (score > 0), ``n <= per_image``.
    """
    from dlsr_torch.pipeline import random_negative_rectangles, rectangle_crops

    h, w = sample.depth.shape
    cand = random_negative_rectangles(sample.positives, n_candidates, image_size=(h, w), generator=generator, radius=radius)
    crops, mask = rectangle_crops(sample, cand, size=model.config.crop_size)
    if cand.shape[0] == 0:
        return crops, mask, 0
    scores = model.decision_function(crops, mask)
    top = torch.sort(scores, descending=True, stable=True).indices[:per_image]
    return crops[top], mask[top], int((scores[top] > 0).sum())


def fit_with_hard_negatives(
    model: Any,
    crops: torch.Tensor,
    crop_mask: torch.Tensor,
    labels: torch.Tensor,
    samples: Iterable[Any],
    *,
    rounds: int = 1,
    n_candidates: int = 300,
    per_image: int = 10,
    seed: int = 0,
    radius: float = 60.0,
) -> dict:
    """Fit ``model`` on the crops, then mine hard negatives on ``samples`` and refit its SVM.

    Args:
        model: an unfitted or fitted :class:`~dlsr_torch.pipeline.GraspRecognizer` (fitted on
            ``crops`` first when it is not).
        crops, crop_mask, labels: the training rectangles ``(N, C, S, S)``, ``(N, S, S)``, ``(N,)``.
        samples: the training images the crops come from (a sequence: read once per round).
        rounds: mining rounds; each adds up to ``per_image`` negatives per image.
        n_candidates, per_image, radius: see :func:`hard_negative_crops`.
        seed: seeds the candidate draws.

    Returns:
        ``{"rounds", "mined": [per round], "false_positives": [per round: mined ones the model
        of that round scored > 0], "n_train"}``; the model is refitted in place.

    Raises:
        ConfigError: bad ``rounds``, ``n_candidates`` or ``per_image``.
    """
    for name, val in (("rounds", rounds), ("n_candidates", n_candidates), ("per_image", per_image)):
        least = 0 if name == "rounds" else 1
        if isinstance(val, bool) or not isinstance(val, int) or val < least:
            raise ConfigError(f"{name} must be an integer >= {least}, got {val!r}")
    if not model.is_fitted:
        model.fit(crops, crop_mask, labels)
    samples = list(samples)
    feats = model.features(crops, crop_mask)
    y = labels.clone()
    g = torch.Generator().manual_seed(seed)
    mined, fps = [], []
    for _ in range(rounds):
        new_f, n_fp = [], 0
        for s in samples:
            if s.positives.shape[0] == 0:
                continue
            c, m, fp = hard_negative_crops(model, s, n_candidates=n_candidates, per_image=per_image, generator=g, radius=radius)
            if c.shape[0]:
                new_f.append(model.features(c, m))
            n_fp += fp
        if not new_f:
            break
        extra = torch.cat(new_f)
        feats = torch.cat([feats, extra])
        y = torch.cat([y, torch.zeros(extra.shape[0], dtype=y.dtype)])
        model.fit_head(feats, y)
        mined.append(int(extra.shape[0]))
        fps.append(n_fp)
    return {"rounds": len(mined), "mined": mined, "false_positives": fps, "n_train": int(y.shape[0])}
