r"""Recognition accuracy and nested cross-validation (Table 1 of Trottier et al., WACV 2017).

Nested K x K' cross-validation over images (image-wise) or objects (object-wise):

* the outer folds split the images; the dictionary (with standardization and ZCA) is learned on
  the outer training part only;
* the hyper-parameters — the SVM's C and the coder's own (lambda for LARS, gamma for OMP, tau for
  ST) — are chosen by the mean accuracy over K' inner folds of the outer training part, the
  inner folds being made the same way (image- or object-wise) inside it; optionally (beyond the
  paper) also the ZCA regularizer and the training crops' symmetry copies, each of their
  settings with its own dictionary (:class:`CVGrid`). An inner fold's accuracy is measured on
  its labelled crops only, never on symmetry copies, as the outer test part is;
* the model with the chosen hyper-parameters is refitted on the whole outer training part and
  scored on the outer test part.

Recognition accuracy is the fraction of labelled rectangles (positive and negative) of the test
images whose SVM decision has the right sign.

A run can be interrupted: each finished outer fold is written to a checkpoint JSON, and a run
started again with the same checkpoint skips the folds already done. Folds are seeded
independently (from ``seed`` and the fold index), so a resumed run ends with exactly the result
of an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch

from dlsr_torch import _compile
from dlsr_torch.evaluation._checkpoint import data_fingerprint, fold_bar, pending_folds, resume_folds, write_checkpoint
from dlsr_torch.crops.symmetry import check_augment
from dlsr_torch.errors import ConfigError
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig, labelled_crops

__all__ = ["CVGrid", "default_grid", "recognition_accuracy", "nested_cross_validation", "LabelledCrops", "crops_of_dataset", "fold_seed"]


@dataclass
class LabelledCrops:
    """All labelled rectangle crops of a dataset, computed once and reused by every fold."""

    crops: torch.Tensor  # (N, C, S, S)
    mask: torch.Tensor  # (N, S, S) bool
    labels: torch.Tensor  # (N,) bool
    image_index: torch.Tensor  # (N,) long, index of the image in the dataset
    n_images: int
    theta: torch.Tensor | None = None  # (N,) float64, the rectangles' angles (for symmetry copies)
    original: torch.Tensor | None = None  # (N,) bool, False for symmetry copies; None: all are labelled crops

    def is_original(self) -> torch.Tensor:
        """``(N,)`` bool: True for the labelled crops, False for their symmetry copies."""
        if self.original is None:
            return torch.ones(self.labels.shape[0], dtype=torch.bool, device=self.labels.device)
        return self.original

    def subset(self, images: Sequence[int] | torch.Tensor) -> "LabelledCrops":
        images = torch.as_tensor(images, dtype=torch.long)
        keep = torch.isin(self.image_index, images)
        theta = None if self.theta is None else self.theta[keep]
        original = None if self.original is None else self.original[keep]
        return LabelledCrops(self.crops[keep], self.mask[keep], self.labels[keep], self.image_index[keep], len(images), theta,
                             original)

    def augmented(self, augment: Sequence[str]) -> "LabelledCrops":
        """These crops and their symmetry copies (:func:`dlsr_torch.crops.symmetry_copies`), for
        a training set; each copy keeps its crop's label and image, and is marked as a copy
        (:meth:`is_original`). ``[]``: ``self``."""
        from dlsr_torch.crops import symmetry_copies

        if not augment:
            return self
        crops, mask, src = symmetry_copies(self.crops, self.mask, self.theta, augment)
        theta = None if self.theta is None else self.theta[src]
        # copy-major: the first N rows are the crops themselves
        original = self.is_original()[src] & (torch.arange(src.shape[0], device=src.device) < self.labels.shape[0])
        return LabelledCrops(crops, mask, self.labels[src], self.image_index[src], self.n_images, theta, original)


def crops_of_dataset(dataset, *, size: int = 24, progress: bool = False, random_negatives: int = 0, seed: int = 0,
                     rotated_negatives: int = 0) -> LabelledCrops:
    """Crop every positive and negative rectangle of every image of ``dataset`` (plus
    ``random_negatives`` random non-grasps per image, see
    :func:`dlsr_torch.pipeline.random_negative_rectangles`, and ``rotated_negatives`` turned
    copies of each positive, see :func:`dlsr_torch.pipeline.rotated_negative_rectangles`)."""
    prog = None
    if progress:
        from tqdm.auto import tqdm

        prog = lambda it: tqdm(it, total=len(dataset), desc="crops", unit="img", leave=False)  # noqa: E731
    samples = (dataset[i] for i in range(len(dataset)))
    crops, mask, labels, index, theta = labelled_crops(samples, size=size, progress=prog, random_negatives=random_negatives, seed=seed,
                                                        rotated_negatives=rotated_negatives, return_angles=True)
    return LabelledCrops(crops, mask, labels, index, len(dataset), theta)


@dataclass
class CVGrid:
    """Hyper-parameter values searched on the inner folds.

    ``C`` and the coder's parameter are searched on one dictionary per outer fold. ``zca_eps``
    and ``augment`` change what the dictionary is learned from, so each of their settings
    (every pair, when both are given) learns its own standardization, ZCA and dictionary on
    the outer training part, and is searched with every ``C`` and coder setting; empty (the
    default) keeps the config's value and learns one dictionary per outer fold, as the paper.
    """

    # 1e-4 added after the first Cornell runs chose the old lower edge (1e-3) in most folds
    C: Sequence[float] = (0.0001, 0.001, 0.01, 0.1, 1.0)
    alpha: Sequence[float] = (0.25, 0.5, 1.0)  # LARS lambda, on ZCA-whitened patches
    n_nonzero_coefs: Sequence[int] = (1, 3, 5)  # OMP gamma
    tau: Sequence[float] = (0.0, 0.5, 1.0)  # ST threshold
    zca_eps: Sequence[float] = ()  # ZCA regularizer (PipelineConfig.zca_eps)
    augment: Sequence[Sequence[str]] = ()  # symmetry copies of the training crops, e.g. ([], ["turn", "mirror"])

    def __post_init__(self) -> None:
        for name in ("C", "alpha", "n_nonzero_coefs", "tau", "zca_eps", "augment"):
            if isinstance(getattr(self, name), (str, bytes)):
                raise ConfigError(f"CVGrid.{name} must be a sequence of values, got the string {getattr(self, name)!r}")
        for name in ("C", "alpha", "zca_eps"):
            bad = [v for v in getattr(self, name) if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0]
            if bad:
                raise ConfigError(f"CVGrid.{name} values must be finite numbers > 0, got {bad}")
        if not self.C:
            raise ConfigError("CVGrid.C needs at least one value")
        self.zca_eps = tuple(float(e) for e in self.zca_eps)
        self.augment = tuple(tuple(check_augment(a)) for a in self.augment)
        for name in ("zca_eps", "augment"):
            values = getattr(self, name)
            if len(set(values)) != len(values):
                raise ConfigError(f"CVGrid.{name} lists a value twice: {list(values)}")

    def learning_values(self) -> list[dict[str, Any]]:
        """The settings that each learn a dictionary per outer fold: ``[{}]`` when neither
        ``zca_eps`` nor ``augment`` is searched, else every combination of the searched ones."""
        eps = [{"zca_eps": e} for e in self.zca_eps] or [{}]
        aug = [{"augment": list(a)} for a in self.augment] or [{}]
        return [{**e, **a} for a in aug for e in eps]

    def coder_values(self, config: PipelineConfig) -> list[dict[str, Any]]:
        """The coder hyper-parameter settings to try for ``config``'s (resolved) coder.

        A natural coder keeps the learner's own hyper-parameter (changing it would change the
        dictionary), so only C is searched for it.
        """
        if config.coder == "n":
            return [{}]
        name = config.coder_spec().name
        if name in ("lars", "mlars"):
            return [{"alpha": a} for a in self.alpha]
        if name in ("omp", "momp"):
            return [{"n_nonzero_coefs": g} for g in self.n_nonzero_coefs]
        if name == "st":
            return [{"tau": t} for t in self.tau]
        return [{}]

    def to_dict(self) -> dict[str, list]:
        d = {"C": list(self.C), "alpha": list(self.alpha), "n_nonzero_coefs": list(self.n_nonzero_coefs), "tau": list(self.tau)}
        # only when searched, so the checkpoints of runs without them still resume
        if self.zca_eps:
            d["zca_eps"] = list(self.zca_eps)
        if self.augment:
            d["augment"] = [list(a) for a in self.augment]
        return d


def default_grid() -> CVGrid:
    return CVGrid()


def _learning_key(config: PipelineConfig) -> str:
    """Everything that determines the fitted standardization, ZCA and dictionary of a fold."""
    d = config.to_dict()
    for coder_only in ("coder", "tau", "C", "chunk_size"):
        d.pop(coder_only)
    if d["learner"] != "odl1":
        d.pop("alpha")
    if d["learner"] != "odl0":
        d.pop("n_nonzero_coefs")
    return json.dumps(d, sort_keys=True)


def recognition_accuracy(model: GraspRecognizer, data: LabelledCrops) -> float:
    """Fraction of rectangles whose predicted label equals the true one."""
    pred = model.predict(data.crops, data.mask)
    return float((pred == data.labels).double().mean())


def fold_seed(seed: int, fold: int) -> int:
    """The seed of outer fold ``fold`` of a cross-validation seeded with ``seed``: folds are
    seeded independently, so a resumed run ends with the result of an uninterrupted one, and a
    benchmark that trains one fold alone trains the same model."""
    return seed * 1000 + fold


def _folds(split: str, image_ids: Sequence[int], object_ids: Sequence[Any] | None, n_folds: int, seed: int):
    from dlsr_torch.data.splits import image_wise_folds, object_wise_folds

    if split == "image":
        folds = image_wise_folds(len(image_ids), n_folds=n_folds, seed=seed)
    elif split == "object":
        if object_ids is None:
            raise ConfigError("object-wise splits need object ids (a mapping file such as cgd_objects.txt)")
        folds = object_wise_folds(list(object_ids), n_folds=n_folds, seed=seed)
    else:
        raise ConfigError(f"split must be 'image' or 'object', got {split!r}")
    # map positions in image_ids back to dataset image indices
    ids = torch.as_tensor(list(image_ids), dtype=torch.long)
    return [(ids[torch.as_tensor(tr, dtype=torch.long)], ids[torch.as_tensor(te, dtype=torch.long)]) for tr, te in folds]


def _inner_select(
    model: GraspRecognizer,
    train: LabelledCrops,
    coder_settings: list[dict[str, Any]],
    grid: CVGrid,
    split: str,
    object_of_image: dict[int, Any] | None,
    n_inner: int,
    seed: int,
) -> tuple[dict[str, Any], float, list[dict[str, Any]], torch.Tensor]:
    """Choose (coder setting, C) by mean inner-fold accuracy; the dictionary stays fixed.

    Returns the choice, its inner accuracy, every trial, and the training features ``(N, 8K)``
    of the chosen coder setting (so the final SVM fit does not code the patches again)."""
    from dlsr_torch.coding.natural import Coder
    from dlsr_torch.heads import LinearSVM

    images = sorted(set(train.image_index.tolist()))
    objects = [object_of_image[i] for i in images] if object_of_image is not None else None
    try:
        inner = _folds(split, images, objects, n_inner, seed)
    except ConfigError as exc:  # name the inner folds: the outer ones were fine
        raise ConfigError(f"n_inner_folds={n_inner} does not fit an outer fold's training part "
                          f"({len(images)} images): {exc}") from None
    trials = []
    features_of_setting = []
    labelled = train.is_original()
    base_spec = model.config.coder_spec()
    path = None
    if base_spec.name in ("lars", "mlars") and len(coder_settings) > 1 and all(set(c) == {"alpha"} for c in coder_settings):
        # One LARS homotopy per patch gives the codes at every lambda of the grid.
        model.features.coder = Coder.from_spec(base_spec)
        path = model.features.forward_alphas(train.crops, train.mask, [c["alpha"] for c in coder_settings]).double()
    for i, setting in enumerate(coder_settings):
        if path is not None:
            feats = path[i]
        else:
            spec = type(base_spec)(**{**base_spec.__dict__, **setting})
            model.features.coder = Coder.from_spec(spec)
            feats = model.features(train.crops, train.mask).double()
        features_of_setting.append(feats)
        previous: dict[int, Any] = {}  # inner fold -> SVM of the previous C (warm start)
        for C in sorted(grid.C):
            accs = []
            for j, (tr_img, va_img) in enumerate(inner):
                tr = torch.isin(train.image_index, tr_img)
                va = torch.isin(train.image_index, va_img) & labelled  # scored as the test part is: no copies
                if train.labels[tr].all() or not train.labels[tr].any():
                    continue  # an inner fold with one class only cannot train an SVM
                svm = LinearSVM(C=C).fit(feats[tr], train.labels[tr], warm_start=previous.get(j))
                previous[j] = svm
                pred = svm.decision_function(feats[va]) > 0
                accs.append(float((pred == train.labels[va]).double().mean()))
            if accs:
                trials.append({**setting, "C": C, "inner_accuracy": statistics.fmean(accs)})
    if not trials:
        raise ValueError("no inner fold had both positive and negative rectangles; use fewer folds or more images")
    best = max(trials, key=lambda t: t["inner_accuracy"])  # first of equals: grids run small to large
    chosen = {k: v for k, v in best.items() if k != "inner_accuracy"}
    setting = coder_settings.index({k: v for k, v in chosen.items() if k != "C"})
    return chosen, best["inner_accuracy"], trials, features_of_setting[setting]


def _fit_fold_features(model: GraspRecognizer, train: LabelledCrops, key: tuple, cache: dict | None) -> tuple[float, bool]:
    """Fit ``model``'s standardization, ZCA and dictionary on ``train`` or take them from
    ``cache[key]``; returns (seconds of the fit, whether it was reused)."""
    if cache is not None and key in cache:
        model.features.load_state_dict(cache[key]["state"])
        return cache[key]["seconds"], True
    t = time.perf_counter()
    model.features.fit(train.crops, train.mask)
    seconds = time.perf_counter() - t
    if cache is not None:
        cache[key] = {"state": {name: v.clone() for name, v in model.features.state_dict().items()}, "seconds": seconds}
    return seconds, False


def nested_cross_validation(
    dataset,
    config: PipelineConfig,
    *,
    split: str = "image",
    n_folds: int = 5,
    n_inner_folds: int = 5,
    grid: CVGrid | None = None,
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    progress: bool = True,
    crops: LabelledCrops | None = None,
    stop_after: int | None = None,
    dictionary_cache: dict | None = None,
    compile: bool | None = None,
) -> dict[str, Any]:
    """Nested cross-validated recognition accuracy of ``config`` on ``dataset``.

    Args:
        dataset: a :class:`~dlsr_torch.data.CornellDataset` (or anything with ``len``,
            ``__getitem__`` giving samples, and ``object_ids`` for object-wise splits).
        config: the pipeline; its ``C`` and coder hyper-parameter (and, where ``grid`` lists
            them, its ``zca_eps`` and ``augment``) are searched over ``grid``.
        split: ``"image"`` or ``"object"``.
        n_folds, n_inner_folds: K and K' (5 and 5 in the paper).
        grid: the values searched on the inner folds (:func:`default_grid`).
        seed: seeds the folds and every fold's dictionary learning.
        checkpoint: JSON file where each finished outer fold is recorded; a run started again
            with it resumes after the last finished fold.
        progress: show progress bars.
        crops: precomputed :func:`crops_of_dataset` (reused across configs).
        stop_after: stop after this many newly computed folds (to test resuming).
        dictionary_cache: a dict shared between calls: the fitted standardization, ZCA and
            dictionary of each (learner settings, fold) are kept there and reused by every
            coder of the same learner (Table 1 learns each learner's dictionaries once).
        compile: run the folds in :func:`dlsr_torch._compile.compiling`, so that the batched
            coders and the learners built on them (LARS, masked LARS, OMP; ODL-0, ODL-1) run
            their ``torch.compile`` kernels: the same codes, faster after a one-off build of
            seconds. None (default): on for CPU crops of 8 images or more unless
            ``DLSR_COMPILE=0`` (:func:`dlsr_torch._compile.default_compile`).

    Returns:
        ``{"accuracy_mean", "accuracy_std", "folds": [...], "seconds", ...}``.
    """
    grid = grid or default_grid()
    extra = {k: getattr(config, k) for k in ("random_negatives", "rotated_negatives") if getattr(config, k)}
    if extra:
        # they were silently dropped: the crops are the labelled rectangles, as in Table 1
        raise ConfigError(
            f"recognition cross-validation trains and scores on the labelled rectangles (Table 1 of the paper); the config's "
            f"{', '.join(f'{k}={v}' for k, v in extra.items())} would not be used: set them to 0 here (they are for detection "
            "models: `dlsr-grasp train`, `dlsr-grasp cv --task detection`)"
        )
    if isinstance(n_inner_folds, bool) or not isinstance(n_inner_folds, int) or n_inner_folds < 2:
        raise ConfigError(f"n_inner_folds must be an integer >= 2 (the inner folds that choose C and the coder's parameter), "
                          f"got {n_inner_folds!r}")
    t0 = time.perf_counter()
    data = crops if crops is not None else crops_of_dataset(dataset, size=config.crop_size, progress=progress)
    object_ids = list(getattr(dataset, "object_ids", None) or []) or None
    object_of_image = dict(enumerate(object_ids)) if object_ids is not None else None
    outer = _folds(split, list(range(len(dataset))), object_ids, n_folds, seed)
    state: dict[str, Any] = {"config": config.to_dict(), "split": split, "n_folds": n_folds, "n_inner_folds": n_inner_folds,
                             "grid": grid.to_dict(), "seed": seed, "data": data_fingerprint(dataset), "folds": {}}
    ckpt = Path(checkpoint) if checkpoint else None
    state["folds"] = resume_folds(ckpt, state, ("config", "split", "n_folds", "n_inner_folds", "grid", "seed", "data"))
    coder_settings = grid.coder_values(config)
    bar = fold_bar(progress, n_folds, len(state["folds"]), f"{config.learner}-{config.coder} {split}-wise CV")
    device = data.crops.device
    compiled = _compile.default_compile(device, len(dataset)) if compile is None else _compile.resolve(compile, device)
    with _compile.compiling(compiled):
        for k, train_img, test_img in pending_folds(outer, state["folds"], stop_after):
            tf = time.perf_counter()
            outer_train, test = data.subset(train_img), data.subset(test_img)
            best, trials, dict_seconds, reused = None, [], 0.0, True
            for learning in grid.learning_values():
                fold_cfg = config.replace(seed=fold_seed(seed, k), **learning)
                # symmetry copies (augment) of the training part only; the test crops stay as labelled
                train = outer_train.augmented(fold_cfg.augment)
                model = GraspRecognizer(fold_cfg)
                seconds, was_reused = _fit_fold_features(model, train, (_learning_key(fold_cfg), split, n_folds, k), dictionary_cache)
                dict_seconds, reused = dict_seconds + seconds, reused and was_reused
                chosen, inner_acc, setting_trials, train_features = _inner_select(
                    model, train, coder_settings, grid, split, object_of_image, n_inner_folds, seed + k
                )
                trials += [{**learning, **t} for t in setting_trials]
                if best is None or inner_acc > best[1]:  # first of equals, in grid order
                    best = ({**learning, **chosen}, inner_acc, model, train, train_features, fold_cfg)
            chosen, inner_acc, model, train, train_features, fold_cfg = best
            final_cfg = fold_cfg.replace(**chosen)
            model.config = final_cfg
            from dlsr_torch.coding.natural import Coder

            model.features.config = final_cfg
            model.features.coder = Coder.from_spec(final_cfg.coder_spec())
            model.fit_head(train_features, train.labels, C=final_cfg.C)
            acc = recognition_accuracy(model, test)
            state["folds"][str(k)] = {
                "fold": k, "accuracy": acc, "chosen": chosen, "inner_accuracy": inner_acc, "n_train_images": int(len(train_img)),
                "n_test_images": int(len(test_img)), "n_test_rectangles": int(test.labels.numel()), "seconds": time.perf_counter() - tf,
                "dictionary_seconds": dict_seconds, "dictionary_reused": reused,
                "trials": trials,
            }
            if ckpt is not None:
                write_checkpoint(ckpt, state)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(acc=f"{acc:.3f}")
    if bar is not None:
        bar.close()
    folds = [state["folds"][str(k)] for k in range(n_folds) if str(k) in state["folds"]]
    accs = [f["accuracy"] for f in folds]
    return {
        "task": "recognition",
        "learner": config.learner,
        "coder": config.coder,
        "config": config.to_dict(),
        "split": split,
        "n_folds": n_folds,
        "n_inner_folds": n_inner_folds,
        "grid": grid.to_dict(),
        "complete": len(folds) == n_folds,
        "n_images": len(dataset),
        "n_rectangles": int(data.labels.numel()),
        "accuracy_mean": statistics.fmean(accs) if accs else float("nan"),
        "accuracy_std": statistics.pstdev(accs) if len(accs) > 1 else 0.0,
        "folds": folds,
        "seconds": time.perf_counter() - t0,
        "seconds_folds": sum(f["seconds"] for f in folds),
        "compile": compiled,
    }
