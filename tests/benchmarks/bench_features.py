"""Benchmark: the recognition features of rectangle crops, against the step-by-step chain.

``DLSRFeatures`` (``GraspRecognizer.decision_function``, so the exact detector, hard-negative
mining and every recognition score) cuts standardized, per-patch normalized patches from the
crops in one pass (``ChannelStandardizer.transform_crops``: the per-channel standardization on
the crops, each patch's statistics from box sums) and pools the polarity-split codes without
the split tensor (``QuadrantSumPool.forward_split``). The reference, timed in the same run on the
same crops and model, is the chain as the paper states it and as the pipeline ran it before:
``extract_patches`` -> ``ChannelStandardizer.transform`` -> ZCA -> coder -> ``cat`` of the two
polarities -> ``quadrant_sum_pool``.

Crops: candidate rectangles of the paper's detection grid on real Cornell images (so with the
padding band of rectangles whose sides differ, and missing depth), drawn at random. Model: the
dictionary of ``configs/recognition/nkm_n.yaml`` (NKM, d = 300), fitted on the 80 images'
labelled crops, once per ``patch_norm``; the coders are swapped on the same dictionary.

    python tests/benchmarks/bench_features.py              # writes BENCHMARKS.md
    python tests/benchmarks/bench_features.py --quick      # 256 crops, d = 32, prints only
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
from tests.conftest import cornell_path  # noqa: E402

SECTION = "recognition: feature extraction throughput"
CODERS = (("kmt", {}), ("st", {"tau": 0.0}), ("omp", {"n_nonzero_coefs": 5}), ("momp", {"n_nonzero_coefs": 5}))


def reference_features(feats, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
    """The step-by-step chain, chunk by chunk as ``DLSRFeatures`` runs it: ``(N, 8K)``."""
    from dlsr_torch.patches import extract_patches
    from dlsr_torch.pooling import quadrant_sum_pool

    cfg, out = feats.config, []
    d = feats.dictionary.to(crops.dtype)
    for s in range(0, crops.shape[0], cfg.chunk_size):
        x, m = extract_patches(crops[s : s + cfg.chunk_size], crop_mask[s : s + cfg.chunk_size], cfg.patch_size)
        n, l, p = x.shape
        w = feats.whitening.transform(feats.standardizer.transform(x, m).reshape(n * l, p))
        codes = feats.coder(w, d, m.reshape(n * l, p) if feats.coder.uses_mask else None).reshape(n, l, -1)
        split = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=2)
        out.append(quadrant_sum_pool(split, feats.pool.weights, m.any(dim=2)))
    return torch.cat(out)


def candidate_crops(root: Path, n: int, n_images: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` random candidate rectangles of the detection grid over ``n_images`` Cornell images, cropped."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.crops import crop_rectangles
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.detection.candidates import candidate_grid
    from dlsr_torch.detection.region import search_region

    ds = CornellDataset(root)
    g = torch.Generator().manual_seed(seed)
    crops, masks = [], []
    for i in torch.randperm(len(ds), generator=g)[:n_images].tolist():
        s = ds[i]
        rects = candidate_grid(search_region(s.depth, s.depth_mask, rgb=s.rgb))
        rects = rects[torch.randperm(rects.shape[0], generator=g)[: n // n_images]]
        ch, m = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
        c, cm = crop_rectangles(ch, m, rects)
        crops.append(c)
        masks.append(cm)
    return torch.cat(crops), torch.cat(masks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=int, default=2048)
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2, help="best of this many timings of each")
    ap.add_argument("--quick", action="store_true", help="256 crops, d = 32; does not write BENCHMARKS.md")
    ap.add_argument("--dry-run", action="store_true", help="print the section instead of writing it")
    ap.add_argument("--note", default="", help="a sentence on the run's conditions (e.g. other jobs on the machine)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    from dlsr_torch.coding.natural import Coder
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.pipeline import DLSRFeatures, PipelineConfig, labelled_crops

    root = cornell_path()
    if root is None:
        sys.exit("needs the Cornell images (../shared/cornell)")
    base = PipelineConfig.from_yaml(ROOT / "configs" / "recognition" / "nkm_n.yaml")
    n_crops = 256 if args.quick else args.crops
    if args.quick:
        base = base.replace(n_components=32, max_train_patches=20_000)
    ds = CornellDataset(root)
    train_crops, train_mask, _, _ = labelled_crops(ds[i] for i in range(len(ds)))
    crops, mask = candidate_crops(root, n_crops, args.images)
    n_patches = crops.shape[0] * (base.crop_size - base.patch_size + 1) ** 2

    def best(fn):
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t)
        return out, min(times)

    rows, ratios = [], []
    with torch.no_grad():
        for patch_norm in ("standardize", "none"):
            feats = DLSRFeatures(base.replace(patch_norm=patch_norm)).fit(train_crops, train_mask)
            for name, hp in CODERS:
                feats.coder = Coder(name, **hp)
                feats(crops[:64], mask[:64])  # warm-up
                new, t_new = best(lambda: feats(crops, mask))
                ref, t_ref = best(lambda: reference_features(feats, crops, mask))
                rel = float((new - ref).abs().max() / ref.abs().max().clamp_min(1e-30))
                ratios.append(t_ref / t_new)
                rows.append([f"{name}, patch_norm {patch_norm}", f"{crops.shape[0] / t_ref:,.0f}", f"{crops.shape[0] / t_new:,.0f}",
                             f"{t_ref / t_new:.2f}", f"{rel:.1e}"])
                print(rows[-1], flush=True)
    frac_masked = 1.0 - mask.double().mean().item()
    body = "\n\n".join([
        f"{crops.shape[0]:,} candidate crops (24x24, 8 channels) of the paper's detection grid on {args.images} real Cornell images "
        f"({n_patches:,} patches of 6x6; {frac_masked:.0%} of the crop pixels masked: padding band or missing depth), float32, "
        f"{args.threads} thread(s), best of {args.repeats}. Dictionary: NKM, d = {base.n_components}, fitted on the 80 images' "
        "labelled crops once per patch_norm; the coders are swapped on it. Rates in crops/second; the reference is the "
        "step-by-step chain (extract_patches, ChannelStandardizer.transform, ZCA, coder, cat of the polarities, "
        "quadrant_sum_pool), as the pipeline ran it before, in the same run.",
        markdown_table(["coder", "step-by-step chain", "DLSRFeatures", "ratio", "largest difference / largest feature"], rows),
        f"The one-pass features run {min(ratios):.2f}-{max(ratios):.2f}x the speed of the chain. The features differ by float32 "
        "roundoff (the per-patch mean and spread come from float64 box sums instead of the two-pass float32 ones), except where "
        "OMP's greedy choice meets a near-tie and the roundoff picks the other atom. The exact detector, hard-negative "
        "mining and recognition scoring all go through these features, so their time scales with the inverse."
        + (f" {args.note}" if args.note else ""),
    ])
    if args.quick:
        print(body)
        return
    write_section(SECTION, body, dry_run=args.dry_run)


if __name__ == "__main__":
    main()
