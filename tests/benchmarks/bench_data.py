"""Benchmark: reading Cornell images, computing the 8 channels, cropping grasp rectangles.

(a) ms per image for reading (``CornellDataset[i]``, or cv2 directly if dlsr_torch.data is not
importable) and for :func:`dlsr_torch.channels.rgbd_to_channels`, over the real Cornell images;
(b) crops per second of :func:`dlsr_torch.crops.crop_rectangles` on 10,000 rectangles against
the per-rectangle ``cv2.warpAffine`` loop of ``tests/_reference/crops_opencv.py`` (run on a
subset and scaled), in the same run, and their ratio.

    python tests/benchmarks/bench_data.py           # full run, writes BENCHMARKS.md
    python tests/benchmarks/bench_data.py --quick   # smoke run, prints only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.channels import rgbd_to_channels  # noqa: E402
from dlsr_torch.crops import crop_rectangles  # noqa: E402
from tests._reference.crops_opencv import crop_rectangles_opencv  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402
from tests.conftest import cornell_path  # noqa: E402

SECTION = "data: reading, channels and crops"


def make_reader(root: Path):
    """A function ``i -> (rgb (3,H,W) uint8, depth (H,W) float32, mask (H,W) bool)``, its
    length and a note saying which reader it is."""
    try:
        from dlsr_torch.data import CornellDataset

        ds = CornellDataset(root)

        def read(i):
            s = ds[i]
            return s.rgb, s.depth, s.depth_mask

        return read, len(ds), "`dlsr_torch.data.CornellDataset[i]` (PNG + d.tiff, rectangles parsed at construction)"
    except Exception as exc:  # the dataset reader is written in parallel; fall back to cv2
        import cv2

        files = sorted(root.glob("*/pcd*r.png"))

        def read(i):
            png = files[i]
            bgr = cv2.imread(str(png), cv2.IMREAD_COLOR)
            depth = cv2.imread(str(png).replace("r.png", "d.tiff"), cv2.IMREAD_UNCHANGED).astype(np.float32)
            rgb = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).contiguous()
            d = torch.from_numpy(depth)
            return rgb, d, torch.isfinite(d) & (d > 0)

        return read, len(files), f"cv2.imread directly (dlsr_torch.data unavailable: {type(exc).__name__}: {exc})"


def bench_reading(root: Path, n_images: int):
    read, total, note = make_reader(root)
    n = min(n_images, total)
    t_read, t_chan = [], []
    last = None
    for i in range(n):
        t0 = time.perf_counter()
        rgb, depth, mask = read(i)
        t1 = time.perf_counter()
        last = rgbd_to_channels(rgb, depth, mask)
        t2 = time.perf_counter()
        t_read.append(1e3 * (t1 - t0))
        t_chan.append(1e3 * (t2 - t1))
    return t_read, t_chan, note, last


def random_rects(rng, n, height, width):
    return torch.from_numpy(
        np.column_stack(
            [
                rng.uniform(0, width, n),
                rng.uniform(0, height, n),
                rng.uniform(-np.pi / 2, np.pi / 2, n),
                rng.uniform(10, 80, n),
                rng.uniform(10, 60, n),
            ]
        )
    ).float()


def bench_crops(channels, mask, n_rects: int, n_opencv: int, repeats: int):
    import cv2

    cv2.setNumThreads(2)
    rng = np.random.default_rng(0)
    _, _, height, width = channels.shape
    rects = random_rects(rng, n_rects, height, width)
    crop_rectangles(channels, mask, rects[:100])  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        crops, cmask = crop_rectangles(channels, mask, rects)
        times.append(time.perf_counter() - t0)
    t_torch = min(times)
    sub = rects[:n_opencv]
    ch_np, mk_np = channels.numpy(), mask.numpy()
    t0 = time.perf_counter()
    ref, ref_mask = crop_rectangles_opencv(ch_np, mk_np, sub.numpy().astype(np.float64))
    t_cv = time.perf_counter() - t0
    both = cmask[:n_opencv].numpy() & ref_mask
    agree = float(np.abs(crops[:n_opencv].numpy() - ref).transpose(1, 0, 2, 3)[:, both].max())
    return n_rects / t_torch, n_opencv / t_cv, agree, float((cmask[:n_opencv].numpy() == ref_mask).mean())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small smoke run; does not write BENCHMARKS.md")
    ap.add_argument("--images", type=int, default=80, help="images read for (a)")
    ap.add_argument("--rects", type=int, default=10_000, help="rectangles cropped by torch for (b)")
    ap.add_argument("--opencv-rects", type=int, default=2_000, help="rectangles cropped by the OpenCV loop")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    if args.quick:
        args.images, args.rects, args.opencv_rects = 3, 500, 100
    root = cornell_path()
    if not (root / "01").is_dir():
        sys.exit(f"Cornell data not found at {root}")

    t_read, t_chan, note, (channels, mask) = bench_reading(root, args.images)
    torch_cps, cv_cps, agree, mask_agree = bench_crops(channels, mask, args.rects, args.opencv_rects, 1 if args.quick else 3)

    def ms(ts):
        return f"{statistics.median(ts):.1f} (mean {statistics.mean(ts):.1f})"

    body = "\n\n".join(
        [
            f"(a) {len(t_read)} real Cornell images, 640×480; reader: {note}.",
            markdown_table(
                ["step", "ms per image, median (mean)"],
                [["read (RGB + depth + mask)", ms(t_read)], ["rgbd_to_channels, float32", ms(t_chan)]],
            ),
            f"(b) crops of S = 24 from the 8 channels of one real image (float32), random rectangles "
            f"(w in [10, 80], h in [10, 60] px, any angle); torch: {args.rects} rectangles in one call, "
            f"best of repeats; OpenCV: per-rectangle `cv2.warpAffine` loop (3 calls per rectangle: 2×4 "
            f"channels + mask, cv2.setNumThreads(2)) on the first {args.opencv_rects}, rate scaled.",
            markdown_table(
                ["implementation", "crops per second"],
                [
                    ["crop_rectangles (affine_grid + grid_sample)", f"{torch_cps:,.0f}"],
                    ["OpenCV loop (tests/_reference/crops_opencv.py)", f"{cv_cps:,.0f}"],
                    ["ratio torch / OpenCV", f"{torch_cps / cv_cps:.2f}×"],
                ],
            ),
            f"Agreement on the common rectangles: max |Δ| = {agree:.2e} where both masks are valid "
            f"(OpenCV rounds positions to 1/32 px), masks equal on {100 * mask_agree:.2f} % of pixels.",
        ]
    )
    write_section(SECTION, body, dry_run=args.quick)


if __name__ == "__main__":
    main()
