r"""Hard negative mining for the detection model.

A recognizer trained on the labelled rectangles (and random non-grasps) ranks the few hundred
thousand candidates of a detection grid, most of them unlike any training rectangle; on the
real Cornell images its top-1 was, most often, a 10 x 10 px square on the object's edge. The
standard remedy of sliding-window detectors (Dalal & Triggs, CVPR 2005; Felzenszwalb et al.,
PAMI 2010) is applied here: score many candidates of the *training* images, keep the
highest-scoring ones that are not grasps under the rectangle metric, add them as negatives and
refit the SVM (the dictionary and the whitening are kept: they are unsupervised).

Only training images and their labels are used. Two sources of candidates:

* ``"random"``: drawn like the grid (:func:`dlsr_torch.pipeline.random_negative_rectangles`,
  centres within ``radius`` px of a labelled grasp) and scored exactly
  (:meth:`GraspRecognizer.score_rectangles`), or, for a model with a slow coder (LARS), through
  its cascade (:mod:`dlsr_torch.detection.cascade`): a proposal model ranks them and the model
  scores only the best ``rescore_top``;
* ``"detector"``: the fast detector's own best candidates on the training image (the whole
  grid over the search region, ranked as at test time, size prior included), those that fail
  the rectangle metric against the image's grasps: the detector's false positives, "bootstrapping"
  in Felzenszwalb et al.'s sense. They are cropped and coded exactly like every training rectangle.

From the same detector pass, its best candidates that *pass* the metric can join as positives
(``positives_per_image``): grid rectangles of other sizes and angles than the labelled ones that
still count as correct top-1 detections. The labelled grasps alone teach the SVM to recognise
grasps; these teach it which of the grid's candidates the top-1 is judged correct for.
"""

from __future__ import annotations

from typing import Any, Iterable

import torch

from dlsr_torch.crops.symmetry import n_copies
from dlsr_torch.errors import ConfigError

__all__ = ["hard_negative_crops", "detector_negative_crops", "detector_crops", "fit_with_hard_negatives", "MINING_SOURCES"]

#: where :func:`fit_with_hard_negatives` draws its candidates from
MINING_SOURCES = ("random", "detector")


def hard_negative_crops(
    model: Any,
    sample: Any,
    *,
    n_candidates: int = 300,
    per_image: int = 10,
    generator: torch.Generator,
    radius: float = 60.0,
    augment: list | tuple = (),
    proposals: Any = None,
    rescore_top: int = 0,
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
        augment: symmetry copies of the kept crops, appended (:func:`_with_copies`).
        proposals: a proposal model (:func:`dlsr_torch.detection.cascade.fit_proposal_model`)
            that ranks the candidates first, as the cascade detector ranks its grid: only its
            best ``rescore_top`` are scored by ``model``, and the ``per_image`` kept are
            ``model``'s best among them. None: ``model`` scores every candidate.
        rescore_top: with ``proposals``, how many candidates ``model`` scores (at least
            ``per_image``).

    Returns:
        ``crops (n, C, S, S)``, ``crop_mask (n, S, S)`` on the model's device (cut on the
        sample's, scored on the model's) and the number of kept candidates that the model
        scored as grasps (score > 0), ``n <= per_image`` (times the copies).

    Raises:
        ConfigError: ``rescore_top`` below ``per_image`` with ``proposals``, or proposals whose
            crops differ from the model's.
    """
    _check_mining_proposals(model, proposals, rescore_top, per_image)
    crops, mask, _, n_fp = _random_negatives(model, sample, n_candidates=n_candidates, per_image=per_image, generator=generator,
                                             radius=radius, augment=augment, proposals=proposals, rescore_top=rescore_top)
    return crops, mask, n_fp


def _check_mining_proposals(model: Any, proposals: Any, rescore_top: int, per_image: int) -> None:
    if proposals is None:
        if rescore_top:
            raise ConfigError(f"rescore_top = {rescore_top} re-scores the proposals' best candidates: give proposals too")
        return
    if isinstance(rescore_top, bool) or not isinstance(rescore_top, int) or rescore_top < per_image:
        raise ConfigError(f"with proposals, rescore_top must be an integer >= per_image = {per_image} (the model's candidates "
                          f"to keep from), got {rescore_top!r}")
    for key in ("crop_size", "patch_size", "n_channels"):
        if getattr(proposals.config, key) != getattr(model.config, key):
            raise ConfigError(f"proposals have {key} = {getattr(proposals.config, key)}, the model {getattr(model.config, key)}")


def _random_negatives(model: Any, sample: Any, *, n_candidates: int, per_image: int, generator: torch.Generator, radius: float,
                      augment, proposals: Any, rescore_top: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, int]:
    """:func:`hard_negative_crops` (its arguments checked by the caller), plus the model's
    features ``(n, F)`` of the kept crops when ``augment`` adds no copies (else None): the
    features the scores were computed from, so the refit does not code them again."""
    from dlsr_torch.errors import NotFittedError
    from dlsr_torch.pipeline import random_negative_rectangles, rectangle_crops

    if not model.is_fitted:
        raise NotFittedError("hard negative mining needs a fitted GraspRecognizer")
    h, w = sample.depth.shape
    cand = random_negative_rectangles(sample.positives, n_candidates, image_size=(h, w), generator=generator, radius=radius)
    crops, mask = rectangle_crops(sample, cand, size=model.config.crop_size)  # cut where the sample is (the CPU)
    # scored where the model is; the kept crops and features stay there, as the training ones
    dev = model.features.dictionary.device
    crops, mask = crops.to(dev), mask.to(dev)
    if cand.shape[0] == 0:
        return crops, mask, None, 0
    if proposals is not None:  # the cascade: the proposals' best, then the model's best of them
        first = torch.sort(proposals.decision_function(crops, mask), descending=True, stable=True).indices[:rescore_top]
        crops, mask, cand = crops[first], mask[first], cand[first.to(cand.device)]
    feats = model.features(crops, mask)
    scores = model.svm.decision_function(feats.double())
    top = torch.sort(scores, descending=True, stable=True).indices[:per_image]
    kept, kept_mask, _ = _with_copies(crops[top], mask[top], cand[top.to(cand.device)], augment)
    return kept, kept_mask, None if augment else feats[top], int((scores[top] > 0).sum())


def _with_copies(crops: torch.Tensor, mask: torch.Tensor, corners: torch.Tensor, augment) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The crops of ``corners (n, 4, 2)`` and their symmetry copies
    (:func:`dlsr_torch.crops.symmetry_copies`, ``augment`` as ``PipelineConfig.augment``), and the
    source index of each row."""
    from dlsr_torch.crops import symmetry_copies
    from dlsr_torch.geometry import corners_to_centre

    if not augment:
        return crops, mask, torch.arange(crops.shape[0], device=crops.device)
    return symmetry_copies(crops, mask, corners_to_centre(corners.to(crops.device).double())[:, 2], augment)


def detector_negative_crops(detector: Any, sample: Any, *, per_image: int = 10) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The detector's ``per_image`` best candidates on ``sample`` that are not grasps.

    Args:
        detector: a :class:`~dlsr_torch.detection.fast.FastDetector` (or ExactDetector) whose
            ``top_k`` bounds the pool searched (a few times ``per_image``).
        sample: a training image (``rgb``, ``depth``, ``depth_mask``, ``positives``).
        per_image: how many false positives to keep, best first.

    Returns:
        ``crops (n, C, S, S)``, ``crop_mask (n, S, S)`` (exact crops of the grid rectangles) and
        how many of them the detector scored above 0, ``n <= per_image``.
    """
    crops, mask, _, n_fp = detector_crops(detector, sample, negatives=per_image)
    return crops, mask, n_fp


def detector_crops(detector: Any, sample: Any, *, negatives: int = 10, positives: int = 0,
                   augment: list | tuple = ()) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """The detector's best candidates on ``sample``, labelled by the rectangle metric.

    The ``negatives`` best candidates that fail the metric against the image's grasps (false
    positives), and the ``positives`` best that pass it: grid rectangles that count as correct
    detections although they are not the labelled ones (other sizes and angles within the
    metric's 30 deg and 25 % Jaccard). Training on both teaches the SVM the ranking that the
    top-1 is judged by, on the detector's own candidates.

    Args:
        detector: a detector whose ``top_k`` bounds the pool searched.
        sample: a training image (``rgb``, ``depth``, ``depth_mask``, ``positives``).
        negatives, positives: how many of each to keep, best first.
        augment: symmetry copies of the kept crops, appended with their labels.

    Returns:
        ``crops (n, C, S, S)``, ``crop_mask (n, S, S)``, ``labels (n,)`` bool (the negatives
        first, then each copy in the same order) and how many of the negatives the detector
        scored above 0.
    """
    from dlsr_torch.geometry import rectangle_metric_batch
    from dlsr_torch.pipeline import rectangle_crops

    # a detector answers on its model's device; the crops come from the sample, as the labelled ones
    det = detector.detect(sample).to(sample.positives.device)
    corners = det.corners.double()
    correct = rectangle_metric_batch(corners, sample.positives.double())  # no truths: every candidate is wrong
    neg = (~correct).nonzero().flatten()[:negatives]
    pos = correct.nonzero().flatten()[:positives]
    keep = torch.cat([neg, pos])
    kept = corners[keep].to(sample.positives.dtype)
    # the detector's camera for the normals, as its own maps used
    crops, mask = rectangle_crops(sample, kept, size=detector.model.config.crop_size, intrinsics=getattr(detector, "intrinsics", None))
    labels = torch.cat([torch.zeros(neg.numel(), dtype=torch.bool), torch.ones(pos.numel(), dtype=torch.bool)]).to(crops.device)
    crops, mask, src = _with_copies(crops, mask, kept, augment)
    return crops, mask, labels[src], int((det.scores[neg] > 0).sum())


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
    source: str = "random",
    detector_kwargs: dict | None = None,
    features: tuple[torch.Tensor, torch.Tensor] | None = None,
    positives_per_image: int = 0,
    proposals: Any = None,
    rescore_top: int = 0,
) -> dict:
    """Fit ``model`` on the crops, then mine hard negatives on ``samples`` and refit its SVM.

    Args:
        model: an unfitted or fitted :class:`~dlsr_torch.pipeline.GraspRecognizer` (fitted on
            ``crops`` first when it is not).
        crops, crop_mask, labels: the training rectangles ``(N, C, S, S)``, ``(N, S, S)``, ``(N,)``.
        samples: the training images the crops come from (a sequence: read once per round).
        rounds: mining rounds; each adds up to ``per_image`` negatives per image.
        n_candidates, per_image, radius: see :func:`hard_negative_crops` (``n_candidates`` and
            ``radius``: random source only).
        seed: seeds the candidate draws.
        source: ``"random"`` (:func:`hard_negative_crops`) or ``"detector"``
            (:func:`detector_crops`, with a :class:`~dlsr_torch.detection.fast.FastDetector`
            of the current model per round, built with ``detector_kwargs``; its ``top_k`` is
            ``5 (per_image + positives_per_image)`` unless given).
        detector_kwargs: the detector's keyword arguments (grid, size prior, ...), as at test time.
        features: ``(F (N', 8K), labels (N',))`` training features to start from instead of
            coding ``crops`` (the ``"features"`` of a previous call, to mine once more from
            another source); the model must then be fitted.
        positives_per_image: ``"detector"`` source only: also this many of the detector's best
            candidates that pass the rectangle metric, added as positives
            (:func:`detector_crops`); 0: none.
        proposals, rescore_top: ``"random"`` source only: a proposal model ranks the random
            candidates and ``model`` scores its best ``rescore_top`` (:func:`hard_negative_crops`),
            the cascade's own mining for a model whose coder is slow (LARS: each candidate is
            361 solver runs). None: ``model`` scores them all. (The ``"detector"`` source runs
            the cascade when ``detector_kwargs`` hold ``proposals`` and ``rescore_top``.)

    Returns:
        ``{"rounds", "source", "mined": [per round], "false_positives": [per round: mined ones the
        model of that round scored > 0], "n_train", "features": (F, labels)}``, with
        ``"mined_positives": [per round]`` when ``positives_per_image``; the model is refitted
        in place.

    Raises:
        ConfigError: bad ``rounds``, ``n_candidates``, ``per_image``, ``positives_per_image`` or
        ``source``.
    """
    if source not in MINING_SOURCES:
        raise ConfigError(f"source must be one of {', '.join(MINING_SOURCES)}, got {source!r}")
    for name, val in (("rounds", rounds), ("n_candidates", n_candidates), ("per_image", per_image)):
        least = 0 if name == "rounds" else 1
        if isinstance(val, bool) or not isinstance(val, int) or val < least:
            raise ConfigError(f"{name} must be an integer >= {least}, got {val!r}")
    if isinstance(positives_per_image, bool) or not isinstance(positives_per_image, int) or positives_per_image < 0:
        raise ConfigError(f"positives_per_image must be an integer >= 0, got {positives_per_image!r}")
    if positives_per_image and source != "detector":
        raise ConfigError(f"positives_per_image needs source='detector' (the detector's correct candidates), got source={source!r}")
    if proposals is not None and source != "random":
        raise ConfigError("proposals= ranks the random source's candidates; for source='detector' put proposals and "
                          "rescore_top in detector_kwargs")
    if proposals is not None or rescore_top:
        _check_mining_proposals(model, proposals, rescore_top, per_image)
    if features is not None:
        if not model.is_fitted:
            raise ConfigError("features= continues a previous mining run: the model must be fitted")
        feats, y = features
    else:
        if not model.is_fitted:
            model.fit(crops, crop_mask, labels)
        feats = model.features(crops, crop_mask)
        y = labels.clone()
    if not (hasattr(samples, "__len__") and hasattr(samples, "__getitem__")):
        samples = list(samples)  # a sequence is kept as it is: a lazy one reads an image at a time
    g = torch.Generator().manual_seed(seed)  # candidates are drawn on the CPU, as the samples are read
    dev = model.features.dictionary.device  # and scored and coded on the model's device
    mined, fps, mined_pos = [], [], []
    for _ in range(rounds):
        new_f, new_y, n_fp = [], [], 0
        detector = None
        if source == "detector":
            from dlsr_torch.detection.fast import FastDetector
            from dlsr_torch.detection.scorer import default_compile

            top_k = 5 * (per_image + positives_per_image)
            kw = {"top_k": top_k, **(detector_kwargs or {})}
            if kw.get("compile") is None:  # a run over many images compiles the coder: scorer.compile_enabled
                kw["compile"] = default_compile(model.features.dictionary.device, len(samples))
            detector = FastDetector(model, **kw)  # folds this round's SVM
        for s in samples:
            if s.positives.shape[0] == 0:
                continue
            # the mined crops get the symmetry copies the training crops have (config.augment)
            f = None
            if detector is not None:
                c, m, lab, fp = detector_crops(detector, s, negatives=per_image, positives=positives_per_image,
                                               augment=model.config.augment)
            else:
                c, m, f, fp = _random_negatives(model, s, n_candidates=n_candidates, per_image=per_image, generator=g, radius=radius,
                                                augment=model.config.augment, proposals=proposals, rescore_top=rescore_top)
                lab = torch.zeros(c.shape[0], dtype=torch.bool)
            if c.shape[0]:
                # the random source's scores were computed from f; the detector's crops are the sample's (the CPU)
                new_f.append(model.features(c.to(dev), m.to(dev)) if f is None else f)
                new_y.append(lab)
            n_fp += fp
        if not new_f:
            break
        extra, extra_y = torch.cat(new_f), torch.cat(new_y)
        feats = torch.cat([feats, extra])
        y = torch.cat([y, extra_y.to(y.device, y.dtype)])
        model.fit_head(feats, y)
        copies = n_copies(model.config.augment)  # the records count mined rectangles, not their copies
        mined.append(int((~extra_y).sum()) // copies)
        mined_pos.append(int(extra_y.sum()) // copies)
        fps.append(n_fp)
    out = {"rounds": len(mined), "source": source, "mined": mined, "false_positives": fps, "n_train": int(y.shape[0]),
           "features": (feats, y)}
    if positives_per_image:
        out["mined_positives"] = mined_pos
    return out
