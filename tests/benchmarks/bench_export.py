"""Benchmark: ONNX parity of the fast detector's model on the real Cornell images.

A recognizer is trained on the labelled rectangles of all 80 images of ``../shared/cornell``
(NKM dictionary, K = 300); the SVM is then refit for each exportable coder on that coder's
features (KMT = NKM's natural coder, ST with τ = 0.5, OMP with γ = 5). For every coder, the
detector's :class:`~dlsr_torch.detection.scorer.QuadrantScoreNet` is exported with
:func:`dlsr_torch.export.export_onnx` and, on ``--images`` images:

* **blocks**: every block of lattice samples the detector scores is fed to both PyTorch
  (float32) and onnxruntime (CPU); the max abs difference of the quadrant score maps is reported
  beside the max |score| and beside PyTorch's own float32 round-off (max |float32 - float64| of
  the same net, on the first ``--rounding-blocks`` blocks of each image), the yardstick;
* **candidates**: on every ``--candidate-every``-th image the detector runs again with the ONNX
  graph as its scorer (:class:`~dlsr_torch.export.OnnxScorer`); the max abs difference of all
  candidate scores and whether the top-1 rectangle is the same.

    python tests/benchmarks/bench_export.py            # full run (80 images), writes BENCHMARKS.md
    python tests/benchmarks/bench_export.py --quick    # K = 32, 3 images; prints only
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.coding.natural import Coder  # noqa: E402
from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.fast import FastDetector  # noqa: E402
from dlsr_torch.detection.scorer import QuadrantScoreNet  # noqa: E402
from dlsr_torch.export import OnnxScorer, export_onnx  # noqa: E402
from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig, labelled_crops  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402

SECTION = "export: ONNX parity"
#: the coders of the export, with the hyper-parameters measured (τ = 0.5: Trottier et al.'s ST)
CODERS = {"kmt": Coder("kmt"), "st": Coder("st", tau=0.5), "omp": Coder("omp", n_nonzero_coefs=5)}


class _Probe(torch.nn.Module):
    """Runs the PyTorch net and records, on every block, onnxruntime's difference from it and
    float64's (PyTorch's own float32 round-off), per position (worst quadrant)."""

    #: a position "differs" when some quadrant score is off by more than this share of the
    #: coder's max |score| over all blocks: far above float32 round-off, the size of an OMP atom flip
    FLIP = 1e-3

    def __init__(self, net: QuadrantScoreNet, onnx: OnnxScorer, net64: QuadrantScoreNet):
        super().__init__()
        self.net, self.onnx, self.net64 = net, onnx, net64
        self.quad_bias = net.quad_bias
        self.d_onnx: list[torch.Tensor] = []
        self.d_f64: list[torch.Tensor] = []
        self.scale, self.n_blocks = 0.0, 0

    def flops(self, n: int) -> float:
        return self.net.flops(n)

    def forward(self, samples, valid):
        ref = self.net(samples, valid)
        self.d_onnx.append((self.onnx(samples, valid) - ref).abs().amax(dim=1).flatten().float())
        self.d_f64.append((ref.double() - self.net64(samples.double(), valid)).abs().amax(dim=1).flatten().float())
        self.scale = max(self.scale, float(ref.abs().max()))
        self.n_blocks += 1
        return ref

    def summary(self) -> dict:
        d_onnx, d_f64 = torch.cat(self.d_onnx), torch.cat(self.d_f64)
        thr = self.FLIP * self.scale
        return {"onnx": float(d_onnx.max()), "f64": float(d_f64.max()), "n": d_onnx.numel(),
                "onnx_flips": int((d_onnx > thr).sum()), "f64_flips": int((d_f64 > thr).sum()),
                "onnx_kept": float(d_onnx[d_onnx <= thr].max()), "f64_kept": float(d_f64[d_f64 <= thr].max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="K = 32 and 3 images; prints only")
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--images", type=int, default=80, help="images detected per coder")
    ap.add_argument("--candidate-every", type=int, default=8, help="run the detector with the ONNX scorer on every n-th image")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    import onnxruntime

    ds = CornellDataset(args.root)
    k = 32 if args.quick else 300
    n_images = min(3 if args.quick else args.images, len(ds))
    # one map per image (L = 60, rotated 45 deg, so the samples are bilinear mixes): parity is a
    # property of the per-block graph, and the real image content reaches it through every block
    # of the map; 80 images x 3 coders must fit in an hour of a shared 2-core machine
    grid = {"stride": 20, "sizes": (60,), "angles_deg": (45,)}
    t = time.perf_counter()
    crops, mask, labels, _ = labelled_crops(ds[i] for i in range(len(ds)))
    base = GraspRecognizer(PipelineConfig(learner="nkm", coder="n", n_components=k, max_train_patches=50_000 if args.quick else 200_000))
    base.features.fit(crops, mask)
    print(f"dictionary K = {k} on {crops.shape[0]} rectangles of {len(ds)} images in {time.perf_counter() - t:.1f} s", flush=True)
    ids = [round(i * (len(ds) - 1) / max(n_images - 1, 1)) for i in range(n_images)]
    rows = []
    tmp = Path(tempfile.mkdtemp())
    for name, coder in CODERS.items():
        model = GraspRecognizer(base.config)
        model.features.load_state_dict(base.features.state_dict())
        model.features.coder = coder
        model.fit_head(model.features(crops, mask), labels)
        det = FastDetector(model, top_k=1, **grid)
        path = export_onnx(det, tmp / f"{name}.onnx")
        net64 = QuadrantScoreNet.from_recognizer(copy.deepcopy(model).double(), torch.float64)
        probe = _Probe(det.scorer, OnnxScorer(path), net64)
        onnx_det = FastDetector(model, top_k=1, **grid)
        onnx_det.scorer = OnnxScorer(path)
        det.scorer = probe
        cand_diff, cand_scale, same_top1, n_cand, n_cand_images = 0.0, 0.0, 0, 0, 0
        t0 = time.perf_counter()
        for j, i in enumerate(ids):
            s = ds[i]
            ref_scores = _candidate_scores(det, s)
            if j % args.candidate_every == 0:
                got_scores = _candidate_scores(onnx_det, s)
                cand_diff = max(cand_diff, float((got_scores - ref_scores).abs().max()))
                cand_scale = max(cand_scale, float(ref_scores.abs().max()))
                same_top1 += int(int(torch.argmax(got_scores)) == int(torch.argmax(ref_scores)))
                n_cand += ref_scores.numel()
                n_cand_images += 1
            print(f"  {name} {s.image_id}: blocks {probe.n_blocks} [{time.perf_counter() - t0:.0f} s]", flush=True)
        r = probe.summary()
        print(f"{name}: blocks {probe.n_blocks}, onnx diff {r['onnx']:.3g} (float32 round-off {r['f64']:.3g}, max |score| "
              f"{probe.scale:.3g}), positions off by > {probe.FLIP:g} x max: onnx {r['onnx_flips']}, float64 {r['f64_flips']} "
              f"of {r['n']}, onnx diff elsewhere {r['onnx_kept']:.3g}; candidates {n_cand}, diff {cand_diff:.3g} (max |score| {cand_scale:.3g}), "
              f"same top-1 {same_top1}/{n_cand_images} [{time.perf_counter() - t0:.0f} s]", flush=True)
        rows.append([f"{name} ({coder.extra_repr()})", probe.n_blocks, f"{r['onnx']:.2e}", f"{r['f64']:.2e}", f"{probe.scale:.3g}",
                     f"{r['onnx_flips']:,} / {r['f64_flips']:,} of {r['n']:,}", f"{r['onnx_kept']:.2e} / {r['f64_kept']:.2e}", f"{n_cand_images}", f"{n_cand:,}", f"{cand_diff:.2e}", f"{cand_scale:.3g}", f"{same_top1}/{n_cand_images}"])
    table = markdown_table(["coder", "blocks", "max abs diff, ONNX vs PyTorch", "PyTorch float32 vs float64", "max abs score",
                            f"positions off by > {_Probe.FLIP:g} x max abs score: ONNX / float64",
                            "max abs diff at the other positions: ONNX / float64",
                            "images (candidates)", "candidates", "max abs diff, candidate scores", "max abs candidate score", "same top-1"], rows)
    body = (
        f"Recognizer: NKM dictionary (K = {k}) on the {crops.shape[0]} labelled rectangles of the {len(ds)} real Cornell images, "
        f"SVM refit per coder. Detector: `FastDetector` float32, grid stride {grid['stride']} px, sizes {list(grid['sizes'])}, "
        f"angles {list(grid['angles_deg'])} deg, on {len(ids)} images. Graph: `export_onnx` (opset 17, TorchScript exporter), "
        f"onnxruntime {onnxruntime.__version__} CPU, float32. Block columns: quadrant score maps of every block the detector "
        f"scored (32x32 positions each), on all {len(ids)} images, against PyTorch float32, and PyTorch float32 against "
        "float64 on the same blocks (the round-off yardstick). Candidate columns: the detector run with the ONNX graph as its scorer "
        f"against PyTorch, on every {args.candidate_every}th image.\n\n"
        + table
        + "\n\nThe PyTorch float32 vs float64 column is the yardstick: PyTorch's own float32 round-off on the same blocks. "
        "Differences of that order are float32 round-off (the two backends sum in other orders; KMT's distances "
        "sqrt(|y|^2 - 2 a + |d|^2) cancel, which amplifies it). A position off by more than a thousandth of the max score "
        "is not round-off: for OMP, a near tie of the argmax picks another atom in the two backends (float64 against "
        "float32 can do the same), which changes that position's code by about an atom's coefficient."
    )
    write_section(SECTION, body, dry_run=args.quick)


def _candidate_scores(det: FastDetector, sample) -> torch.Tensor:
    """All candidate scores of one image (the detector's own grid and region)."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.detection.candidates import candidate_grid
    from dlsr_torch.detection.region import search_region
    from dlsr_torch.geometry import wrap_angle

    region = search_region(sample.depth, sample.depth_mask, rgb=sample.rgb)
    rects = candidate_grid(region, stride=det.stride, sizes=det.sizes, angles_deg=det.angles_deg)
    rects[:, 2] = wrap_angle(rects[:, 2])
    ch, mk = rgbd_to_channels(sample.rgb, sample.depth, sample.depth_mask)
    scores, _ = det.score_candidates(ch, mk, rects)
    return scores


if __name__ == "__main__":
    main()
