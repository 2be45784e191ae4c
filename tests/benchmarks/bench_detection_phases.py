"""Benchmark: where the fast detector's time goes, phase by phase, against its matmul floor.

The issue's speed target (<= 1 s per 640x480 image on 2 CPU cores) asks for the gap to the
hardware limit to be visible. :mod:`bench_detection` gives the whole detection's seconds, its
GFLOP and the machine's matmul GFLOP/s; this script splits the same detection into its phases
(exclusive wall time, each phase's nested phases subtracted), on the model of one Table 2 fold
(the same protocol as ``bench_detection.py``: the combination's config trained on the fold's
training images with its random and mined non-grasps and size prior), over the fold's first
``--images`` test images, ``--repeats`` passes after ``warm_up()`` and one untimed detection:

* search region and candidates (:func:`dlsr_torch.detection.candidates.image_candidates`);
* the 8 channels, normals included (:func:`dlsr_torch.channels.rgbd_to_channels`);
* lattice sampling (``FastDetector._lattice_samples``: one ``grid_sample`` per map pair);
* patch rows: each position's patch gathered into a row and standardized, and the rows of
  partly valid patches rebuilt (``QuadrantScoreNet.score_positions`` less its nested phases);
* the folded matmul (``QuadrantScoreNet._folded``: the conv as one product per chunk);
* coder and quadrant scores (``QuadrantScoreNet._scores_of``: ST/KMT/OMP after the product);
* window sums (:func:`dlsr_torch.detection.integral.quadrant_window_sums`);
* per-map bookkeeping (window covers, summed-area tables, the loop over maps:
  ``score_candidates`` and ``_score_map`` less their nested phases);
* consensus (:func:`dlsr_torch.detection.consensus.rank_with_consensus`);
* the rest of ``detect`` (size prior, ranking, corners).

The matmul floor is the detection's GFLOP over the machine's float32 matmul rate at the folded
conv's shape, measured in the same run (``bench_detection.matmul_gflops``).

    python tests/benchmarks/bench_detection_phases.py              # writes BENCHMARKS.md
    python tests/benchmarks/bench_detection_phases.py --quick      # smoke run, prints only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import dlsr_torch.channels as channels_module  # noqa: E402
import dlsr_torch.detection.candidates as candidates_module  # noqa: E402
import dlsr_torch.detection.fast as fast_module  # noqa: E402
from dlsr_torch._linalg import float32_matmul  # noqa: E402
from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.fast import FastDetector  # noqa: E402
from dlsr_torch.detection.scorer import PRECISIONS, QuadrantScoreNet  # noqa: E402
from dlsr_torch.evaluation.detection import fit_detection_model  # noqa: E402
from dlsr_torch.evaluation.recognition import _folds, crops_of_dataset, fold_seed  # noqa: E402
from dlsr_torch.evaluation.tables import combination_label  # noqa: E402
from dlsr_torch.pipeline import PipelineConfig  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402
from tests.benchmarks.bench_detection import matmul_gflops  # noqa: E402

SECTION = "detection: fast detector, time by phase"

#: (owner, attribute, phase) patched by :class:`PhaseTimer`, in the order of the table
PHASES = [
    (candidates_module, "image_candidates", "search region and candidates"),
    (channels_module, "rgbd_to_channels", "channels (normals included)"),
    (FastDetector, "_lattice_samples", "lattice sampling"),
    (QuadrantScoreNet, "score_positions", "patch rows (gather, standardize)"),
    (QuadrantScoreNet, "_folded", "folded matmul"),
    (QuadrantScoreNet, "_scores_of", "coder and quadrant scores"),
    (fast_module, "quadrant_window_sums", "window sums"),
    (FastDetector, "score_candidates", "per-map bookkeeping"),
    (FastDetector, "_score_map", "per-map bookkeeping"),
    (fast_module, "rank_with_consensus", "consensus"),
    (FastDetector, "detect_arrays", "rest of detect"),
]


class PhaseTimer:
    """Exclusive wall time per phase of functions patched in place (:meth:`patch`): a call's time
    less the time of the patched calls it made, so nested phases are counted once."""

    def __init__(self) -> None:
        self.totals: Counter = Counter()
        self._stack: list[float] = []  # time of the nested patched calls of each open call
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, fn, phase: str):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            self._stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.perf_counter() - start
                nested = self._stack.pop()
                self.totals[phase] += spent - nested
                if self._stack:
                    self._stack[-1] += spent

        return timed

    def patch(self, owner, name: str, phase: str) -> None:
        original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        self._undo.append((owner, name, original))
        setattr(owner, name, self.wrap(getattr(owner, name), phase))

    def restore(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()

    def take(self) -> Counter:
        """The totals so far, then zeroed."""
        out, self.totals = self.totals, Counter()
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small model and coarse grid; prints only")
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--config", default="nkm_n", help="a configs/recognition/<name>.yaml combination")
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--fold", type=int, default=0, help="the outer fold (of 5) whose model and test images are used")
    ap.add_argument("--images", type=int, default=4, help="test images detected per pass")
    ap.add_argument("--repeats", type=int, default=3, help="passes over them (each phase: the median pass)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", default="auto", choices=PRECISIONS, help="the fast detector's matmul precision")
    ap.add_argument("--consensus", type=int, default=300)
    ap.add_argument("--note", default=None, help="a sentence added to the section")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")

    ds = CornellDataset(args.root)
    cfg = PipelineConfig.from_yaml(ROOT / "configs" / "recognition" / f"{args.config}.yaml").replace(random_negatives=20)
    grid = {"stride": 10, "sizes": tuple(range(10, 91, 10)), "angles_deg": tuple(range(0, 166, 15))}
    if args.quick:
        cfg = cfg.replace(n_components=32, max_train_patches=20000)
        grid = {"stride": 20, "sizes": (20, 40, 60), "angles_deg": (0, 45, 90, 135)}
        args.images, args.repeats = min(args.images, 2), min(args.repeats, 2)
    object_ids = list(getattr(ds, "object_ids", None) or []) or None
    train_img, test_img = _folds(args.split, list(range(len(ds))), object_ids, 5, 0)[args.fold]
    test_ids = test_img.tolist()[: args.images]
    t = time.perf_counter()
    data = crops_of_dataset(ds, size=cfg.crop_size, progress=False, random_negatives=cfg.random_negatives, seed=0)
    model, kwargs, _ = fit_detection_model(ds, cfg, data.subset(train_img), train_img.tolist(), seed=fold_seed(0, args.fold),
                                           detector_kwargs=grid, hard_negatives=20, detector_negatives=0, size_prior=1.0)
    print(f"trained {cfg.learner}-{cfg.coder} on {len(train_img)} images in {time.perf_counter() - t:.1f} s")

    cons = {"consensus": args.consensus} if args.consensus else {}
    det = FastDetector(model, top_k=5, compile=True, precision=args.precision, **kwargs, **cons)
    det.warm_up()
    samples = [ds[i] for i in test_ids]
    det.detect(samples[0])  # oneDNN's kernel plans, compiled kernels not built by warm_up
    k_out = det.scorer.weight.shape[0]
    rate = matmul_gflops(k_out)

    timer = PhaseTimer()
    for owner, name, phase in PHASES:
        timer.patch(owner, name, phase)
    passes, totals, gflops = [], [], []
    try:
        for _ in range(args.repeats):
            timer.take()
            start = time.perf_counter()
            for s in samples:
                gflops.append(det.detect(s).info["gflop"])
            totals.append((time.perf_counter() - start) / len(samples))
            passes.append({p: v / len(samples) for p, v in timer.take().items()})
    finally:
        timer.restore()
    rate_after = matmul_gflops(k_out)

    n = len(samples)
    best = sorted(range(len(totals)), key=lambda i: totals[i])[len(totals) // 2]  # the median pass
    phases = list(dict.fromkeys(p for _, _, p in PHASES))
    gflop = sum(gflops) / len(gflops)
    med = {p: statistics.median(ps.get(p, 0.0) for ps in passes) for p in phases}
    total = totals[best]
    rows = [[p, f"{passes[best].get(p, 0.0):.3f}", f"{100 * passes[best].get(p, 0.0) / total:.0f} %",
             f"{med[p]:.3f}", f"{min(ps.get(p, 0.0) for ps in passes):.3f}-{max(ps.get(p, 0.0) for ps in passes):.3f}"] for p in phases]
    rows.append(["**whole detection**", f"**{total:.3f}**", "100 %", f"{statistics.median(totals):.3f}", f"{min(totals):.3f}-{max(totals):.3f}"])
    mm = passes[best].get("folded matmul", 0.0)
    floor = gflop / rate
    label = combination_label(cfg.learner, cfg.coder)
    body = "\n".join([
        f"{label} (`configs/recognition/{args.config}.yaml`), {args.split}-wise fold {args.fold} of 5 (Table 2's protocol: trained on its "
        f"{len(train_img)} training images with 20 random and 20 mined non-grasps each and the size prior), the paper grid, "
        f"consensus over the best {args.consensus}, compiled coder, precision `{det.precision}` (float32 products through "
        f"`{float32_matmul()}`); the fold's first {n} test images, {args.repeats} passes after `warm_up()` and one untimed "
        "detection. Each phase's exclusive wall time (nested phases subtracted) per image, in the median pass (by whole "
        "detection), with the median and range over the passes.",
        "",
        markdown_table(["phase", "s per image (median pass)", "share", "median over passes", "range"], rows),
        "",
        f"- {gflop:.1f} GFLOP per image; the machine's float32 matmul at the folded conv's shape "
        f"((8192, 288) @ (288, {k_out})): {rate:.0f} GFLOP/s before the passes, {rate_after:.0f} after. "
        f"The floor, GFLOP / rate: **{floor:.2f} s**; the folded matmul phase took {mm:.3f} s "
        f"({gflop / mm if mm else float('nan'):.0f} GFLOP/s, the coder's few flops included), and everything else "
        f"{total - mm:.3f} s.",
        f"- The issue's target is 1 s per image: the matmul floor leaves {1.0 - floor:.2f} s for every other phase, "
        f"which took {total - mm:.2f} s here.",
        *([f"- {args.note}"] if args.note else []),
    ])
    write_section(SECTION if args.config == "nkm_n" else f"{SECTION}, {label}", body, dry_run=args.quick)


if __name__ == "__main__":
    main()
