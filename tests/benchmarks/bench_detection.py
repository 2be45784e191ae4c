"""Benchmark: the fast convolutional detector against the exact (crop-every-candidate) detector.

On real Cornell images (``../shared/cornell``), one model and two detectors: the model of one
Table 2 fold (``--split``, ``--fold``; the combination's config, trained on that fold's training
images only, with the same random, mined and detector-mined negatives and size prior as
``bench_table2.py``), then on that fold's held-out test images

* seconds per 640x480 image of :class:`FastDetector` (paper grid: stride 10 px, sizes 10..90 px,
  angles 0..165 deg) over ``--images`` test images, after ``warm_up()`` and one untimed warm-up detection, with its GFLOP per image (the conv and coding
  flops it runs);
* seconds per image of :class:`ExactDetector` on the first ``--exact-images`` of them (it is slow);
* the ratio, the machine's matmul GFLOP/s measured in the same run (float32 and bfloat16, the
  shapes of the folded conv: positions x P @ P x K, and 3P for bf16x3), and the top-1 agreement
  (the fast detector's top-1 against the exact one's under the rectangle metric: angle <= 30 deg,
  IoU > 0.25), with and without consensus, and each detector's success rate against the image's
  ground truth on the same images.

    python tests/benchmarks/bench_detection.py --exact-images 8 --threads 1   # writes BENCHMARKS.md
    python tests/benchmarks/bench_detection.py --exact-images 0               # fast detector alone
    python tests/benchmarks/bench_detection.py --quick    # smoke run (K=32, coarse grid), prints only
    python tests/benchmarks/bench_detection.py --exact-images 0 --precision float32 --also-precision bf16

A run on another fold (``--fold 1``, ``--split object``) or of another combination (``--config
gsvq_st``) writes a section of its own, named after them, so the sections of several runs stand
side by side; so does a run whose fast detector takes a matmul path other than bf16x3 (a CPU
without AMX: ``float32``), since the two paths' speeds are not comparable. ``--also-precision P``
times a second fast detector with precision ``P`` on the same images (its seconds against the
first's, its top-1s, and how far it moves the first's top-5 scores), in a section of its own.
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

from dlsr_torch._linalg import FLOAT32_MATMULS, float32_matmul, linear, set_float32_matmul, using_float32_matmul  # noqa: E402
from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.consensus import score_top1_corners  # noqa: E402
from dlsr_torch.detection.exact import ExactDetector  # noqa: E402
from dlsr_torch.detection.fast import FastDetector  # noqa: E402
from dlsr_torch.detection.scorer import PRECISIONS  # noqa: E402
from dlsr_torch.evaluation.detection import detection_success, fit_detection_model  # noqa: E402
from dlsr_torch.evaluation.recognition import _folds, crops_of_dataset, fold_seed  # noqa: E402
from dlsr_torch.geometry.metric import rectangle_metric  # noqa: E402
from dlsr_torch.evaluation.tables import combination_label, patch_norm_suffix  # noqa: E402
from dlsr_torch.patches import PATCH_NORMS  # noqa: E402
from dlsr_torch.pipeline import PipelineConfig  # noqa: E402
from tests.benchmarks._report import markdown_table, section_patch_norm, write_section  # noqa: E402

SECTION = "detection: fast vs exact"


def matmul_gflops(k: int, p: int = 288, n: int = 8192, repeats: int = 10, dtype: torch.dtype = torch.float32,
                  backend: bool = True) -> float:
    """GFLOP/s of ``(n, p) @ (p, k)`` in ``dtype``, the shape of the folded conv's work (for
    bf16x3: ``p = 3 P`` and ``k`` padded to a multiple of 32). ``backend``: float32 through
    :func:`dlsr_torch._linalg.linear`, the detectors' float32 backend (oneDNN or torch's BLAS
    call); False: ``torch.mm`` itself."""
    a, b = torch.randn(n, p).to(dtype), torch.randn(p, k).to(dtype)
    bt = b.T.contiguous()
    op = (lambda: linear(a, bt)) if backend and dtype == torch.float32 else (lambda: a @ b)
    op()  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        op()
    return 2.0 * n * p * k * repeats / (time.perf_counter() - t) / 1e9


def _compile_builds() -> int:
    """Frames torch.compile has built in this process so far (torch._dynamo's counter)."""
    from torch._dynamo.utils import counters

    return int(counters["frames"]["total"])


def _agree(a, b) -> bool:
    """Do two top-1 rectangles (corners ``(4, 2)``) match under the rectangle metric?"""
    return bool(rectangle_metric(a.double(), b.double()[None]))


def _pct(xs) -> str:
    return f"{100 * sum(xs) / len(xs):.1f} % ({sum(xs)}/{len(xs)})" if xs else "–"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small model and coarse grid; prints only")
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--config", default="nkm_n", help="a configs/recognition/<name>.yaml combination")
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--fold", type=int, default=0, help="the outer fold (of 5) whose model and test images are used")
    ap.add_argument("--images", type=int, default=16, help="test images timed with the fast detector (at most the fold's)")
    ap.add_argument("--exact-images", type=int, default=1, help="of them, images run with the exact detector too (slow)")
    ap.add_argument("--exact-from", type=int, default=0,
                    help="the exact detector's images start at this index of the test images (0: the first ones)")
    ap.add_argument("--exact-reference", action="store_true",
                    help="also run the exact detector's per-candidate path (ExactDetector(share_crops=False), each candidate "
                         "cropped and scored alone) on the exact images: its time, and whether its top-5 equal the shared path's")
    ap.add_argument("--dry-run", action="store_true", help="print the section instead of writing it")
    ap.add_argument("--float32-matmul", default=None, choices=FLOAT32_MATMULS,
                    help="both detectors' float32 CPU product (dlsr_torch._linalg; default: $DLSR_FLOAT32_MATMUL or auto)")
    ap.add_argument("--also-float32-matmul", default=None, choices=[b for b in FLOAT32_MATMULS if b != "auto"],
                    help="also time the fast detector (and the exact one on its images) with this float32 backend, "
                         "on the same images, right after the main backend's detection")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rescore", type=int, default=100, help="rescore_top of the fast detector's second variant (0: none)")
    ap.add_argument("--no-compile", dest="compile", action="store_false",
                    help="run the fast detectors' coder eagerly (default: compiled, FastDetector(compile=True))")
    ap.add_argument("--min-spacing", type=float, default=1.0,
                    help="min_spacing (px) of the fast detector's third variant, which codes every m-th position of sub-pixel lattices (0: none)")
    ap.add_argument("--no-exact-band", dest="exact_band", action="store_false",
                    help="skip the fast detector's fourth variant, exact_band=True (patches on a padding band's edge coded with the band masked)")
    ap.add_argument("--patch-norm", choices=PATCH_NORMS,
                    help="per-patch normalization before ZCA (PipelineConfig.patch_norm), replacing the config's own (default: "
                         "its own); one other than none gets a section of its own")
    ap.add_argument("--random-negatives", type=int, default=20)
    ap.add_argument("--hard-negatives", type=int, default=20)
    ap.add_argument("--detector-negatives", type=int, default=0,
                    help="the fold detector's N best false positives per training image, then a refit (0, as bench_table2.py's "
                         "default: the fold model is Table 2's; sections before 2026-12-24 ran with 20)")
    ap.add_argument("--size-prior", type=float, default=1.0, help="weight of the (w, h) prior of the training grasps (0: none)")
    ap.add_argument("--consensus", type=int, default=300, help="both detectors re-rank their best N by expected success (0: off)")
    ap.add_argument("--precision", default="auto", choices=PRECISIONS,
                    help="the fast detector's matmul precision (FastDetector(precision=...); auto: bf16x3 with AMX, else float32)")
    ap.add_argument("--also-precision", default=None, choices=[p for p in PRECISIONS if p != "auto"],
                    help="also time a fast detector with this precision on the same images, against the first")
    ap.add_argument("--learned-sizes", action="store_true",
                    help="every detector scores only the grid's (w, h) pairs that the fold's training grasps have "
                         "(learned_sizes=True, an approximation of the paper's grid); the section gets ', learned sizes'")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.float32_matmul is not None:
        set_float32_matmul(args.float32_matmul)
    warnings.simplefilter("ignore")

    ds = CornellDataset(args.root)
    cfg = PipelineConfig.from_yaml(ROOT / "configs" / "recognition" / f"{args.config}.yaml").replace(random_negatives=args.random_negatives)
    args.patch_norm = section_patch_norm([cfg], args.patch_norm)  # from here on: None for the paper's setting
    cfg = cfg.replace(patch_norm=args.patch_norm or "none")
    grid = {"stride": 10, "sizes": tuple(range(10, 91, 10)), "angles_deg": tuple(range(0, 166, 15))}
    if args.quick:
        cfg = cfg.replace(n_components=32, max_train_patches=20000)
        grid = {"stride": 20, "sizes": (20, 40, 60), "angles_deg": (0, 45, 90, 135)}
        args.images, args.exact_images, args.detector_negatives = min(args.images, 2), min(args.exact_images, 1), 0
    object_ids = list(getattr(ds, "object_ids", None) or []) or None
    train_img, test_img = _folds(args.split, list(range(len(ds))), object_ids, 5, 0)[args.fold]
    test_ids = test_img.tolist()[: args.images]
    if args.exact_from < 0:
        ap.error("--exact-from must be >= 0")
    exact_js = list(range(len(test_ids)))[args.exact_from : args.exact_from + args.exact_images]  # test images run exactly too
    n_exact = len(exact_js)

    t = time.perf_counter()
    data = crops_of_dataset(ds, size=cfg.crop_size, progress=False, random_negatives=cfg.random_negatives, seed=0)
    model, kwargs, _ = fit_detection_model(
        ds, cfg, data.subset(train_img), train_img.tolist(), seed=fold_seed(0, args.fold), detector_kwargs=grid,
        hard_negatives=args.hard_negatives, detector_negatives=args.detector_negatives, size_prior=args.size_prior,
    )
    train_s = time.perf_counter() - t
    n_train = int(data.subset(train_img).labels.numel())  # the labelled rectangles and the random non-grasps
    n_labelled = sum(sum(r.shape[0] for r in ds.rectangles(i)) for i in train_img.tolist()) if hasattr(ds, "rectangles") else n_train
    print(f"trained {cfg.learner}-{cfg.coder} K={cfg.n_components} on {len(train_img)} images ({n_labelled} labelled rectangles, "
          f"{n_train - n_labelled} random non-grasps, then mined ones) in {train_s:.1f} s")
    k_out = FastDetector(model).scorer.weight.shape[0]  # K (+ P for KMT) outputs of the folded conv
    gflops = matmul_gflops(k_out)
    backend = float32_matmul()
    gflops_mm = matmul_gflops(k_out, backend=False) if backend != "aten" else gflops
    gflops_bf16 = matmul_gflops(k_out + (-k_out % 32), p=3 * 288, dtype=torch.bfloat16)
    gflops_bf16_1 = matmul_gflops(k_out + (-k_out % 32), p=288, dtype=torch.bfloat16)
    print(f"matmul: {gflops:.1f} GFLOP/s float32 ({backend}; torch.mm {gflops_mm:.1f}), {gflops_bf16:.1f} / {gflops_bf16_1:.1f} GFLOP/s bfloat16 at depth 3P / P "
          f"({args.threads} threads)")

    cons = {"consensus": args.consensus} if args.consensus else {}
    if args.learned_sizes:
        if "size_prior" not in kwargs:
            ap.error("--learned-sizes needs the size prior (--size-prior > 0)")
        kwargs["learned_sizes"] = True
    fast = FastDetector(model, top_k=5, compile=args.compile, precision=args.precision, **kwargs, **cons)
    fast_other = (FastDetector(model, top_k=5, compile=args.compile, precision=args.also_precision, **kwargs, **cons)
                  if args.also_precision else None)
    if fast_other is not None and fast_other.precision == fast.precision:
        ap.error(f"--also-precision {args.also_precision} is the fast detector's own precision")
    fast_rescored = FastDetector(model, top_k=5, rescore_top=args.rescore, compile=args.compile, **kwargs, **cons) if args.rescore else None
    fast_coarse = FastDetector(model, top_k=5, min_spacing=args.min_spacing, compile=args.compile, **kwargs, **cons) if args.min_spacing else None
    fast_band = FastDetector(model, top_k=5, exact_band=True, compile=args.compile, **kwargs, **cons) if args.exact_band else None
    exact = ExactDetector(model, top_k=5, **kwargs, **cons)
    exact_ref = ExactDetector(model, top_k=5, share_crops=False, **kwargs, **cons) if args.exact_reference else None
    ref_s, ref_same, ref_diff = [], [], []
    coarse, other, band = _record(), _record(), _record()  # the fast variants' per-image records
    other_diff = []
    # every compiled kernel first (warm_up), then one untimed detection per fast variant:
    # oneDNN plans a kernel per matmul shape and torch.compile builds each kernel on first use,
    # once per process, not per image
    for det in (fast, fast_other, fast_rescored, fast_coarse, fast_band):
        if det is not None:
            det.warm_up()
            det.detect(ds[test_ids[0]])
    for det in (exact, exact_ref):  # with DLSR_COMPILE=1 the exact detector compiles its OMP too
        if det is not None:
            det.warm_up()
    main_backend, alt = backend, {"s": [], "same": [], "diff": [], "exact_s": [], "exact_same": []}  # resolved above
    if args.also_float32_matmul == main_backend:
        ap.error(f"--also-float32-matmul {args.also_float32_matmul} is the main backend")
    if args.also_float32_matmul:
        with using_float32_matmul(args.also_float32_matmul):
            fast.detect(ds[test_ids[0]])  # its own kernel plans
    builds_before = _compile_builds()
    rows, fast_s, fast_gf, fast_ok, fast_ok_score = [], [], [], [], []
    exact_s, exact_ok, exact_ok_score, agree, agree_score, agree_r, rescored_s, rescored_ok = [], [], [], [], [], [], [], []
    exact_gf, ref_gf = [], []
    for j, i in enumerate(test_ids):
        s = ds[i]
        det = fast.detect(s)
        fast_s.append(det.seconds)
        fast_gf.append(det.info["gflop"])
        fast_ok.append(detection_success(det, s.positives))
        fast_ok_score.append(detection_success(score_top1_corners(det)[None], s.positives))
        print(f"fast  {s.image_id}: {det.seconds:.2f} s, {det.n_candidates} candidates, {det.info['n_maps']} maps, "
              f"{det.info['n_positions']} positions, {det.info['gflop']:.1f} GFLOP, top-1 correct {fast_ok[-1]}", flush=True)
        if args.also_float32_matmul:
            with using_float32_matmul(args.also_float32_matmul):
                det_m = fast.detect(s)
            alt["s"].append(det_m.seconds)
            alt["same"].append(bool(torch.equal(det_m.rects, det.rects)))
            if alt["same"][-1]:
                alt["diff"].append(float((det_m.scores - det.scores).abs().max()))
            print(f"fast ({args.also_float32_matmul}) {s.image_id}: {det_m.seconds:.2f} s, same top-5 {alt['same'][-1]}", flush=True)
        if fast_other is not None:
            det_o = _detect_variant(fast_other, s, det, other)
            # the first detector's top-k rescored by the other: how far the precision moves a score
            top_o, _ = fast_other.score_candidates(*_channels(fast_other, s), det.rects.to(fast_other.dtype))
            if fast_other.size_prior is not None:
                top_o = top_o + fast_other.size_prior(det.rects).to(top_o)
            other_diff.append(float((top_o - det.scores.to(top_o)).abs().max()))
            print(f"{fast_other.precision} {s.image_id}: {det_o.seconds:.2f} s, top-1 correct {other['ok'][-1]}, same top-1 {other['same'][-1]}, "
                  f"top-{det.rects.shape[0]} scores within {other_diff[-1]:.1e}", flush=True)
        if fast_coarse is not None:
            det_c = _detect_variant(fast_coarse, s, det, coarse)
        band_cells = ["", "", ""]
        if fast_band is not None:
            det_b = _detect_variant(fast_band, s, det, band)
            band_cells = [f"{det_b.seconds:.2f}", band['ok'][-1], ""]
            print(f"band  {s.image_id}: {det_b.seconds:.2f} s, {det_b.info['n_positions']} positions, top-1 correct {band['ok'][-1]}, "
                  f"same top-1 as fast {band['same'][-1]}", flush=True)
        row = [s.image_id, det.n_candidates, det.info["n_positions"], f"{det.info['gflop']:.1f}", f"{det.seconds:.2f}", "", "", "", fast_ok[-1], "",
               *band_cells]
        if j in exact_js:
            ref = exact.detect(s)
            exact_s.append(ref.seconds)
            exact_gf.append(ref.info["gflop"])
            exact_ok.append(detection_success(ref, s.positives))
            exact_ok_score.append(detection_success(score_top1_corners(ref)[None], s.positives))
            agree.append(_agree(det.corners[0], ref.corners[0]))
            agree_score.append(_agree(score_top1_corners(det), score_top1_corners(ref)))
            if fast_coarse is not None:
                coarse['agree'].append(_agree(det_c.corners[0], ref.corners[0]))
            if fast_other is not None:
                other['agree'].append(_agree(det_o.corners[0], ref.corners[0]))
            if fast_rescored is not None:
                det_r = fast_rescored.detect(s)
                rescored_s.append(det_r.seconds)
                agree_r.append(_agree(det_r.corners[0], ref.corners[0]))
                rescored_ok.append(detection_success(det_r, s.positives))
            print(f"exact {s.image_id}: {ref.seconds:.1f} s ({ref.seconds / det.seconds:.0f}x the fast one), top-1 agree {agree[-1]} "
                  f"(by score alone {agree_score[-1]}), exact top-1 correct {exact_ok[-1]}", flush=True)
            row[5:10] = [f"{ref.seconds:.1f}", f"{ref.seconds / det.seconds:.0f}x", agree[-1], fast_ok[-1], exact_ok[-1]]
            if args.also_float32_matmul:
                with using_float32_matmul(args.also_float32_matmul):
                    ref_m = exact.detect(s)
                alt["exact_s"].append(ref_m.seconds)
                alt["exact_same"].append(bool(torch.equal(ref_m.rects, ref.rects)))
                print(f"exact ({args.also_float32_matmul}) {s.image_id}: {ref_m.seconds:.1f} s, same top-5 {alt['exact_same'][-1]}", flush=True)
            if exact_ref is not None:
                alone = exact_ref.detect(s)
                ref_s.append(alone.seconds)
                ref_gf.append(alone.info["gflop"])
                ref_same.append(bool(torch.equal(alone.rects, ref.rects)))
                ref_diff.append(float((alone.scores - ref.scores).abs().max()))
                row.append(f"{alone.seconds:.1f}")
                print(f"exact per-candidate {s.image_id}: {alone.seconds:.1f} s ({alone.seconds / ref.seconds:.2f}x the shared crops'), "
                      f"same top-5 {ref_same[-1]}, top-5 scores within {ref_diff[-1]:.1e}", flush=True)
            if fast_band is not None:
                band['agree'].append(_agree(det_b.corners[0], ref.corners[0]))
                row[12] = band['agree'][-1]
        rows.append(row)
    builds_timed = _compile_builds() - builds_before  # both detectors' (the exact one compiles with DLSR_COMPILE=1)
    mean_fast = sum(fast_s) / len(fast_s)
    mean_gf = sum(fast_gf) / len(fast_gf)
    top1 = f"consensus over the best {args.consensus}" if args.consensus else "highest score"
    summary = [
        f"- model: {cfg.learner}-{cfg.coder}, K = {cfg.n_components}, {args.split}-wise fold {args.fold} of 5 (as in Table 2): trained on its "
        f"{len(train_img)} training images only ({n_labelled} labelled rectangles, with {cfg.random_negatives} random, "
        f"{args.hard_negatives} mined and {args.detector_negatives} detector-mined non-grasps per image: {n_train} crops before mining) in {train_s:.0f} s; "
        f"tested on its first {len(test_ids)} held-out images"
        + (f"; every patch normalized on its own (`patch_norm: {cfg.patch_norm}`, eps {cfg.patch_norm_eps:g})" if cfg.patch_norm != "none" else ""),
        f"- grid: stride {grid['stride']} px, sizes {list(grid['sizes'])}, angles {list(grid['angles_deg'])} deg"
        + (f"; learned sizes (`learned_sizes=True`, both detectors): only the {int((kwargs['size_prior'].counts > 0).sum())} of "
           f"{len(grid['sizes']) ** 2} (w, h) pairs that some training grasp of the fold has" if args.learned_sizes else ""),
        "- ranking: SVM score" + (f" + {args.size_prior:g} x the (w, h) log prior of the training grasps" if args.size_prior else " alone")
        + f"; top-1 by {top1}",
        f"- matmul throughput: float32 (8192, 288) @ (288, {k_out}): **{gflops:.1f} GFLOP/s** (the detectors' float32 backend, "
        f"`{backend}`, `dlsr_torch._linalg`" + (f"; torch.mm {gflops_mm:.1f}" if backend != "aten" else "") + "); bfloat16 "
        f"(8192, 864) @ (864, {k_out + (-k_out % 32)}), the bf16x3 shape: **{gflops_bf16:.1f} GFLOP/s**; bfloat16 "
        f"(8192, 288) @ (288, {k_out + (-k_out % 32)}), the bf16 shape: **{gflops_bf16_1:.1f} GFLOP/s**",
        f"- fast detector (precision {fast.precision}, compiled coder {fast.compile}; timed after `warm_up()` and one untimed warm-up detection; "
        f"torch.compile builds during the timed detections: {builds_timed}): **{mean_fast:.2f} s per image**, {mean_gf:.1f} GFLOP per image "
        f"(= {mean_gf / gflops:.2f} s at the float32 matmul rate"
        + _bf16_floor(fast.precision, mean_gf, gflops_bf16, gflops_bf16_1)
        + f") over {len(fast_s)} images; top-1 correct on {_pct(fast_ok)} (by highest score: {_pct(fast_ok_score)})",
    ]
    if other['s']:
        summary.append(
            f"- fast with `precision={fast_other.precision}` on the same images: **{sum(other['s']) / len(other['s']):.2f} s per image** "
            f"({sum(other['s']) / sum(fast_s):.2f}x the {fast.precision} detector's; {sum(other['gf']) / len(other['gf']):.1f} GFLOP per image"
            + _bf16_floor(fast_other.precision, sum(other['gf']) / len(other['gf']), gflops_bf16, gflops_bf16_1) + "); "
            f"top-1 correct on {_pct(other['ok'])}; same top-1 as the {fast.precision} detector (rectangle metric) on {_pct(other['same'])}; "
            f"its scores of the {fast.precision} detector's top-5 within {max(other_diff):.1e} of them"
            + (f"; top-1 agreement with the exact detector {_pct(other['agree'])}, "
               f"{sum(exact_s) / sum(other['s'][j] for j in exact_js):.0f}x faster than it on its images" if other['agree'] else "")
        )
    if alt["s"]:
        b = args.also_float32_matmul
        summary.append(
            f"- float32 products through `{b}` instead of `{main_backend}` (`--also-float32-matmul {b}`, same detectors, same images, "
            f"each right after the main detection): fast **{sum(alt['s']) / len(alt['s']):.2f} s per image** "
            f"({sum(alt['s']) / sum(fast_s):.2f}x the `{main_backend}` time), the same top-5 rectangles on {_pct(alt['same'])}"
            + (f", scores within {max(alt['diff']):.1e}" if alt["diff"] else "")
            + (f"; exact {sum(alt['exact_s']) / len(alt['exact_s']):.1f} s per image ({sum(alt['exact_s']) / sum(exact_s):.2f}x), the same top-5 "
               f"on {_pct(alt['exact_same'])}; fast vs exact with `{b}` both: "
               f"{sum(alt['exact_s']) / sum(alt['s'][j] for j in exact_js):.0f}x" if alt["exact_s"] else "")
        )
    if coarse['s']:
        summary.append(
            f"- fast with `min_spacing={args.min_spacing:g}` (an approximation: on lattices finer than {args.min_spacing:g} px, only "
            f"every m-th position along each axis is coded and stands for its m x m cell): {sum(coarse['s']) / len(coarse['s']):.2f} s per image; "
            f"top-1 correct on {_pct(coarse['ok'])}; same top-1 as the fast detector (rectangle metric) on {_pct(coarse['same'])}"
            + (f"; top-1 agreement with the exact detector {_pct(coarse['agree'])}" if coarse['agree'] else "")
        )
    if band['s']:
        summary.append(
            f"- fast with `exact_band=True` (patches on the edge of a candidate's padding band coded with the band masked, as "
            f"the exact crop masks it; the scores then differ from the exact pipeline's by centre snapping alone): "
            f"{sum(band['s']) / len(band['s']):.2f} s per image ({sum(band['s']) / sum(fast_s[: len(band['s'])]):.1f}x the fast detector's), "
            f"{sum(band['gf']) / len(band['gf']):.1f} GFLOP per image; top-1 correct on {_pct(band['ok'])}; same top-1 as the fast "
            f"detector on {_pct(band['same'])}"
            + (f"; top-1 agreement with the exact detector {_pct(band['agree'])}" if band['agree'] else "")
        )
    if exact_s:
        mean_exact = sum(exact_s) / len(exact_s)
        ratio = mean_exact / (sum(fast_s[j] for j in exact_js) / len(exact_s))
        which = f"the first {n_exact}" if not args.exact_from else f"images {args.exact_from + 1}-{args.exact_from + n_exact}"
        summary += [
            f"- exact detector (compiled batched coders {exact.compile}, `DLSR_COMPILE`; timed after `warm_up()`): "
            f"**{mean_exact:.1f} s per image** over {which} of these images, {sum(exact_gf) / len(exact_gf):.1f} GFLOP "
            f"per image (its patch codes' ZCA and atom products, 2 P (P + K) each; {sum(exact_gf) / len(exact_gf) / gflops:.2f} s at "
            f"the float32 matmul rate); fast is **{ratio:.0f}x** faster",
            f"- on those {len(exact_s)} images: top-1 correct, fast {_pct([fast_ok[j] for j in exact_js])}, exact {_pct(exact_ok)}; "
            f"by highest score, fast {_pct([fast_ok_score[j] for j in exact_js])}, exact {_pct(exact_ok_score)}",
            f"- top-1 agreement (rectangle metric, fast vs exact): **{_pct(agree)}**; by highest score: {_pct(agree_score)}",
        ]
        if ref_s:
            summary.append(
                f"- the exact detector shares each centre and angle's crops across its (w, h) (`ExactDetector(share_crops=True)`, the "
                f"default); its per-candidate path (`share_crops=False`: every candidate cropped and scored alone, "
                f"`GraspRecognizer.decision_function`) took **{sum(ref_s) / len(ref_s):.1f} s per image** on the same images ({sum(ref_gf) / len(ref_gf):.1f} GFLOP), "
                f"{sum(ref_s) / sum(exact_s):.2f}x the shared path's, with the same top-5 rectangles on {_pct(ref_same)} and "
                f"their scores within {max(ref_diff):.1e}; fast is {sum(ref_s) / sum(fast_s[j] for j in exact_js):.0f}x faster than it"
                + (f" ({fast.precision}), {sum(ref_s) / sum(other['s'][j] for j in exact_js):.0f}x with `precision={fast_other.precision}`"
                   if other['s'] else "")
            )
        if rescored_s:
            summary.append(
                f"- fast + exact re-scoring of its best {args.rescore} (`rescore_top={args.rescore}`): "
                f"{sum(rescored_s) / len(rescored_s):.2f} s per image on the exact images ({sum(exact_s) / sum(rescored_s):.0f}x faster than "
                f"the exact detector), top-1 agreement {_pct(agree_r)}, top-1 correct {_pct(rescored_ok)}"
            )
    print("\n".join(summary))
    table = markdown_table(
        ["image", "candidates", "map positions", "fast GFLOP", "fast s", "exact s", "ratio", "top-1 agree", "fast top-1 correct", "exact top-1 correct",
         "exact-band s", "exact-band top-1 correct", "exact-band agrees with exact"] + (["exact per-candidate s"] if ref_s else []),
        [r + [""] * (14 - len(r)) if ref_s else r for r in rows]
    )
    body = "\n".join(summary) + "\n\n" + table + (
        "\n\nWhere the time goes: the fast detector codes the map positions that some candidate window covers; "
        "positions per map are about (covered area) / (L/24)^2, so the smallest long side (L = 10 px, lattice spacing "
        "0.42 px, ~5.8 positions per image pixel, windows that do not overlap at a 10 px stride) dominates. Per coded "
        "position it runs the folded matmul (K + P outputs for KMT; GFLOP / matmul rate is its floor, 3x the GFLOP in "
        "bfloat16 for bf16x3, 1x for bf16; the GFLOP count what the matmul multiplies: on Cornell samples it leaves the gray channel "
        "out, 7/8 of the conv's depth, since gray is the BT.601 mix of R, G, B, and KMT's norm columns then shrink from "
        "P to 7 p^2; not for a model that standardizes each patch, whose gray channel is standardized on its own), the "
        "patch gather, and the coder's "
        "elementwise steps (distances, square roots, means); "
        "per map, the summed-area tables and the window sums. With bf16x3 the matmul is no longer most of the time. "
        "The exact detector crops each centre and angle once per long side L = max(w, h) (9 squares) and codes their 361 "
        "patches, then, per (w, h), again only the patches its padding band's edge cuts: 14,459 patch codes per centre and "
        "angle, against 81 x 361 = 29,241 when every candidate is cropped alone; the fast detector shares one map across "
        "the (w, h) pairs with the same max(w, h) and across overlapping windows.\n"
    )
    name = section_name(args, combination_label(cfg.learner, cfg.coder), n_exact, fast.precision,
                        None if fast_other is None else fast_other.precision, backend)
    write_section(name, body, dry_run=args.quick or args.dry_run)


def section_name(args: argparse.Namespace, combination: str, n_exact: int, precision: str,
                 other_precision: str | None = None, float32_backend: str = "aten") -> str:
    """The BENCHMARKS.md section a run writes: one per kind of run, so that a run never replaces
    the numbers of a run that measured something else.

    A run without the exact detector has no ratio (its own section, so the last ratio stays); a
    combination other than NKM-N, a fold other than image-wise fold 0, a matmul path other than
    bf16x3 (float32 on a CPU without AMX), float32 products through oneDNN
    (:mod:`dlsr_torch._linalg`: both detectors' speeds change), a patch norm, learned sizes, a
    second precision and the per-candidate exact reference each add to the name.
    """
    name = SECTION if n_exact else "detection: fast detector alone"
    if args.config != "nkm_n":
        name += f", {combination}"
    if (args.split, args.fold) != ("image", 0):
        name += f", {args.split}-wise fold {args.fold}"
    if precision != "bf16x3":
        name += f", {precision} matmul"
    if float32_backend == "onednn":
        name += ", oneDNN float32"
    name += patch_norm_suffix(args.patch_norm)
    if args.learned_sizes:
        name += ", learned sizes"
    if other_precision is not None:
        name += f", against {other_precision}"
    if args.exact_reference and n_exact:
        name += ", with the per-candidate exact detector"
    return name


def _record() -> dict[str, list]:
    """Per-image records of a fast variant: seconds, GFLOP, top-1 correct, same top-1 as the
    fast detector, top-1 agreement with the exact detector."""
    return {"s": [], "gf": [], "ok": [], "same": [], "agree": []}


def _detect_variant(variant, sample, base, rec: dict[str, list]):
    """``variant.detect(sample)``, recorded in ``rec`` against the fast detector's ``base``."""
    got = variant.detect(sample)
    rec["s"].append(got.seconds)
    rec["gf"].append(got.info["gflop"])
    rec["ok"].append(detection_success(got, sample.positives))
    rec["same"].append(_agree(got.corners[0], base.corners[0]))
    return got


def _channels(det, sample):
    """The channels and mask ``det.score_candidates`` takes for a dataset sample."""
    from dlsr_torch.channels import rgbd_to_channels

    return rgbd_to_channels(sample.rgb, sample.depth, sample.depth_mask, det.intrinsics, dtype=det.dtype)


def _bf16_floor(precision: str, gflop: float, rate_3p: float, rate_p: float) -> str:
    """The matmul's floor at the bfloat16 rate, for the precisions that multiply in bfloat16."""
    if precision == "bf16x3":
        return f"; bf16x3 runs 3x that in bfloat16: {3 * gflop / rate_3p:.2f} s at the bfloat16 rate"
    if precision == "bf16":
        return f"; bf16 runs it in bfloat16: {gflop / rate_p:.2f} s at the bfloat16 rate"
    return ""


if __name__ == "__main__":
    main()
