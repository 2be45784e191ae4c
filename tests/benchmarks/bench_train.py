"""Benchmark: `dlsr-grasp train` end to end on the real Cornell subset (issue target: NKM-N with
d = 300 on the 80 images in <= 60 s on 2 cores; the paper needed about 10 minutes for the
dictionary alone on the full 885 images).

    python tests/benchmarks/bench_train.py [--quick] [--config configs/recognition/nkm_n.yaml]

The reference measured in the same run is scikit-learn's KMeans (n_init=1, the same k-means++
init size and max_iter) on the same whitened training patches, timed against our NKM.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.benchmarks._report import markdown_table, write_section  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "recognition" / "nkm_n.yaml"))
    ap.add_argument("--quick", action="store_true", help="d = 32, no BENCHMARKS.md")
    args = ap.parse_args()
    torch.set_num_threads(2)
    warnings.simplefilter("ignore")
    from dlsr_torch.cli import train_recognizer
    from dlsr_torch.pipeline import PipelineConfig

    config = PipelineConfig.from_yaml(args.config)
    if args.quick:
        config = config.replace(n_components=32, max_train_patches=20_000)
    t0 = time.perf_counter()
    model, info = train_recognizer(args.data, config, progress=False)
    total = time.perf_counter() - t0
    sec = info["seconds"]

    # reference in the same run: scikit-learn KMeans on the same number of whitened patches
    ref_row = []
    try:
        from sklearn.cluster import KMeans

        from dlsr_torch.data import CornellDataset
        from dlsr_torch.pipeline import labelled_crops

        ds = CornellDataset(args.data)
        crops, mask, _, _ = labelled_crops(ds[i] for i in range(len(ds)))
        w, m = model.features.patches(crops, mask)
        full = m.all(dim=2).reshape(-1)
        x = w.reshape(-1, w.shape[-1])[full]
        g = torch.Generator().manual_seed(0)
        x = x[torch.randperm(x.shape[0], generator=g)[: config.max_train_patches]].numpy()
        learner_iters = int(getattr(model.features, "n_iter_", 0) or 0)
        t = time.perf_counter()
        km = KMeans(n_clusters=config.n_components, n_init=1, max_iter=100, random_state=0).fit(x)
        sk = time.perf_counter() - t
        ref_row = [["scikit-learn KMeans (same patches, n_init=1, max_iter=100)", f"{sk:.1f}", f"{km.n_iter_} iterations"]]
    except ImportError:
        pass

    rows = [
        ["crops (read, 8 channels, rectangle crops)", f"{sec['crops']:.1f}", f"{info['n_images']} images, {info['n_rectangles']} rectangles"],
        ["dictionary (standardize, ZCA, NKM)", f"{sec['dictionary']:.1f}", f"d = {config.n_components}, <= {config.max_train_patches} patches"],
        ["features + L2-SVM", f"{sec['features_and_svm']:.1f}", f"training accuracy {100 * info['train_accuracy']:.1f} %"],
        ["**total**", f"**{total:.1f}**", "target <= 60 s"],
    ] + ref_row
    body = (
        f"`dlsr-grasp train` with `{Path(args.config).relative_to(ROOT) if Path(args.config).is_absolute() else args.config}` "
        f"(learner {config.learner}, coder {config.coder}, patch_norm {config.patch_norm}) on the {info['n_images']} real Cornell images.\n\n"
        + markdown_table(["phase", "seconds", "notes"], rows)
        + (f"\n\nNKM dictionary time / scikit-learn KMeans time on the same patches: "
           f"{sec['dictionary'] / float(ref_row[0][1]):.2f} (ours includes standardization and ZCA)." if ref_row else "")
    )
    write_section("recognition: training time", body, dry_run=args.quick)


if __name__ == "__main__":
    main()
