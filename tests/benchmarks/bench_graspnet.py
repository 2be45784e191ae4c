"""DLSR-initialized GraspNet against the same network from random init, on the real Cornell subset.

    python tests/benchmarks/bench_graspnet.py [--splits image,object] [--folds 5] [--epochs 20]

For every split and outer fold (the folds of the recognition and detection CVs), both
initializations train through Lightning (:mod:`train.graspnet`, the code behind
``python -m train.graspnet fit --config configs/graspnet/{dlsr,random}_init.yaml``) with the
same data, the same head initialization and the same budget (epochs). Reported: the held-out
top-1 detection accuracy under the rectangle metric after the last epoch (no early stopping on
the test fold), the wall time at which a run first reached that accuracy, the time of the DLSR
stack learning, and the inference time per image: the network and decoding on one view, and
end to end from the RGB-D arrays (channels, search region, view, network, decoding).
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


def run_one(dm, init: str, epochs: int):
    import lightning.pytorch as pl

    from train.graspnet import GraspNetModule

    module = GraspNetModule(init=init)
    trainer = pl.Trainer(max_epochs=epochs, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, accelerator="cpu", devices=1)
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm)
    total = time.perf_counter() - t0
    hist = module.history
    final = hist[-1]["val_accuracy"]
    reached = next(h["elapsed_s"] for h in hist if h["val_accuracy"] >= final)
    return module, {"accuracy": final, "best": max(h["val_accuracy"] for h in hist), "reach_s": reached, "total_s": total}


def inference_ms(module, dm) -> tuple[float, float]:
    """Median ms per image: network + decoding on one view; end to end from the arrays."""
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.graspnet import image_view

    module.eval()
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the target is per image on 2 CPU cores, whatever the training used
    i = int(dm.val_index[0])
    v, m = dm.views[i : i + 1], dm.masks[i : i + 1]
    net_t, e2e_t = [], []
    ds = CornellDataset(dm.data_dir)
    s = ds[i]
    with torch.no_grad():
        module.detect_views(v, m)
        for _ in range(10):
            t = time.perf_counter()
            module.detect_views(v, m)
            net_t.append(time.perf_counter() - t)
        for _ in range(5):
            t = time.perf_counter()
            view = image_view(s.rgb, s.depth, s.depth_mask, size=dm.view_size, scale=dm.scale)
            module.detect_views(view.channels[None], view.mask[None])
            e2e_t.append(time.perf_counter() - t)
    torch.set_num_threads(threads)
    return statistics.median(net_t) * 1e3, statistics.median(e2e_t) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--splits", default="image,object")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--run-folds", type=int, default=None, help="run only the first N of the --folds folds")
    ap.add_argument("--quick", action="store_true", help="1 fold, 2 epochs; no BENCHMARKS.md")
    ap.add_argument("--timing-only", action="store_true",
                    help="train fold 0 for 1 epoch and write only the inference times (for a quiet machine)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import logging

    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    from train.graspnet import GraspViewDataModule

    if args.timing_only:
        dm = GraspViewDataModule(args.data, fold=0)
        dm.setup("fit")
        module, _ = run_one(dm, "dlsr", 1)
        torch.set_num_threads(2)
        net_ms, e2e_ms = inference_ms(module, dm)
        write_section("graspnet: inference time", (
            f"GraspNet (k1 = k2 = 32) on one 80x80 view, median over repeated runs on 2 torch threads: network + decoding "
            f"{net_ms:.1f} ms per image; end to end from the RGB-D arrays (channels, normals, search region, view, network, "
            f"decoding) {e2e_ms:.1f} ms per image. Target: <= 100 ms per image on 2 CPU cores."))
        return
    n_run = 1 if args.quick else (args.run_folds or args.folds)
    epochs = 2 if args.quick else args.epochs
    rows, per_split, timing = [], {}, None
    base = None
    for split in args.splits.split(","):
        res = {"dlsr": [], "random": []}
        for fold in range(n_run):
            dm = GraspViewDataModule(args.data, split=split, n_folds=args.folds, fold=fold)
            if base is not None:  # the views of the images do not depend on the split: make them once
                dm.views, dm.masks, dm.targets, dm.meta, dm.positives = base.views, base.masks, base.targets, base.meta, base.positives
                dm.dataset_size, dm.object_ids = base.dataset_size, base.object_ids
            dm.setup("fit")
            base = dm
            for init in ("dlsr", "random"):
                module, r = run_one(dm, init, epochs)
                res[init].append(r)
                print(f"{split} fold {fold} {init}: {r}", flush=True)
                if timing is None and init == "dlsr":
                    timing = inference_ms(module, dm)
        per_split[split] = res
        for init, runs in res.items():
            accs = [r["accuracy"] * 100 for r in runs]
            sd = statistics.stdev(accs) if len(accs) > 1 else 0.0
            rows.append([split, init, f"{statistics.fmean(accs):.2f} ± {sd:.2f}", " ".join(f"{a:.1f}" for a in accs),
                         f"{statistics.fmean(r['best'] for r in runs) * 100:.2f}",
                         f"{statistics.fmean(r['reach_s'] for r in runs):.0f}", f"{statistics.fmean(r['total_s'] for r in runs):.0f}"])
    body = (
        f"GraspNet (k1 = k2 = 32, 80x80 views of 320x320 px at scale 0.25), {epochs} epochs of Adam per run, "
        f"{n_run} outer fold(s) of {args.folds} on the {base.dataset_size} images; top-1 detection accuracy on the held-out "
        "fold under the rectangle metric (angle < 30 deg, Jaccard > 25 %) after the last epoch. `dlsr`: layers 1 and 2 "
        "from a 2-layer NKM/ST stack learned on 1000 random 24x24 windows of the training views (its learning time is "
        "inside the wall times); `random`: PyTorch's default init. Same head init, data, flips and budget.\n\n"
        + markdown_table(["split", "init", "accuracy %", "per fold", "mean of per-run best epoch %", "s to reach final acc", "s per run"], rows)
        + f"\n\nTraining ran with {torch.get_num_threads()} torch thread(s). Inference on 2 CPU threads: network + decoding {timing[0]:.1f} ms per image; end to end from the RGB-D "
        f"arrays (channels, normals, search region, view, network, decoding) {timing[1]:.1f} ms per image."
    )
    write_section("graspnet: DLSR init vs random init", body, dry_run=args.quick)


if __name__ == "__main__":
    main()
