r"""Detection accuracy and its cross-validation (Trottier, Giguère, Chaib-draa, WACV 2017, Table 2).

A detection on an image is a **success** when its top-1 rectangle matches one of the image's
positive (graspable) rectangles under the rectangle metric of Jiang, Moseson, Saxena (ICRA
2011): angle within 30 degrees and Jaccard index above 25 %
(:func:`dlsr_torch.geometry.rectangle_metric`). Detection accuracy is the fraction of images
whose top-1 is a success; an image without positive rectangles counts as a miss.

Cross-validation (image-wise or object-wise, as for recognition): per outer fold a
:class:`GraspRecognizer` with the config's hyper-parameters (no inner search) is fitted on the
labelled rectangle crops of the training images, then run as a detector on every test image.
Each finished fold is written to a checkpoint JSON; a run started again with it skips the
finished folds. Folds are seeded independently
(:func:`~dlsr_torch.evaluation.recognition.fold_seed`), so a resumed run ends with exactly the
result of an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path
from typing import Any, Sequence

import torch
from torch.utils.data import Subset

from dlsr_torch import _compile
from dlsr_torch.evaluation._checkpoint import data_fingerprint, fold_bar, pending_folds, resume_folds, write_checkpoint
from dlsr_torch.errors import ConfigError, check_config_number
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig

__all__ = ["detection_success", "make_detector", "detection_ranking", "evaluate_detection", "fit_detection_model", "detection_cross_validation", "DETECTORS"]

DETECTORS = ("exact", "fast")


def detection_success(detections, truths: torch.Tensor, *, angle_threshold_deg: float = 30.0, iou_threshold: float = 0.25) -> bool:
    """Is the top-1 rectangle of ``detections`` a correct grasp?

    Args:
        detections: a :class:`dlsr_torch.detection.types.Detections` (or a ``(4, 2)`` / ``(1, 4, 2)``
            corners tensor of the top-1 rectangle).
        truths: ``(M, 4, 2)`` the image's positive rectangles.

    Returns:
        True when the top-1 matches some truth under the rectangle metric; False when there is no
        detection or no truth.
    """
    from dlsr_torch.geometry import rectangle_metric

    top = detections if isinstance(detections, torch.Tensor) else detections.corners[:1]
    if top.dim() == 2:
        top = top[None]
    if top.shape[0] == 0 or truths.shape[0] == 0:
        return False
    return bool(rectangle_metric(top[0].double(), truths.double().to(top.device), angle_threshold_deg=angle_threshold_deg, iou_threshold=iou_threshold))


def make_detector(model: GraspRecognizer, detector: str = "exact", **kwargs):
    """An :class:`~dlsr_torch.detection.exact.ExactDetector` or ``FastDetector`` around ``model``."""
    if detector == "exact":
        from dlsr_torch.detection.exact import ExactDetector

        return ExactDetector(model, **kwargs)
    if detector == "fast":
        try:
            from dlsr_torch.detection.fast import FastDetector
        except ImportError as exc:
            raise ConfigError(f"detector='fast' needs dlsr_torch.detection.fast.FastDetector, which cannot be imported ({exc}); use detector='exact'") from None
        return FastDetector(model, **kwargs)
    raise ConfigError(f"detector must be one of {', '.join(DETECTORS)}, got {detector!r}")


def detection_ranking(dataset, train_indices: Sequence[int], *, sizes: Sequence[int] = range(10, 91, 10), size_prior: float = 1.0,
                      consensus: int | None = None) -> dict[str, Any]:
    """The detector arguments that rank candidates as the CLI's detection verbs and the demo do.

    Candidates are ranked by SVM score plus ``size_prior`` x the (w, h) log prior of the grasps
    of the training images ``train_indices`` (:class:`~dlsr_torch.detection.prior.SizePrior`,
    only their labels are read), and the top-1 is the consensus one among the best ``consensus``
    (:mod:`dlsr_torch.detection.consensus`). A detector built without them ranks by SVM score
    alone (the library's default), which on Cornell picks 10-20 px squares far more often.

    Args:
        dataset: the images, a :class:`~dlsr_torch.data.CornellDataset` or any indexable of samples.
        train_indices: the training images (never the test ones: the prior is learned).
        sizes: the candidate grid's side lengths, for the prior's table.
        size_prior: the prior's weight (0: none).
        consensus: how many of the best candidates the consensus re-ranks (0: none; None: the
            CLI default, :data:`~dlsr_torch.detection.consensus.DEFAULT_CONSENSUS_TOP`).

    Returns:
        ``{"size_prior": SizePrior, "consensus": N}``, without the keys that are off; pass it
        to :func:`make_detector` / :func:`evaluate_detection` beside the grid.
    """
    from dlsr_torch.detection.consensus import DEFAULT_CONSENSUS_TOP, check_consensus

    consensus = DEFAULT_CONSENSUS_TOP if consensus is None else consensus
    check_consensus(consensus, 1.0)
    check_config_number("size_prior", size_prior, positive=False)
    out: dict[str, Any] = {}
    if size_prior:
        from dlsr_torch.detection.prior import SizePrior

        out["size_prior"] = SizePrior.from_dataset(dataset, [int(i) for i in train_indices], sizes=tuple(sizes), weight=float(size_prior))
    if consensus:
        out["consensus"] = int(consensus)
    return out


def evaluate_detection(
    model: GraspRecognizer,
    dataset,
    detector: str = "exact",
    indices: Sequence[int] | None = None,
    progress: bool = True,
    keep_detections: bool = False,
    **detector_kwargs,
) -> dict[str, Any]:
    """Detection accuracy of ``model`` on (a subset of) ``dataset``.

    Args:
        model: a fitted :class:`GraspRecognizer`.
        dataset: indexable, items :class:`dlsr_torch.data.GraspSample`.
        detector: ``"exact"`` or ``"fast"``.
        indices: the images to use (default: all).
        progress: show a progress bar over images.
        keep_detections: also keep each image's :class:`~dlsr_torch.detection.types.Detections`
            (its top-k) under ``"detections"`` in ``per_image``, e.g. to draw them.
        **detector_kwargs: passed to the detector (``stride``, ``sizes``, ``angles_deg``, ...).
            Either detector's ``compile`` defaults to on for 8 images or more
            (:func:`dlsr_torch.detection.scorer.compile_enabled`; ``DLSR_COMPILE=0`` turns it off):
            the fast detector's coders, the exact one's batched OMP.

    Returns:
        ``{"task": "detection", "detector", "n_images", "accuracy", "seconds_per_image",
        "per_image": [{"image_id", "success", "score", "top1", "seconds"}, ...]}``; with a
        detector's ``consensus``, also ``accuracy_score_top1`` and each image's
        ``success_score_top1``: those of the highest-scoring candidate of the same run. An image
        without a grasp rectangle counts as a miss, and a :class:`~dlsr_torch.errors.DataWarning`
        counts them. With a compiled detector, its kernels are built first (its ``warm_up``),
        and a fast detector also detects the first image once untimed before the timed pass
        (torch.compile's one-off build is not a per-image cost; an exact detection takes a
        minute, and its warm-up scores the code path of one); ``warmup_seconds`` gives the time.
    """
    from dlsr_torch.detection.consensus import score_top1_corners

    idx = list(range(len(dataset))) if indices is None else [int(i) for i in indices]
    if detector in DETECTORS and detector_kwargs.get("compile") is None:
        from dlsr_torch.detection.scorer import default_compile

        # a run over many images compiles the coders (unless DLSR_COMPILE=0): scorer.compile_enabled
        detector_kwargs = {**detector_kwargs, "compile": default_compile(model.features.dictionary.device, len(idx))}
    det = make_detector(model, detector, **detector_kwargs)
    warmup = None
    if idx and getattr(det, "compile", False):
        # torch.compile builds each kernel on its first call (seconds): every kernel first, then
        # one untimed detection of the first image, so seconds_per_image is the steady-state time
        t = time.perf_counter()
        if hasattr(det, "warm_up"):  # a detector without one may only compile on use
            det.warm_up()
        if detector == "fast":
            det.detect(dataset[idx[0]])
        warmup = time.perf_counter() - t
    it = idx
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(idx, desc=f"{detector} detection", unit="img")
    per_image = []
    unlabelled = []
    for i in it:
        sample = dataset[i]
        if sample.positives.shape[0] == 0:
            unlabelled.append(getattr(sample, "image_id", str(i)))
        t = time.perf_counter()
        d = det.detect(sample)
        seconds = time.perf_counter() - t
        per_image.append({
            "image_id": getattr(sample, "image_id", str(i)), "success": detection_success(d, sample.positives),
            "score": float(d.scores[0]), "top1": d.corners[0].tolist(), "seconds": seconds,
        })
        if "consensus" in d.info:  # the same run's highest-score top-1, for the comparison
            per_image[-1]["success_score_top1"] = detection_success(score_top1_corners(d), sample.positives)
        if keep_detections:
            per_image[-1]["detections"] = d
    if unlabelled:
        import warnings

        from dlsr_torch.errors import DataWarning

        warnings.warn(f"{len(unlabelled)} of {len(per_image)} image(s) have no grasp rectangle and count as misses "
                      f"({', '.join(unlabelled[:10])}{' ...' if len(unlabelled) > 10 else ''})", DataWarning, stacklevel=2)
    n = len(per_image)
    out = {
        "task": "detection",
        "detector": detector,
        "n_images": n,
        "accuracy": sum(p["success"] for p in per_image) / n if n else float("nan"),
        "seconds_per_image": sum(p["seconds"] for p in per_image) / n if n else float("nan"),
        "per_image": per_image,
    }
    if warmup is not None:
        out["warmup_seconds"] = warmup
    if n and all("success_score_top1" in p for p in per_image):
        out["accuracy_score_top1"] = sum(p["success_score_top1"] for p in per_image) / n
    return out


def _fast_options() -> set[str]:
    """The keyword arguments :class:`~dlsr_torch.detection.fast.FastDetector` takes."""
    import inspect

    from dlsr_torch.detection.fast import FastDetector

    return set(inspect.signature(FastDetector.__init__).parameters) - {"self", "model"}


def fit_detection_model(
    dataset,
    config: PipelineConfig,
    train,
    train_indices: Sequence[int],
    *,
    seed: int = 0,
    detector_kwargs: dict | None = None,
    hard_negatives: int = 0,
    detector_negatives: int = 0,
    detector_positives: int = 0,
    size_prior: float = 1.0,
    proposals: int = 0,
    mine_top: int = 0,
) -> tuple[GraspRecognizer, dict, dict]:
    """One fold's detection model, as :func:`detection_cross_validation` trains it.

    A :class:`GraspRecognizer` is fitted on the labelled crops of the training images, then
    refitted with mined non-grasps (random, then the fold detector's false positives) when asked;
    the size prior is fitted on the training grasps. Only the training images are read.

    Args:
        dataset: the :class:`~dlsr_torch.data.CornellDataset`.
        config: the pipeline; its ``seed`` is replaced by ``seed``.
        train: the training images' crops (``crops_of_dataset(...).subset(train_indices)``),
            without symmetry copies: ``config.augment``'s are made here.
        train_indices: the training images' indices in ``dataset``.
        seed: seeds the dictionary learning and the mining.
        detector_kwargs, hard_negatives, detector_negatives, detector_positives, size_prior,
            proposals, mine_top: as in :func:`detection_cross_validation`.

    Returns:
        ``(model, detector_kwargs, mined)``: the fitted model, the detector's keyword arguments
        with the fitted ``size_prior`` added, and each mining source's record.
    """
    train = train.augmented(config.augment)  # symmetry copies of the training crops (PipelineConfig.augment)
    model = GraspRecognizer(config.replace(seed=seed))
    # GraspRecognizer.fit, keeping the training features for the mining's refits (a LARS model
    # codes 361 patches per crop: coding them once more would double its training time)
    model.features.fit(train.crops, train.mask)
    start = (model.features(train.crops, train.mask), train.labels.clone())
    model.fit_head(start[0], train.labels)
    kwargs = dict(detector_kwargs or {})
    train_indices = [int(i) for i in train_indices]
    if size_prior:
        from dlsr_torch.detection.prior import SizePrior

        kwargs["size_prior"] = SizePrior.from_dataset(dataset, train_indices, sizes=kwargs.get("sizes", range(10, 91, 10)),
                                                      weight=size_prior)
    cascade = {}
    if proposals:
        from dlsr_torch.detection.cascade import PROPOSAL_CODERS, fit_proposal_model

        if model.features.coder.name in PROPOSAL_CODERS:  # the others have a matmul path: no cascade
            # on the labelled (and random non-grasp) crops, before mining: the mined ones are not
            # kept, and the mining passes run the cascade too (mine_top)
            cascade = {"proposals": fit_proposal_model(model, train.crops, train.mask, train.labels),
                       "rescore_top": max(int(proposals), int(kwargs.get("rescore_top", 0)))}
    mined = {}
    if hard_negatives or detector_negatives:
        from dlsr_torch.detection.mining import fit_with_hard_negatives

        # read on access, one image at a time: a list of all of them would hold ~2.4 MB per
        # 640 x 480 image (1.7 GB for the training part of the full 885-image set) every fold
        train_samples = Subset(dataset, [int(i) for i in train_indices])
        for source, per_image in (("random", hard_negatives), ("detector", detector_negatives)):
            if per_image:
                # the mining detector is the fast one whatever the test detector: the exact
                # detector's own options (chunk_size, share_crops, progress, crop_size) stay out
                fast_options = _fast_options()
                det_kw = {k: v for k, v in kwargs.items() if k != "top_k" and k in fast_options}
                random_cascade = {}
                if cascade and source == "detector":
                    det_kw.update(cascade)
                elif cascade and mine_top:  # the random candidates ranked by the proposals, the best mine_top scored
                    random_cascade = {"proposals": cascade["proposals"], "rescore_top": max(int(mine_top), per_image)}
                info = fit_with_hard_negatives(
                    model, train.crops, train.mask, train.labels, train_samples, rounds=1, per_image=per_image,
                    seed=seed, source=source, features=start, detector_kwargs=det_kw,
                    positives_per_image=detector_positives if source == "detector" else 0, **random_cascade,
                )
                start = info.pop("features")
                mined[source] = info
    kwargs.update(cascade)
    return model, kwargs, mined


def detection_cross_validation(
    dataset,
    config: PipelineConfig,
    *,
    split: str = "image",
    n_folds: int = 5,
    detector: str = "fast",
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    progress: bool = True,
    max_test_images: int | None = None,
    stop_after: int | None = None,
    detector_kwargs: dict | None = None,
    hard_negatives: int = 0,
    size_prior: float = 1.0,
    detector_negatives: int = 0,
    detector_positives: int = 0,
    consensus: int = 0,
    consensus_temperature: float = 1.0,
    proposals: int = 0,
    mine_top: int = 0,
) -> dict[str, Any]:
    """Cross-validated detection accuracy of ``config`` on ``dataset`` (see the module docstring).

    Args:
        dataset: a :class:`~dlsr_torch.data.CornellDataset` (``object_ids`` for object-wise splits).
        config: the pipeline, hyper-parameters used as given.
        split: ``"image"`` or ``"object"``.
        n_folds: K (5 in the paper).
        detector: ``"fast"`` or ``"exact"``.
        seed: seeds the folds and each fold's dictionary learning.
        checkpoint: JSON where each finished fold is recorded; a run started again resumes.
        progress: show progress bars.
        max_test_images: detect on at most this many test images per fold (the first ones); a
            fold's others are named in its ``test_images_left_out``.
        stop_after: stop after this many newly computed folds (to test resuming).
        detector_kwargs: keyword arguments of the detector (grid, top_k, ...).
        hard_negatives: per training image, this many mined non-grasps (one round of
            :func:`dlsr_torch.detection.mining.fit_with_hard_negatives` on the fold's training
            images only) are added before the SVM is refitted; 0: none.
        detector_negatives: per training image, this many of the fold's own fast detector's
            false positives on its training images (after the random mining, if any; see
            :func:`~dlsr_torch.detection.mining.fit_with_hard_negatives`, ``source="detector"``)
            are added before the SVM is refitted once more; 0: none.
        detector_positives: with ``detector_negatives``, also this many of that detector's best
            candidates per training image that pass the rectangle metric, as positives
            (:func:`~dlsr_torch.detection.mining.detector_crops`); 0: none.
        size_prior: weight of a :class:`~dlsr_torch.detection.prior.SizePrior` fitted on the
            fold's training grasps and added to the detector's scores (default 1); 0: none, the SVM
            score alone as in the paper.
        consensus, consensus_temperature: the test detector re-ranks its best ``consensus``
            candidates by expected rectangle-metric success
            (:mod:`dlsr_torch.detection.consensus`); each fold then also records the accuracy of
            its highest-score top-1 (``accuracy_score_top1``). 0: off. The mining passes over the
            training images rank by score alone.
        proposals: with the fast detector and a coder without a matmul path (LARS, masked LARS,
            masked OMP), each fold's model is run as a cascade
            (:mod:`dlsr_torch.detection.cascade`): a proposal model fitted on the fold's training
            crops (labelled and random non-grasps, not the mined ones) ranks the grid, and its
            best ``proposals`` candidates (at least ``consensus``) are re-scored with the
            model. 0: off (such a model then runs its solver at every map position). The
            detector-source mining runs the same cascade.
        mine_top: with ``proposals`` (and a cascade coder), the random-source mining runs the
            cascade too: the proposal model ranks each training image's random candidates and
            the model scores only its best ``mine_top`` (at least ``hard_negatives``), of which
            the ``hard_negatives`` best are kept
            (:func:`~dlsr_torch.detection.mining.hard_negative_crops`). 0: the model scores
            every candidate (for LARS, 300 candidates x 361 patches per training image).

    Returns:
        ``{"task": "detection", "detector", "split", "n_folds", "complete", "n_images",
        "n_test_images", "accuracy_mean", "accuracy_std", "folds": [...], "seconds"}``:
        ``n_images`` the dataset's, ``n_test_images`` those detected on in the folds run so
        far (fewer with ``max_test_images`` or an incomplete run).
    """
    from dlsr_torch.evaluation.recognition import _folds, crops_of_dataset, fold_seed

    if detector not in DETECTORS:
        raise ConfigError(f"detector must be one of {', '.join(DETECTORS)}, got {detector!r}")
    if max_test_images is not None and (isinstance(max_test_images, bool) or not isinstance(max_test_images, int) or max_test_images < 1):
        raise ConfigError(f"max_test_images must be a positive integer or None, got {max_test_images!r}")
    for name, val in (("hard_negatives", hard_negatives), ("detector_negatives", detector_negatives),
                      ("detector_positives", detector_positives)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 0:
            raise ConfigError(f"{name} must be an integer >= 0 (per training image; 0: none), got {val!r}")
    if detector_positives and not detector_negatives:
        raise ConfigError("detector_positives needs detector_negatives >= 1: both come from one pass of the fold's detector "
                          "over its training images")
    from dlsr_torch.detection.consensus import check_consensus

    check_consensus(consensus, consensus_temperature)
    check_config_number("size_prior", size_prior, positive=False)  # before any crop is cut, not when the first fold ranks
    if isinstance(proposals, bool) or not isinstance(proposals, int) or proposals < 0:
        raise ConfigError(f"proposals must be an integer >= 0, got {proposals!r}")
    if proposals and consensus > proposals:
        raise ConfigError(f"proposals = {proposals} re-scores fewer candidates than the consensus reads ({consensus}): "
                          "the consensus would mix proposal and model scores")
    if proposals and detector != "fast":
        raise ConfigError("proposals rank the grid for the fast detector; the exact detector scores every candidate itself")
    if isinstance(mine_top, bool) or not isinstance(mine_top, int) or mine_top < 0:
        raise ConfigError(f"mine_top must be an integer >= 0, got {mine_top!r}")
    if mine_top and not (proposals and hard_negatives):
        raise ConfigError(f"mine_top = {mine_top} re-scores the proposals' best random candidates in hard-negative mining: "
                          "it needs proposals >= 1 and hard_negatives >= 1")
    if mine_top and mine_top < hard_negatives:
        raise ConfigError(f"mine_top = {mine_top} scores fewer candidates than the hard_negatives = {hard_negatives} kept")
    detector_kwargs = dict(detector_kwargs or {})
    if detector_kwargs.get("learned_sizes") and not size_prior:
        raise ConfigError("learned_sizes scores the (w, h) pairs of each fold's training grasps, which its size prior holds: "
                          "it needs size_prior > 0")
    t0 = time.perf_counter()
    object_ids = list(getattr(dataset, "object_ids", None) or []) or None
    outer = _folds(split, list(range(len(dataset))), object_ids, n_folds, seed)
    state: dict[str, Any] = {"config": config.to_dict(), "split": split, "n_folds": n_folds, "detector": detector, "seed": seed,
                             "max_test_images": max_test_images, "detector_kwargs": json.loads(json.dumps(detector_kwargs)),
                             "hard_negatives": hard_negatives, "size_prior": size_prior, "folds": {}}
    state["detector_negatives"] = detector_negatives
    state["detector_positives"] = detector_positives
    state["consensus"], state["consensus_temperature"] = consensus, float(consensus_temperature)
    state["proposals"], state["mine_top"] = proposals, mine_top
    state["data"] = data_fingerprint(dataset)
    keys = ("config", "split", "n_folds", "detector", "seed", "max_test_images", "detector_kwargs", "hard_negatives", "size_prior",
            "detector_negatives", "detector_positives", "consensus", "consensus_temperature", "proposals", "mine_top", "data")
    ckpt = Path(checkpoint) if checkpoint else None
    # checkpoints written before detector mining (or the size prior) existed had none
    state["folds"] = resume_folds(ckpt, state, keys, defaults={"detector_negatives": 0, "size_prior": 0.0, "detector_positives": 0,
                                                                 "consensus": 0, "consensus_temperature": 1.0, "proposals": 0,
                                                                 "mine_top": 0})
    data = None
    bar = fold_bar(progress, n_folds, len(state["folds"]), f"{config.learner}-{config.coder} {split}-wise detection CV")
    for k, train_img, test_img in pending_folds(outer, state["folds"], stop_after):
        if data is None:  # crops only when some fold is left to compute
            data = crops_of_dataset(dataset, size=config.crop_size, progress=progress, random_negatives=config.random_negatives,
                                    seed=seed, rotated_negatives=config.rotated_negatives)
        # a fold's seconds are its training, mining and detection: the crops of the whole set
        # (once per invocation) would load the first fold each resumed run computes
        tf = time.perf_counter()
        # training on 8 images or more compiles the batched coders and the learners built on
        # them (LARS, OMP; ODL-0, ODL-1), unless DLSR_COMPILE=0, as the detectors compile
        with _compile.compiling(_compile.default_compile(data.crops.device, len(train_img))):
            model, kwargs, mined = fit_detection_model(
                dataset, config, data.subset(train_img), train_img.tolist(), seed=fold_seed(seed, k),
                detector_kwargs=detector_kwargs, hard_negatives=hard_negatives, detector_negatives=detector_negatives,
                detector_positives=detector_positives, size_prior=size_prior, proposals=proposals, mine_top=mine_top,
            )
        test_list = test_img.tolist()[:max_test_images] if max_test_images is not None else test_img.tolist()
        left_out = [dataset.image_ids[i] for i in test_img.tolist()[len(test_list):]]  # max_test_images: named, not lost
        if consensus:
            kwargs.update(consensus=consensus, consensus_temperature=consensus_temperature)
        res = evaluate_detection(model, dataset, detector, indices=test_list, progress=False, **kwargs)
        state["folds"][str(k)] = {
            "fold": k, "accuracy": res["accuracy"], "n_train_images": int(len(train_img)), "n_test_images": res["n_images"],
            "seconds_per_image": res["seconds_per_image"], "seconds": time.perf_counter() - tf,
            **({"test_images_left_out": left_out} if left_out else {}),
            **({"mined": mined} if mined else {}),
            **({"accuracy_score_top1": res["accuracy_score_top1"]} if "accuracy_score_top1" in res else {}),
            "per_image": [{kk: p[kk] for kk in ("image_id", "success", "score", "top1", "success_score_top1", "seconds") if kk in p}
                          for p in res["per_image"]],
        }
        if ckpt is not None:
            write_checkpoint(ckpt, state)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(acc=f"{res['accuracy']:.3f}")
    if bar is not None:
        bar.close()
    folds = [state["folds"][str(k)] for k in range(n_folds) if str(k) in state["folds"]]
    accs = [f["accuracy"] for f in folds]
    return {
        "task": "detection",
        "detector": detector,
        "learner": config.learner,
        "coder": config.coder,
        "split": split,
        "n_folds": n_folds,
        "complete": len(folds) == n_folds,
        "n_images": len(dataset),
        "n_test_images": sum(int(f["n_test_images"]) for f in folds),
        "accuracy_mean": statistics.fmean(accs) if accs else float("nan"),
        "accuracy_std": statistics.pstdev(accs) if len(accs) > 1 else 0.0,
        "folds": folds,
        "seconds": time.perf_counter() - t0,
    }
