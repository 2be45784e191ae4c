"""Benchmark: how coarse the fast detector's lattice may go, ``FastDetector(min_spacing=M)``.

On lattices finer than ``M`` px the fast detector codes only every m-th position along each axis
(m = floor(M S / L)) and lets it stand for its m x m cell in the window sums: an approximation of
the sum pooling that cuts the flops of the small sides' maps. The models take no part in it, so
per fold of the Table 2 protocol (``bench_table2.py``: the combination's config with 20 random
and 20 mined non-grasps per training image, the size prior, consensus over the best 300, the
paper's grid) one model is trained, exactly as ``detection_cross_validation`` trains it (same
seeds), and every test image is detected with each spacing in turn: the spacings see the same
models and images, one after the other in each fold, so their times and verdicts compare image
by image. Each fold is checkpointed in ``--out`` and a run resumes.

``--picked-fold F``: the spacings were chosen on image-wise fold F's test images; the report
then also counts the other images alone (a held-out check of that choice).

``--learned-sizes``: each spacing runs a second time with ``learned_sizes=True`` (only the grid's
``(w, h)`` pairs that the fold's training grasps have, :mod:`dlsr_torch.detection.prior`), on
the same models and images, and the section is the ", with learned sizes" one.

    python tests/benchmarks/bench_min_spacing.py --split image --spacings 0,2,3,4 --threads 1
    python tests/benchmarks/bench_min_spacing.py --split image --spacings 0,2 --learned-sizes --threads 2
    python tests/benchmarks/bench_min_spacing.py --quick    # smoke run (K=32, coarse grid, 2 folds), prints only
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.fast import FastDetector  # noqa: E402
from dlsr_torch.evaluation._checkpoint import data_fingerprint  # noqa: E402
from dlsr_torch.evaluation.detection import detection_success, fit_detection_model  # noqa: E402
from dlsr_torch.evaluation.recognition import _folds, crops_of_dataset, fold_seed  # noqa: E402
from dlsr_torch.evaluation.tables import combination_label, patch_norm_suffix  # noqa: E402
from dlsr_torch.pipeline import PipelineConfig  # noqa: E402
from tests.benchmarks._report import markdown_table, quick_detection_data, section_patch_norm, write_section  # noqa: E402

SECTION = "detection: min_spacing sweep"


def _spacings(text: str) -> list[float]:
    vals = [float(v) for v in text.split(",") if v.strip()]
    if not vals or any(v < 0 for v in vals) or 0.0 not in vals:
        raise argparse.ArgumentTypeError(f"--spacings must be numbers >= 0 including 0 (every position, the reference), got {text!r}")
    return sorted(set(vals))


def variant_key(m: float, learned: bool) -> str:
    """A variant's key in a fold checkpoint's ``per_spacing``: the spacing, ``+learned`` with learned sizes."""
    return f"{m}+learned" if learned else str(m)


def variants(spacings, learned_sizes: bool) -> list[tuple[float, bool]]:
    """``(min_spacing, learned_sizes)`` of each run, the plain spacings first."""
    return [(m, False) for m in spacings] + ([(m, True) for m in spacings] if learned_sizes else [])


def run_fold(ds, cfg, data, k: int, train_img, test_img, runs, grid: dict, compile_: bool) -> dict:
    """One fold: the model as detection_cross_validation trains it, then each variant's detections."""
    t = time.perf_counter()
    model, kwargs, _ = fit_detection_model(ds, cfg, data.subset(train_img), train_img.tolist(), seed=fold_seed(0, k), detector_kwargs=grid,
                                           hard_negatives=20, size_prior=1.0)
    out = {"train_s": time.perf_counter() - t, "per_spacing": {}}
    samples = [ds[i] for i in test_img.tolist()]
    for m, learned in runs:
        det = FastDetector(model, top_k=5, compile=compile_, consensus=300, min_spacing=m, learned_sizes=learned, **kwargs)
        det.warm_up()  # every compiled kernel, then one untimed detection: oneDNN's kernel plans
        det.detect(samples[0])
        rows = []
        for s in samples:
            d = det.detect(s)
            rows.append({"image_id": s.image_id, "success": detection_success(d, s.positives), "seconds": d.seconds,
                         "gflop": d.info["gflop"], "n_candidates": d.n_candidates})
        out["per_spacing"][variant_key(m, learned)] = rows
        print(f"fold {k} min_spacing {m:g}{' learned sizes' if learned else ''}: {sum(r['success'] for r in rows)}/{len(rows)} right, "
              f"{statistics.fmean(r['seconds'] for r in rows):.2f} s per image", flush=True)
    return out


def load_fold(path: Path, key: dict, runs) -> dict | None:
    """The fold checkpointed at ``path`` if it holds every variant (else None: recompute it).
    A checkpoint of another run (its ``key`` differs) is refused, never reused or overwritten."""
    if not path.exists():
        return None
    done = json.loads(path.read_text())
    old = done.get("key") or {}
    if old != key:
        differ = sorted(n for n in set(key) | set(old) if old.get(n) != key.get(n))
        raise SystemExit(f"{path}: a checkpoint of another run (its {', '.join(differ)} differ from this run's); "
                         "pass another --out, or delete it to recompute")
    return done if all(variant_key(m, learned) in done["per_spacing"] for m, learned in runs) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--config", default="nkm_n", help="configs/recognition/<name>.yaml (a coder with a matmul path: st, kmt, omp)")
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--spacings", type=_spacings, default=_spacings("0,2,3,4"), help="min_spacing values in px, 0 among them")
    ap.add_argument("--picked-fold", type=int, default=-1,
                    help="the image-wise fold whose test images the spacings were chosen on: also report the other images (-1: none)")
    ap.add_argument("--learned-sizes", action="store_true",
                    help="run each spacing again with learned_sizes=True (the grid's (w, h) pairs of the training grasps only)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-compile", dest="compile", action="store_false")
    ap.add_argument("--out", default=str(ROOT / "results" / "min_spacing"), help="checkpoint folder")
    ap.add_argument("--note", default="", help="a paragraph appended to the section")
    ap.add_argument("--quick", action="store_true", help="smoke run on synthetic scenes: K=32, coarse grid, 2 folds; prints only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")

    grid: dict = {}
    cfg = PipelineConfig.from_yaml(ROOT / "configs" / "recognition" / f"{args.config}.yaml").replace(random_negatives=20)
    if args.quick:
        root, cfg, grid = quick_detection_data("bench_min_spacing_", cfg)
        args.root, args.out = str(root), str(root / "ckpt")
    ds = CornellDataset(args.root)
    norm = section_patch_norm([cfg])
    object_ids = list(getattr(ds, "object_ids", None) or []) or None
    n_folds = 2 if args.quick else 5
    outer = _folds(args.split, list(range(len(ds))), object_ids, n_folds, 0)
    picked: set[str] = set()
    if args.picked_fold >= 0:
        _, test_picked = _folds("image", list(range(len(ds))), object_ids, n_folds, 0)[args.picked_fold]
        picked = {ds.image_ids[i] for i in test_picked.tolist()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # what a fold's results depend on: the data (another root is refused, not reported as this
    # one), the threads (the seconds), and the cells' anchoring (checkpoints from before commit
    # f4ef1c2 anchored them at the candidates' first window and lack the field)
    key = {"config": cfg.to_dict(), "split": args.split, "grid": grid, "compile": args.compile,
           "data": data_fingerprint(ds), "threads": args.threads, "cells": "lattice"}
    data = None
    folds = []
    runs = variants(args.spacings, args.learned_sizes)
    for k, (train_img, test_img) in enumerate(outer):
        f = out / f"{args.config}_{args.split}_fold{k}.json"
        done = load_fold(f, key, runs)
        if done is not None:
            folds.append(done)
            continue
        if data is None:
            data = crops_of_dataset(ds, size=cfg.crop_size, progress=False, random_negatives=cfg.random_negatives, seed=0,
                                    rotated_negatives=cfg.rotated_negatives)
        res = run_fold(ds, cfg, data, k, train_img, test_img, runs, grid, args.compile)
        res["key"] = key
        f.write_text(json.dumps(res))
        folds.append(res)

    ref = {r["image_id"]: r for fold in folds for r in fold["per_spacing"]["0.0"]}
    rows = []
    for m, learned in runs:
        per = [fold["per_spacing"][variant_key(m, learned)] for fold in folds]
        accs = [100 * statistics.fmean(r["success"] for r in rs) for rs in per]
        flat = [r for rs in per for r in rs]
        right = sum(r["success"] for r in flat)
        sec = statistics.fmean(r["seconds"] for r in flat)
        ref_sec = statistics.fmean(ref[r["image_id"]]["seconds"] for r in flat)
        only = sum(r["success"] and not ref[r["image_id"]]["success"] for r in flat)
        lost = sum(ref[r["image_id"]]["success"] and not r["success"] for r in flat)
        other = [r for r in flat if r["image_id"] not in picked]
        rows.append([
            ("every position" if m == 0 else f"{m:g} px") + (", learned sizes" if learned else ""),
            f"{statistics.fmean(accs):.2f} ± {statistics.pstdev(accs):.2f}",
            " ".join(f"{a:.1f}" for a in accs),
            f"{right}/{len(flat)}",
            *([f"{sum(r['success'] for r in other)}/{len(other)}"] if picked else []),
            "" if (m, learned) == (0.0, False) else f"{only} / {lost}",
            f"{sec:.2f}",
            f"{sec / ref_sec:.2f}x",
            f"{statistics.fmean(r['gflop'] for r in flat):.1f}",
            *([f"{statistics.fmean(r['n_candidates'] for r in flat):,.0f}"] if args.learned_sizes else []),
        ])
    label = combination_label(cfg.learner, cfg.coder)
    header = ["min_spacing", "accuracy %", "per fold", "right", *([f"right, not image-wise fold {args.picked_fold}'s"] if picked else []),
              "right only with it / only with every position", "s per image", "time vs every position", "GFLOP per image",
              *(["candidates per image"] if args.learned_sizes else [])]
    body = (
        f"{label}, {args.split}-wise {n_folds}-fold CV on {len(ds)} {'synthetic' if args.quick else 'real Cornell'} images, "
        f"the Table 2 protocol (20 random and 20 mined non-grasps per training image, the (w, h) size prior, consensus over the "
        f"best 300{', the paper grid' if not grid else ', a coarse grid'}{', every patch standardized on its own' if norm == 'standardize' else ''}); "
        f"one model per fold, each test image detected with every spacing in turn (after one untimed warm-up detection per "
        f"spacing; compiled coder: {args.compile}). With min_spacing M, lattices finer than M px code every m-th position "
        f"along each axis (m = floor(M x 24 / L)), each standing for its m x m cell. "
        + ("With learned sizes only the grid's (w, h) pairs that some training grasp of the fold has are scored "
           "(`learned_sizes=True`, dlsr_torch.detection.prior), and the maps of long sides no kept pair has are not built. "
           if args.learned_sizes else "")
        + "Models trained in "
        f"{sum(f['train_s'] for f in folds):.0f} s in all.\n\n"
        + markdown_table(header, rows)
        + (f"\n\n{args.note}" if args.note else "")
    )
    name = SECTION + f", {args.split}-wise" + patch_norm_suffix(norm) + (", with learned sizes" if args.learned_sizes else "")
    write_section(name, body, dry_run=args.quick)


if __name__ == "__main__":
    main()
