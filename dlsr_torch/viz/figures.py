r"""Regenerate the README's pictures: ``python -m dlsr_torch.viz.figures --data ../shared/cornell --out docs/images``.

What it does (every setting is written to ``<out>/figures.json`` beside the pictures):

1. **Model.** NKM-N, d = 300 (the paper's d), with 20 random non-grasp negatives per image (a
   detection model, as ``dlsr-grasp demo`` trains), fitted on the training images of outer fold 0
   of the image-wise 5-fold split (:func:`dlsr_torch.evaluation.holdout.fit_on_holdout`).
2. ``atoms.png`` — Fig. 6: its 300 atoms per modality (gray, RGB, depth, normals), 6x6 tiles,
   each contrast-normalized (:func:`dlsr_torch.viz.atoms.plot_atoms`).
3. ``detections.png`` — the exact and the fast detector side by side on held-out images of fold
   0, top-3 grasps over the labelled ones, framed green (top-1 correct under the rectangle
   metric) or red (miss); hits first, then failures. Candidates are ranked as the CLI ranks them
   (:func:`dlsr_torch.evaluation.detection.detection_ranking`: SVM score + the training grasps'
   size prior, then the consensus top-1 among the best 300). The candidate grid is coarser than the
   paper's (:data:`FIGURE_GRID`: centres every 20 px, sides 30 and 60 px, angles every 45
   degrees) so the exact detector takes seconds, not minutes, per image on 2 cores.
4. ``fig5.png`` — Fig. 5: recognition accuracy against d. Drawn from a measured sweep when one is
   given (``--fig5 results/fig5/fig5_image.json``, written by ``dlsr-grasp fig5``; default: that
   file when it exists); otherwise this command runs a small sweep itself (:data:`QUICK_SWEEP`:
   NKM-N, d in 25 … 300, image-wise nested 2x2 CV with C = 0.01, at most 50,000 training
   patches; its checkpoints under ``<work>/fig5/quick``) and the picture says so. The paper's best cell (NKM-LARS, d = 300, 96.86 %
   on 885 images) is marked for reference.

Without ``--data`` it uses ``$DLSR_CORNELL`` or ``../shared/cornell`` when present, else 33
synthetic scenes written to the work folder (the demo's default). ``--small`` shrinks everything
to a seconds-long run (the tests use it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["FIGURE_MODEL", "FIGURE_GRID", "QUICK_SWEEP", "SMALL", "fig5_points", "make_figures", "main"]

#: the model behind atoms.png and detections.png (half the configs' 200k-patch budget: a shorter fit)
FIGURE_MODEL = dict(learner="nkm", coder="n", n_components=300, C=0.01, random_negatives=20, max_train_patches=100_000)
#: the detection grid of detections.png: a coarse subset of the paper's (stride 10, sides 10..90
#: every 10, angles every 15 degrees; about 240x fewer candidates) so that the exact detector
#: runs in seconds per image on 2 cores; a top-1 is still at most 22.5 degrees off a labelled angle
FIGURE_GRID = dict(stride=20, sizes=(30, 60), angles_deg=(0, 45, 90, 135))
#: the sweep fig5.png falls back to when no measured sweep is given
QUICK_SWEEP = dict(sizes=(25, 50, 100, 200, 300), n_folds=2, n_inner_folds=2, C=(0.01,), max_train_patches=50_000)
#: --small: everything shrunk to seconds (synthetic 240x320 scenes unless --data is given)
SMALL = dict(
    # the geometry of configs/recognition/tiny.yaml (12x12 crops, 4x4 patches): 20x less work per
    # candidate than 24x24 / 6x6, which the exact detector spends mostly in the per-patch ZCA
    model=dict(learner="nkm", coder="n", n_components=16, C=0.01, random_negatives=4, max_train_patches=10_000, crop_size=12,
               patch_size=4, learner_kwargs={"max_iter": 10}),
    grid=dict(stride=20, sizes=(20, 40), angles_deg=(0, 90)),
    sweep=dict(sizes=(8, 16), n_folds=2, n_inner_folds=2, C=(0.01,), max_train_patches=5_000),
    n_scenes=8, scene_size=(240, 320), detect_images=2, max_train_images=4, max_test_images=2,
)
DEFAULT_FIG5 = Path("results/fig5/fig5_image.json")  # relative to the working directory, the project root


def _fit_width(picture: np.ndarray, width: int) -> np.ndarray:
    import cv2

    if picture.shape[1] <= width:
        return picture
    height = round(picture.shape[0] * width / picture.shape[1])
    return cv2.resize(picture, (width, height), interpolation=cv2.INTER_AREA)


def _dataset(data: str | None, work: Path, small: bool, seed: int):
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset
    from dlsr_torch.viz.notebook import find_cornell

    root = Path(data) if data else (None if small else find_cornell())
    if root is not None:
        return CornellDataset(root), f"Cornell ({root})"
    n, (h, w) = (SMALL["n_scenes"], SMALL["scene_size"]) if small else (33, (480, 640))
    root = write_synthetic_dataset(work / "synthetic", n_images=n, seed=seed, height=h, width=w)
    return CornellDataset(root), f"synthetic ({n} scenes, {w}x{h}, seed {seed})"


def _save(fig, path: Path, dpi: int = 110) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def fig5_points(
    dataset,
    fig5: str | Path | None = None,
    *,
    work: str | Path = "runs/figures",
    small: bool = False,
    seed: int = 0,
    progress: bool = True,
    learner_kwargs: dict | None = None,
) -> tuple[dict[str, Any], str]:
    """The sweep fig5.png draws, and where it comes from.

    A measured ``fig5_<split>.json`` when ``fig5`` names one (or, not ``small``,
    :data:`DEFAULT_FIG5` exists); otherwise :data:`QUICK_SWEEP` (``SMALL["sweep"]`` when ``small``)
    run by :func:`~dlsr_torch.evaluation.tables.run_dictionary_size_sweep` on ``dataset``, its
    checkpoints under ``work/fig5``.

    Returns:
        ``(sweep, source)``: the sweep result (``points`` with ``n_components``,
        ``accuracy_mean``, ``accuracy_std``) and ``"measured: <file>"`` or a description of the
        quick sweep.
    """
    from dlsr_torch.errors import DataFormatError
    from dlsr_torch.evaluation.recognition import CVGrid
    from dlsr_torch.evaluation.tables import run_dictionary_size_sweep
    from dlsr_torch.pipeline import PipelineConfig

    path = Path(fig5) if fig5 is not None else (DEFAULT_FIG5 if DEFAULT_FIG5.is_file() and not small else None)
    if path is not None:
        if not path.is_file():
            raise DataFormatError("Fig. 5 results not found (write them with dlsr-grasp fig5 --out results/fig5)", path)
        try:
            sweep = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DataFormatError(f"not valid JSON: {exc}", path) from None
        if not isinstance(sweep, dict) or not sweep.get("points"):
            raise DataFormatError("no 'points' in it; expected the fig5_<split>.json of dlsr-grasp fig5", path)
        return sweep, f"measured: {path}"
    q = SMALL["sweep"] if small else QUICK_SWEEP
    geometry = {k: SMALL["model"][k] for k in ("crop_size", "patch_size")} if small else {}
    config = PipelineConfig(learner="nkm", coder="n", max_train_patches=q["max_train_patches"], seed=seed,
                            learner_kwargs=dict(learner_kwargs or {}), **geometry)
    # one checkpoint folder per setting: a sweep resumes only its own folds
    sweep = run_dictionary_size_sweep(dataset, config, q["sizes"], Path(work) / "fig5" / ("small" if small else "quick"),
                                      n_folds=q["n_folds"], n_inner_folds=q["n_inner_folds"],
                                      grid=CVGrid(C=q["C"]), seed=seed, progress=progress)
    source = (f"quick sweep run by this command: nested {q['n_folds']}x{q['n_inner_folds']} CV, C in {list(q['C'])}, "
              f"<= {q['max_train_patches']} training patches")
    return sweep, source


def make_figures(
    out: str | Path,
    *,
    data: str | None = None,
    fig5: str | Path | None = None,
    work: str | Path = "runs/figures",
    small: bool = False,
    detect_images: int | None = None,
    seed: int = 0,
    progress: bool = True,
    log=print,
) -> dict[str, Any]:
    """Write ``atoms.png``, ``detections.png``, ``fig5.png`` and ``figures.json`` into ``out``
    (see the module docstring); returns what ``figures.json`` holds."""
    import torch

    from dlsr_torch.evaluation.detection import detection_ranking, evaluate_detection
    from dlsr_torch.evaluation.holdout import fit_on_holdout
    from dlsr_torch.evaluation.paper import PAPER_TABLE1_BEST
    from dlsr_torch.io import save_model, strict_json
    from dlsr_torch.pipeline import PipelineConfig
    from dlsr_torch.viz._mpl import require_matplotlib
    from dlsr_torch.viz.atoms import plot_atoms
    from dlsr_torch.viz.curves import plot_dictionary_size_sweep
    from dlsr_torch.viz.detections import detector_comparison, split_hits_and_failures
    from dlsr_torch.viz.draw import save_png

    require_matplotlib()  # fail before a minute of training, not after
    t0 = time.perf_counter()
    out, work = Path(out), Path(work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    ds, source = _dataset(data, work, small, seed)
    log(f"data: {source}, {len(ds)} images")

    model_kw = SMALL["model"] if small else FIGURE_MODEL
    config = PipelineConfig(**model_kw, seed=seed)
    held = fit_on_holdout(ds, config, fold=0, seed=seed, max_train_images=SMALL["max_train_images"] if small else None,
                          max_test_images=SMALL["max_test_images"] if small else None)
    save_model(held.model, work / "model")
    log(f"model: NKM-N d = {config.n_components} on {len(held.train)} training images ({held.n_rectangles} rectangles); "
        f"recognition on the labelled rectangles of {len(held.scored)} held-out images: {100 * held.test_accuracy:.1f} % "
        f"[{time.perf_counter() - t0:.0f} s]")

    k = config.n_components
    kind = source.split(" (")[0]
    fig = plot_atoms(held.model.features.dictionary, patch_size=config.patch_size, n_channels=config.n_channels,
                     title=f"the {k} atoms of NKM (d = {k}), learned on {len(held.train)} {kind} training images")
    atoms_path = _save(fig, out / "atoms.png")
    log(f"wrote {atoms_path}")

    grid = SMALL["grid"] if small else FIGURE_GRID
    n_det = detect_images if detect_images is not None else (SMALL["detect_images"] if small else 4)
    test = held.test[:n_det]
    # ranked as the CLI's detection verbs rank: SVM score + the training grasps' (w, h) prior, then the consensus top-1
    ranking = detection_ranking(ds, held.train, sizes=grid["sizes"])
    results = {}
    for det in ("exact", "fast"):
        results[det] = evaluate_detection(held.model, ds, det, indices=test, progress=progress, keep_detections=True, top_k=3,
                                          **grid, **ranking)
        log(f"{det} detector: top-1 correct on {sum(p['success'] for p in results[det]['per_image'])} of {len(test)} held-out images, "
            f"{results[det]['seconds_per_image']:.1f} s per image")
    hits, fails = split_hits_and_failures(results)
    picture = _fit_width(detector_comparison(ds, results, hits + fails, top_k=3, height=200), 900)  # 200 px rows keep the PNG small
    det_path = save_png(out / "detections.png", picture)
    log(f"wrote {det_path} ({len(hits)} images where both detectors hit, {len(fails)} where one misses)")

    sweep, fig5_source = fig5_points(ds, fig5, work=work, small=small, seed=seed, progress=progress,
                                     learner_kwargs=model_kw.get("learner_kwargs", {}))
    measured = fig5_source.startswith("measured")
    paper = PAPER_TABLE1_BEST
    fig = plot_dictionary_size_sweep(
        sweep, reference=(300, 100 * paper.accuracy, "paper: NKM-LARS, d = 300, 885 images"),
        title="Fig. 5: accuracy against d" + ("" if measured else " (quick sweep)"))
    fig5_png = _save(fig, out / "fig5.png")
    log(f"wrote {fig5_png} ({fig5_source})")

    info = {
        "data": source, "n_images": len(ds), "seed": seed, "small": small,
        "model": {**config.to_dict(), "train_images": [ds.image_ids[i] for i in held.train], "n_rectangles": held.n_rectangles,
                  "test_recognition_accuracy": held.test_accuracy},
        "detections": {"grid": {k_: list(v) if isinstance(v, (tuple, range)) else v for k_, v in grid.items()},
                       "images": [ds.image_ids[i] for i in test], "top_k": 3,
                       "ranking": {"size_prior": ranking["size_prior"].weight, "consensus": ranking["consensus"]},
                       **{d: {"accuracy": r["accuracy"], "accuracy_score_top1": r["accuracy_score_top1"],
                              "seconds_per_image": r["seconds_per_image"]} for d, r in results.items()}},
        "fig5": {"source": fig5_source, "points": sweep["points"]},
        "pictures": [p.name for p in (atoms_path, det_path, fig5_png)],
        "torch": torch.__version__, "seconds": round(time.perf_counter() - t0, 1),
    }
    (out / "figures.json").write_text(strict_json(info, indent=1) + "\n")
    log(f"done in {info['seconds']:.0f} s")
    return info


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dlsr_torch.viz.figures", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="Cornell-layout root (default: $DLSR_CORNELL or ../shared/cornell, else synthetic scenes)")
    parser.add_argument("--out", default="docs/images", help="where the PNGs and figures.json go (default: docs/images)")
    parser.add_argument("--fig5", help=f"a measured fig5_<split>.json (default: {DEFAULT_FIG5} when it exists, else a quick sweep)")
    parser.add_argument("--work", default="runs/figures", help="model, synthetic data and sweep checkpoints (default: runs/figures)")
    parser.add_argument("--detect-images", type=int, help="held-out images to detect on (default 4)")
    parser.add_argument("--small", action="store_true", help="a seconds-long run on tiny settings (for tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from dlsr_torch.errors import DLSRError

    try:
        make_figures(args.out, data=args.data, fig5=args.fig5, work=args.work, small=args.small, detect_images=args.detect_images,
                     seed=args.seed, progress=not args.no_progress)
    except (DLSRError, FileNotFoundError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
