"""Benchmark: the fast convolutional detector against the exact (crop-every-candidate) detector.

On real Cornell images (``../shared/cornell``): a model with the NKM-N configuration
(``learner="nkm", coder="n"`` = k-means triangle, K = 300) is trained on the labelled rectangles
of all 80 images, then

* seconds per 640x480 image of :class:`FastDetector` (paper grid: stride 10 px, sizes 10..90 px,
  angles 0..165 deg) over ``--images`` images, with its GFLOP per image (the conv and coding
  flops it runs) and the share of the time spent outside the per-map work (region, channels);
* seconds per image of :class:`ExactDetector` on ``--exact-images`` of them (it is slow);
* the ratio, the machine's matmul GFLOP/s measured in the same run (float32 and bfloat16, the
  shapes of the folded conv: positions x P @ P x K, and 3P for bf16x3), and top-1 agreement: the fast detector's best rectangle
  against the exact one's under the rectangle metric (angle <= 30 deg, IoU > 0.25), and whether
  each is a correct grasp against the image's ground truth.

    python tests/benchmarks/bench_detection.py            # full run, writes BENCHMARKS.md
    python tests/benchmarks/bench_detection.py --quick    # smoke run (K=32, coarse grid), prints only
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

from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.exact import ExactDetector  # noqa: E402
from dlsr_torch.detection.fast import FastDetector  # noqa: E402
from dlsr_torch.geometry.metric import rectangle_metric  # noqa: E402
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig, labelled_crops  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402

SECTION = "detection: fast vs exact"


def matmul_gflops(k: int, p: int = 288, n: int = 8192, repeats: int = 10, dtype: torch.dtype = torch.float32) -> float:
    """GFLOP/s of ``(n, p) @ (p, k)`` in ``dtype``, the shape of the folded conv's work (for
    bf16x3: ``p = 3 P`` and ``k`` padded to a multiple of 32)."""
    a, b = torch.randn(n, p).to(dtype), torch.randn(p, k).to(dtype)
    a @ b  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2.0 * n * p * k * repeats / (time.perf_counter() - t) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small model and coarse grid; prints only")
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--images", type=int, default=5, help="images timed with the fast detector")
    ap.add_argument("--exact-images", type=int, default=1, help="images timed with the exact detector (slow)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rescore", type=int, default=100, help="rescore_top of the fast detector's second variant")
    ap.add_argument("--size-prior", type=float, default=1.0, help="weight of the (w, h) prior of the training grasps (0: none)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")

    ds = CornellDataset(args.root)
    if args.quick:
        cfg = PipelineConfig(learner="nkm", coder="n", n_components=32, max_train_patches=20000)
        train_ids = range(0, len(ds), 4)
        grid = {"stride": 20, "sizes": (20, 40, 60), "angles_deg": (0, 45, 90, 135)}
        n_fast, n_exact = min(args.images, 2), min(args.exact_images, 1)
    else:
        cfg = PipelineConfig(learner="nkm", coder="n", n_components=300)
        train_ids = range(len(ds))
        grid = {"stride": 10, "sizes": tuple(range(10, 91, 10)), "angles_deg": tuple(range(0, 166, 15))}
        n_fast, n_exact = args.images, args.exact_images

    t = time.perf_counter()
    crops, mask, labels, _ = labelled_crops(ds[i] for i in train_ids)
    model = GraspRecognizer(cfg).fit(crops, mask, labels)
    print(f"trained {cfg.learner}-{cfg.coder} K={cfg.n_components} on {crops.shape[0]} rectangles in {time.perf_counter() - t:.1f} s")
    k_out = FastDetector(model).scorer.weight.shape[0]  # K (+ P for KMT) outputs of the folded conv
    gflops = matmul_gflops(k_out)
    gflops_bf16 = matmul_gflops(k_out + (-k_out % 32), p=3 * 288, dtype=torch.bfloat16)
    print(f"matmul: {gflops:.1f} GFLOP/s float32, {gflops_bf16:.1f} GFLOP/s bfloat16 ({args.threads} threads)")

    if args.size_prior:
        from dlsr_torch.detection.prior import SizePrior

        grid["size_prior"] = SizePrior.from_dataset(ds, train_ids, sizes=grid["sizes"], weight=args.size_prior)
    fast = FastDetector(model, top_k=5, **grid)
    fast_rescored = FastDetector(model, top_k=5, rescore_top=args.rescore, **grid)
    exact = ExactDetector(model, top_k=5, **grid)
    test_ids = [len(ds) - 1 - 7 * i for i in range(n_fast)]  # spread over the objects
    rows, fast_s, fast_gf, agree = [], [], [], []
    fast_dets = {}
    for i in test_ids:
        s = ds[i]
        det = fast.detect(s)
        fast_dets[i] = det
        fast_s.append(det.seconds)
        fast_gf.append(det.info["gflop"])
        ok = rectangle_metric(det.top1, s.positives.to(det.top1.dtype)) if s.positives.shape[0] else False
        print(f"fast  {s.image_id}: {det.seconds:.2f} s, {det.n_candidates} candidates, {det.info['n_maps']} maps, "
              f"{det.info['n_positions']} positions, {det.info['gflop']:.1f} GFLOP, box {det.info['box']}, top-1 correct {ok}")
        rows.append([s.image_id, det.n_candidates, det.info["n_positions"], f"{det.info['gflop']:.1f}", f"{det.seconds:.2f}", "", "", "", ok, ""])
    exact_s, agree_r, rescored_s = [], [], []
    for j, i in enumerate(test_ids[:n_exact]):
        s = ds[i]
        ref = exact.detect(s)
        exact_s.append(ref.seconds)
        det = fast_dets[i]
        same = bool(rectangle_metric(det.top1, ref.top1[None].to(det.top1.dtype)))
        agree.append(same)
        ok = rectangle_metric(ref.top1.double(), s.positives.double()) if s.positives.shape[0] else False
        exact_of_fast = float(model.score_rectangles(s, det.corners[:1]).item())
        det_r = fast_rescored.detect(s)
        rescored_s.append(det_r.seconds)
        agree_r.append(bool(rectangle_metric(det_r.top1, ref.top1[None].to(det_r.top1.dtype))))
        print(f"fast + exact re-scoring of its best {args.rescore}: {det_r.seconds:.2f} s, top-1 agree {agree_r[-1]}")
        print(f"exact {s.image_id}: {ref.seconds:.1f} s ({ref.seconds / det.seconds:.0f}x the fast one), top-1 agree {same}, "
              f"exact top-1 score {float(ref.scores[0]):.3f}, exact score of the fast top-1 {exact_of_fast:.3f}, exact top-1 correct {ok}")
        rows[j][5:] = [f"{ref.seconds:.1f}", f"{ref.seconds / det.seconds:.0f}x", same, rows[j][8], ok]
    mean_fast = sum(fast_s) / len(fast_s)
    mean_gf = sum(fast_gf) / len(fast_gf)
    summary = [
        f"- model: {cfg.learner}-{cfg.coder}, K = {cfg.n_components}, trained on {crops.shape[0]} rectangles of {len(train_ids)} images",
        f"- grid: stride {grid['stride']} px, sizes {list(grid['sizes'])}, angles {list(grid['angles_deg'])} deg",
        f"- ranking: SVM score" + (f" + {args.size_prior:g} x the (w, h) log prior of the training grasps" if args.size_prior else " alone"),
        f"- matmul throughput: float32 (8192, 288) @ (288, {k_out}): **{gflops:.1f} GFLOP/s**; bfloat16 "
        f"(8192, 864) @ (864, {k_out + (-k_out % 32)}), the bf16x3 shape: **{gflops_bf16:.1f} GFLOP/s**",
        f"- fast detector (precision {fast.precision}): **{mean_fast:.2f} s per image**, {mean_gf:.1f} GFLOP per image "
        f"(= {mean_gf / gflops:.2f} s at the float32 matmul rate"
        + (f"; bf16x3 runs 3x that in bfloat16: {3 * mean_gf / gflops_bf16:.2f} s at the bfloat16 rate" if fast.precision == "bf16x3" else "")
        + f") over {len(fast_s)} images",
    ]
    if exact_s:
        mean_exact = sum(exact_s) / len(exact_s)
        ratio = mean_exact / (sum(fast_s[: len(exact_s)]) / len(exact_s))
        summary.append(f"- exact detector: **{mean_exact:.1f} s per image** over {len(exact_s)} image(s); fast is **{ratio:.0f}x** faster")
        summary.append(f"- top-1 agreement (rectangle metric, fast vs exact): {sum(agree)}/{len(agree)}")
        summary.append(
            f"- fast + exact re-scoring of its best {args.rescore} (`rescore_top={args.rescore}`): "
            f"{sum(rescored_s) / len(rescored_s):.2f} s per image, top-1 agreement {sum(agree_r)}/{len(agree_r)}"
        )
    print("\n".join(summary))
    table = markdown_table(
        ["image", "candidates", "map positions", "fast GFLOP", "fast s", "exact s", "ratio", "top-1 agree", "fast top-1 correct", "exact top-1 correct"], rows
    )
    body = "\n".join(summary) + "\n\n" + table + (
        "\n\nWhere the time goes: the fast detector codes the map positions that some candidate window covers; "
        "positions per map are about (covered area) / (L/24)^2, so the smallest long side (L = 10 px, lattice spacing "
        "0.42 px, ~5.8 positions per image pixel, windows that do not overlap at a 10 px stride) dominates. Per coded "
        "position it runs the folded matmul (K + P outputs for KMT; GFLOP / matmul rate is its floor, 3x the GFLOP in "
        "bfloat16 for bf16x3), the patch gather, and the coder's elementwise steps (distances, square roots, means); "
        "per map, the summed-area tables and the window sums. With bf16x3 the matmul is no longer most of the time. "
        "The exact detector codes 361 patches for every one of the 81 (w, h) pairs of every centre and angle; the fast "
        "one shares one map across the (w, h) pairs with the same max(w, h) and across overlapping windows.\n"
    )
    # a run without the exact detector has no ratio: its own section, so the last ratio stays
    write_section(SECTION if n_exact else "detection: fast detector alone", body, dry_run=args.quick)


if __name__ == "__main__":
    main()
