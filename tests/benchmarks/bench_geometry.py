"""Benchmark: exact rotated-rectangle IoU pairs per second, batched torch against shapely.

Random rectangle pairs like grasp candidates against truths (centres within 40 px, sides
5-50 px, any angle; about half the pairs overlap). Our batched :func:`rectangle_iou` runs on all
pairs (float32 and float64; and on CUDA when present), and so does :func:`rectangle_iou_matrix`
for a candidates x truths matrix; shapely runs as a per-pair Python loop (``Polygon(a)
.intersection(Polygon(b)).area``, what evaluation code usually does) on a subset, scaled to pairs
per second, and as shapely 2's vectorised ``shapely.intersection`` on all pairs. All in the same
run, on the same pairs; the results are also checked against each other.

    python tests/benchmarks/bench_geometry.py           # full run (100,000 pairs), writes BENCHMARKS.md
    python tests/benchmarks/bench_geometry.py --quick   # smoke run, prints only
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.geometry import centre_to_corners, rectangle_iou, rectangle_iou_matrix  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402

SECTION = "geometry: rotated-rectangle IoU"


def random_rects(n: int, gen: torch.Generator) -> torch.Tensor:
    xy = 300 + torch.rand(n, 2, generator=gen, dtype=torch.float64) * 40
    theta = (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5) * 2 * math.pi
    wh = 5 + torch.rand(n, 2, generator=gen, dtype=torch.float64) * 45
    return centre_to_corners(torch.cat([xy, theta[:, None], wh], dim=1))


def best_of(fn, repeats: int) -> float:
    """Smallest wall time of ``repeats`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small smoke run; does not write BENCHMARKS.md")
    parser.add_argument("--pairs", type=int, default=100_000)
    parser.add_argument("--shapely-pairs", type=int, default=5_000, help="pairs for the per-pair shapely loop")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.quick:
        args.pairs, args.shapely_pairs, args.repeats = 5_000, 500, 1
    torch.set_num_threads(args.threads)
    import shapely
    from shapely.geometry import Polygon

    gen = torch.Generator().manual_seed(0)
    a, b = random_rects(args.pairs, gen), random_rects(args.pairs, gen)
    n_loop = min(args.shapely_pairs, args.pairs)
    rows = []

    def add(name: str, n: int, seconds: float) -> float:
        rate = n / seconds
        rows.append([name, f"{n:,}", f"{seconds:.3f}", f"{rate:,.0f}"])
        return rate

    # Reference: shapely per pair, in a Python loop.
    a_np, b_np = a.numpy(), b.numpy()

    def shapely_loop():
        out = np.empty(n_loop)
        for k in range(n_loop):
            pa, pb = Polygon(a_np[k]), Polygon(b_np[k])
            inter = pa.intersection(pb).area
            out[k] = inter / (pa.area + pb.area - inter)
        return out

    t = best_of(shapely_loop, 1)
    loop_rate = add("shapely, per-pair Python loop (subset, scaled)", n_loop, t)
    ref_loop = shapely_loop()

    pa_all, pb_all = shapely.polygons(a_np), shapely.polygons(b_np)

    def shapely_vec():
        inter = shapely.area(shapely.intersection(pa_all, pb_all))
        return inter / (shapely.area(pa_all) + shapely.area(pb_all) - inter)

    vec_rate = add("shapely 2 vectorised (GEOS, all pairs)", args.pairs, best_of(shapely_vec, args.repeats))
    ref_all = shapely_vec()

    results = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        for dtype in (torch.float64, torch.float32):
            ad, bd = a.to(device, dtype), b.to(device, dtype)

            def ours():
                out = rectangle_iou(ad, bd)
                if device == "cuda":
                    torch.cuda.synchronize()
                return out

            name = f"dlsr_torch rectangle_iou, {device}, {str(dtype).replace('torch.', '')}"
            results[name] = add(name, args.pairs, best_of(ours, args.repeats))
            err = np.abs(ours().double().cpu().numpy() - ref_all).max()
            rows[-1].append(f"{err:.1e}")
    for r in rows:
        r += [""] * (5 - len(r))

    # Matrix: 1,000 candidates x 100 truths (detection evaluation), float64 on the CPU.
    cand, truths = a[:1000], b[:100]
    t = best_of(lambda: rectangle_iou_matrix(cand, truths), args.repeats)
    rows.append(["dlsr_torch rectangle_iou_matrix 1000 x 100, cpu, float64", "100,000", f"{t:.3f}", f"{1e5 / t:,.0f}", ""])

    loop_err = np.abs(ref_loop - ref_all[:n_loop]).max()
    best_cpu = results["dlsr_torch rectangle_iou, cpu, float32"]
    body = (
        f"{args.pairs:,} random rectangle pairs (centres within 40 px, sides 5-50 px, any angle; "
        f"{(ref_all > 0).mean():.0%} overlap). Max abs difference column: against shapely's vectorised result.\n\n"
        + markdown_table(["method", "pairs", "seconds", "pairs / s", "max abs diff vs shapely"], rows)
        + f"\n\nRatio, batched torch (cpu, float32) over the shapely per-pair loop: **{best_cpu / loop_rate:.1f}x**; "
        f"float64: {results['dlsr_torch rectangle_iou, cpu, float64'] / loop_rate:.1f}x; "
        f"over shapely's vectorised GEOS: {best_cpu / vec_rate:.2f}x."
        f" (shapely loop and vectorised agree to {loop_err:.1e}.)"
    )
    if "dlsr_torch rectangle_iou, cuda, float32" in results:
        body += f" CUDA float32 over the shapely loop: {results['dlsr_torch rectangle_iou, cuda, float32'] / loop_rate:.0f}x."
    write_section(SECTION, body, dry_run=args.quick)


if __name__ == "__main__":
    main()
