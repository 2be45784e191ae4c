"""Benchmark: how much the detection top-1 depends on the size prior's weight (``--size-prior W``).

Both detectors rank a candidate by its SVM score plus ``W`` times the log-ratio of the training
grasps' ``(w, h)`` prior (:class:`dlsr_torch.detection.prior.SizePrior`; ``W = 1`` by default,
0 the paper's ranking), then take the consensus top-1 over the best 300. The weight takes no
part in the model or in the fast detector's maps, so per fold of the Table 2 protocol
(``bench_table2.py``: the combination's config with 20 random and 20 mined non-grasps per
training image, the paper's grid) one model is trained exactly as ``detection_cross_validation``
trains it (same seeds), each test image's candidates are scored once by the fast detector, and
every weight re-ranks the same scores. A self-check: with ``W = 1`` the ranking must give the
top-1 of ``FastDetector.detect`` with the fold's prior on the fold's first test image.

The default weight was fixed before this sweep existed; the table says how far it is from the
best weight on these test images, which is not a weight to pick (it would be picked on them).

    python tests/benchmarks/bench_size_prior.py --split image --threads 2
    python tests/benchmarks/bench_size_prior.py --quick    # smoke run (K=32, coarse grid, 2 folds), prints only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch import _compile  # noqa: E402
from dlsr_torch.channels import rgbd_to_channels  # noqa: E402
from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.candidates import image_candidates  # noqa: E402
from dlsr_torch.detection.consensus import rank_with_consensus  # noqa: E402
from dlsr_torch.detection.exact import rank_candidates  # noqa: E402
from dlsr_torch.detection.fast import FastDetector  # noqa: E402
from dlsr_torch.evaluation.detection import detection_success, fit_detection_model  # noqa: E402
from dlsr_torch.evaluation.recognition import _folds, crops_of_dataset, fold_seed  # noqa: E402
from dlsr_torch.evaluation.tables import combination_label  # noqa: E402
from dlsr_torch.geometry import centre_to_corners  # noqa: E402
from dlsr_torch.pipeline import PipelineConfig  # noqa: E402
from tests.benchmarks._report import markdown_table, quick_detection_data, section_patch_norm, write_section  # noqa: E402

SECTION = "detection: size prior weight sweep"
CONSENSUS = 300


def _weights(text: str) -> list[float]:
    vals = sorted({float(v) for v in text.split(",") if v.strip()})
    if not vals or any(v < 0 for v in vals) or 1.0 not in vals:
        raise argparse.ArgumentTypeError(f"--weights must be numbers >= 0 including 1 (the default, the reference), got {text!r}")
    return vals


def scored_grid(det: FastDetector, sample) -> tuple[torch.Tensor, torch.Tensor]:
    """Every grid candidate of ``sample`` ``(M, 5)`` and its fast SVM score ``(M,)``, without the
    prior: the first steps of :meth:`FastDetector.detect_arrays`."""
    _, rects, _ = image_candidates(sample.rgb, sample.depth, sample.depth_mask, intrinsics=det.intrinsics, region_kwargs=det.region_kwargs,
                                   stride=det.stride, sizes=det.sizes, angles_deg=det.angles_deg, image_id=sample.image_id)
    channels, mask = rgbd_to_channels(sample.rgb, sample.depth, sample.depth_mask, det.intrinsics, dtype=det.dtype)
    scores, _ = det.score_candidates(channels, mask, rects)
    return rects, scores


def top1(rects: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """The consensus top-1 ``(1, 4, 2)`` of candidates ranked by ``scores``, as the detectors rank them."""
    order = rank_candidates(scores, rects.shape[0])
    order, _ = rank_with_consensus(order, scores, rects, n=CONSENSUS, temperature=1.0, top_k=1)
    return centre_to_corners(rects[order[:1]].double())


def run_fold(ds, cfg, data, k: int, train_img, test_img, weights, grid: dict, compile_: bool) -> dict:
    t = time.perf_counter()
    with _compile.compiling(_compile.default_compile(data.crops.device, len(train_img))):
        model, kwargs, _ = fit_detection_model(ds, cfg, data.subset(train_img), train_img.tolist(), seed=fold_seed(0, k),
                                               detector_kwargs=grid, hard_negatives=20, size_prior=1.0)
    train_s = time.perf_counter() - t
    prior = kwargs.pop("size_prior")  # weight 1: its log-ratio
    det = FastDetector(model, compile=compile_, **kwargs)
    det.warm_up()
    per = {w: [] for w in weights}
    t = time.perf_counter()
    for n, i in enumerate(test_img.tolist()):
        s = ds[i]
        rects, raw = scored_grid(det, s)
        log_ratio = prior(rects).double().to(raw.device)
        for w in weights:
            best = top1(rects, raw + w * log_ratio)
            per[w].append({"image_id": s.image_id, "success": detection_success(best, s.positives)})
            if n == 0 and w == 1.0:  # the self-check: the detector's own ranking
                ref = FastDetector(model, compile=compile_, consensus=CONSENSUS, size_prior=prior, **kwargs).detect(s)
                if not torch.allclose(ref.corners[:1].double(), best, atol=1e-6):
                    raise SystemExit(f"fold {k}, image {s.image_id}: the re-ranking's top-1 is not FastDetector.detect's")
    detect_s = (time.perf_counter() - t) / len(test_img)
    print(f"fold {k}: " + ", ".join(f"W={w:g} {sum(r['success'] for r in per[w])}/{len(per[w])}" for w in weights)
          + f" (train {train_s:.0f} s, {detect_s:.2f} s per image)", flush=True)
    return {"per_weight": per, "train_s": train_s, "detect_s": detect_s, "precision": det.precision}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--config", default="nkm_n", help="configs/recognition/<name>.yaml (a coder with a matmul path: st, kmt, omp)")
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--weights", type=_weights, default=_weights("0,0.5,1,1.5,2,3"), help="size prior weights, 1 among them")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-compile", dest="compile", action="store_false")
    ap.add_argument("--note", default="", help="a paragraph appended to the section")
    ap.add_argument("--quick", action="store_true", help="smoke run on synthetic scenes: K=32, coarse grid, 2 folds; prints only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")

    grid: dict = {}
    cfg = PipelineConfig.from_yaml(ROOT / "configs" / "recognition" / f"{args.config}.yaml").replace(random_negatives=20)
    if args.quick:
        root, cfg, grid = quick_detection_data("bench_size_prior_", cfg)
        args.root = str(root)
    ds = CornellDataset(args.root)
    object_ids = list(getattr(ds, "object_ids", None) or []) or None
    n_folds = 2 if args.quick else 5
    outer = _folds(args.split, list(range(len(ds))), object_ids, n_folds, 0)
    data = crops_of_dataset(ds, size=cfg.crop_size, progress=False, random_negatives=cfg.random_negatives, seed=0,
                            rotated_negatives=cfg.rotated_negatives)
    t0 = time.perf_counter()
    folds = [run_fold(ds, cfg, data, k, tr, te, args.weights, grid, args.compile) for k, (tr, te) in enumerate(outer)]
    wall = time.perf_counter() - t0

    ref = {r["image_id"]: r["success"] for f in folds for r in f["per_weight"][1.0]}
    rows = []
    for w in args.weights:
        accs = [100 * statistics.fmean(r["success"] for r in f["per_weight"][w]) for f in folds]
        flat = [r for f in folds for r in f["per_weight"][w]]
        only = sum(r["success"] and not ref[r["image_id"]] for r in flat)
        lost = sum(ref[r["image_id"]] and not r["success"] for r in flat)
        rows.append([f"{w:g}" + (" (default)" if w == 1.0 else "") + (" (the paper: SVM score alone)" if w == 0 else ""),
                     f"{statistics.fmean(accs):.2f} ± {statistics.pstdev(accs):.2f}", " ".join(f"{a:.1f}" for a in accs),
                     f"{sum(r['success'] for r in flat)}/{len(flat)}", "" if w == 1.0 else f"{only} / {lost}"])
    label = combination_label(cfg.learner, cfg.coder)
    norm = section_patch_norm([cfg])
    body = "\n".join([
        f"{label}, {args.split}-wise {n_folds}-fold CV on {len(ds)} {'synthetic' if args.quick else 'real Cornell'} images, the Table 2 "
        f"protocol (20 random and 20 mined non-grasps per training image, consensus over the best {CONSENSUS}"
        f"{', the paper grid' if not grid else ', a coarse grid'}{', every patch standardized on its own' if norm == 'standardize' else ''}), "
        f"matmul precision `{folds[0]['precision']}`: one model per fold, each test "
        "image's candidates scored once by the fast detector, each size prior weight W re-ranking the same scores "
        "(score + W x the training grasps' (w, h) log-ratio). The weight-1 ranking reproduced `FastDetector.detect`'s top-1 on "
        f"each fold's first test image. {wall:.0f} s in all (training {sum(f['train_s'] for f in folds):.0f} s, "
        f"{statistics.fmean(f['detect_s'] for f in folds):.2f} s per test image for the scores and every weight's ranking).",
        "",
        markdown_table(["size prior weight W", "accuracy %", "per fold", "right", "right only with W / only with 1"], rows),
        "",
        "The default, 1, was fixed before this sweep; the best weight here is seen on the test images, so it is not one to pick.",
        *([args.note] if args.note else []),
    ])
    write_section(f"{SECTION}, {args.split}-wise" if args.config == "nkm_n" else f"{SECTION}, {args.split}-wise, {label}", body,
                  dry_run=args.quick)


if __name__ == "__main__":
    main()
