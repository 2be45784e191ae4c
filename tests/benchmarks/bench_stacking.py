"""Recognition with 1 against 2 greedily stacked DLSR layers on the real Cornell subset.

    python tests/benchmarks/bench_stacking.py [--split image|object] [--k1 300 --k2 300]

Same outer folds for every variant (5 image-wise or object-wise folds, seed 0). Per outer fold
layer 1 (NKM, k-means-triangle coder: the paper's NKM-N) is learned once on the training
images and shared by both variants, so the comparison isolates what layer 2 adds; layer 2
(NKM + KMT on 2x2 patches of layer 1's polarity-split codes, max-pooled 3x3 with stride 2) is
learned without labels on the same training images. The SVM's C is chosen per variant on 5
inner folds of the training images. Variants: ``1 layer`` (= NKM-N), ``2 layers`` (layer-1
and layer-2 quadrant features concatenated, as HMP does), ``layer 2 only``.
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

from tests.benchmarks._report import markdown_table, write_section  # noqa: E402

C_GRID = (1e-4, 1e-3, 1e-2, 0.1, 1.0)


def choose_c_and_score(feats, labels, image_index, train_images, test_images, split, objects, seed):
    """Pick C on inner folds of the training images, refit on them, score the test images."""
    from dlsr_torch.evaluation.recognition import _folds
    from dlsr_torch.heads import LinearSVM

    tr = torch.isin(image_index, train_images)
    te = torch.isin(image_index, test_images)
    imgs = sorted(set(image_index[tr].tolist()))
    inner = _folds(split, imgs, [objects[i] for i in imgs] if objects else None, 5, seed)
    best = None
    for c in C_GRID:
        accs = []
        for itr, iva in inner:
            a, b = torch.isin(image_index, itr), torch.isin(image_index, iva)
            svm = LinearSVM(C=c).fit(feats[a], labels[a])
            accs.append(float(((svm.decision_function(feats[b]) > 0) == labels[b]).double().mean()))
        score = statistics.fmean(accs)
        if best is None or score > best[0]:
            best = (score, c)
    svm = LinearSVM(C=best[1]).fit(feats[tr], labels[tr])
    return float(((svm.decision_function(feats[te]) > 0) == labels[te]).double().mean()), best[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--k1", type=int, default=300)
    ap.add_argument("--k2", type=int, default=300)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="2 folds, k1 = k2 = 32; no BENCHMARKS.md")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.evaluation.recognition import _folds, crops_of_dataset
    from dlsr_torch.stacking import LayerConfig, StackedDLSR

    if args.quick:
        args.k1 = args.k2 = 32
        args.folds = 2
    ds = CornellDataset(args.data)
    data = crops_of_dataset(ds, progress=True)
    objects = ds.object_ids if args.split == "object" else None
    outer = _folds(args.split, list(range(len(ds))), objects, args.folds, 0)
    first = LayerConfig(n_channels=8, patch_size=6, n_components=args.k1, learner="nkm", coder="n", pool_size=3, pool_stride=2)
    second = LayerConfig(n_channels=2 * args.k1, patch_size=2, n_components=args.k2, learner="nkm", coder="n", seed=1)
    results = {"1 layer": [], "2 layers": [], "layer 2 only": []}
    chosen = {k: [] for k in results}
    seconds = {"layer 1": 0.0, "layer 2": 0.0}
    for f, (train_imgs, test_imgs) in enumerate(outer):
        t0 = time.perf_counter()
        tr = torch.isin(data.image_index, train_imgs)
        stack = StackedDLSR([first, second])
        stack.fit(data.crops[tr], data.mask[tr], n_layers=1)
        t1 = time.perf_counter()
        stack.fit(data.crops[tr], data.mask[tr], keep_fitted=True)  # layer 2 on the fitted layer 1
        t2 = time.perf_counter()
        feats = stack(data.crops, data.mask).double()
        k1 = 8 * args.k1
        variants = {"1 layer": feats[:, :k1], "2 layers": feats, "layer 2 only": feats[:, k1:]}
        for name, x in variants.items():
            acc, c = choose_c_and_score(x, data.labels, data.image_index, train_imgs, test_imgs, args.split, objects, f)
            results[name].append(acc)
            chosen[name].append(c)
        seconds["layer 1"] += t1 - t0
        seconds["layer 2"] += t2 - t1
        print(f"fold {f}: " + ", ".join(f"{k} {v[-1]:.4f}" for k, v in results.items()), f"({time.perf_counter() - t0:.0f} s)", flush=True)
    rows = []
    for name, accs in results.items():
        sd = statistics.stdev(accs) * 100 if len(accs) > 1 else 0.0
        rows.append([name, f"{statistics.fmean(accs) * 100:.2f} ± {sd:.2f}", " ".join(f"{a * 100:.1f}" for a in accs), " ".join(f"{c:g}" for c in chosen[name])])
    body = (
        f"Recognition accuracy, {args.split}-wise {args.folds}-fold CV on {len(ds)} images ({len(data.labels)} rectangles), "
        f"the same folds and the same layer 1 for every variant; C chosen on 5 inner folds.\n"
        f"Layer 1: NKM + KMT, d = {args.k1}, 6x6x8 patches, max pool 3x3 / 2 (19x19 codes -> 9x9). "
        f"Layer 2: NKM + KMT, d = {args.k2}, 2x2x{2 * args.k1} patches of the pooled maps (8x8 codes).\n\n"
        + markdown_table(["features", "accuracy %", "per fold", "C per fold"], rows)
        + f"\n\nLearning time summed over folds: layer 1 {seconds['layer 1']:.0f} s, layer 2 {seconds['layer 2']:.0f} s."
    )
    write_section(f"stacking: 1 vs 2 layers, {args.split}-wise", body, dry_run=args.quick)


if __name__ == "__main__":
    main()
