"""The fast detector's per-position model in ONNX: onnxruntime reproduces PyTorch for ST, KMT and
unrolled OMP, on the very blocks the detector scores (synthetic scenes, and real Cornell images
when ../shared/cornell is there); the whole detector runs with the graph in place of its
scorer; LARS and the masked coders are refused by name."""

import math
import warnings

import pytest
import torch

from dlsr_torch.data import CornellDataset
from dlsr_torch.detection.fast import FastDetector
from dlsr_torch.detection.scorer import QuadrantScoreNet
from dlsr_torch.errors import ConfigError, DataFormatError, NotFittedError
from dlsr_torch.export import OnnxScorer, export_onnx
from dlsr_torch.pipeline import GraspRecognizer

from tests.export.conftest import TINY, variant

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

GRID = {"stride": 20, "sizes": (20, 40, 60), "angles_deg": (0, 45, 90, 135), "block": 32, "band": 32}


class _Enough(Exception):
    """Stops a detection once enough blocks are captured."""


def _blocks(detector, sample, n=8):
    """The (samples, valid, PyTorch scores) of the first ``n`` bands the detector scores
    (its scorer's ``forward``, the graph that is exported, run on each block it codes)."""
    seen = []
    scorer = detector.scorer
    inner = scorer.score_positions

    def record(x, valid, *positions, **kwargs):
        seen.append((x.clone(), valid.clone(), scorer(x, valid)))
        if len(seen) == n:
            raise _Enough
        return inner(x, valid, *positions, **kwargs)

    scorer.score_positions = record
    try:
        detector.detect(sample)
    except _Enough:
        pass
    finally:
        del scorer.score_positions
    return seen


def _parity(path, blocks, model):
    """onnxruntime against PyTorch float32 on the blocks: the max abs difference at the positions
    that agree to round-off, the share of positions that do not (OMP atom flips), and the
    yardstick, PyTorch's own float32 round-off (max |float32 - float64| of the same net)."""
    scorer = OnnxScorer(path)
    net64 = QuadrantScoreNet.from_recognizer(variant(model), torch.float64)
    worst, rounding, flipped, total = 0.0, 0.0, 0, 0
    for x, valid, ref in blocks:
        got = scorer(x, valid)
        assert got.shape == ref.shape and got.dtype == ref.dtype
        d = (got - ref).abs().amax(dim=1)  # worst quadrant per position
        flip = d > 1e-3 * float(ref.abs().max())  # far above round-off: another atom chosen
        flipped, total = flipped + int(flip.sum()), total + flip.numel()
        worst = max(worst, float(d[~flip].max()) if bool((~flip).any()) else 0.0)
        rounding = max(rounding, float((ref.double() - net64(x.double(), valid)).abs().max()))
    return worst, rounding, flipped / total


def _assert_parity(coder, worst, rounding, flipped):
    # The two backends sum in other orders, so they differ by float32 round-off: about PyTorch's
    # own (float32 vs float64) on these blocks, up to 4.3x it for KMT on the K = 300 benchmark model
    # (its distances sqrt(|y|^2 - 2a + |d|^2) cancel). A wrong graph is off by the scores' size,
    # ~1e4x more. ST and KMT are continuous, so every position agrees; OMP's argmax may pick another
    # atom at a near tie (none on these blocks; 65 of 3.0 M positions on the benchmark's 80 Cornell
    # images, as many as float32 vs float64 in PyTorch: BENCHMARKS.md, "export: ONNX parity").
    assert worst <= 10 * rounding + 1e-7, (worst, rounding)
    assert flipped <= (0.01 if coder == "omp" else 0.0), flipped


@pytest.mark.parametrize("coder", ["kmt", "st", "omp"])
def test_onnxruntime_equals_pytorch_on_detector_blocks(tiny_model, tiny_dataset, tmp_path, coder):
    model = variant(tiny_model, None if coder == "kmt" else coder, torch.float32)
    det = FastDetector(model, **GRID)
    path = export_onnx(det, tmp_path / f"{coder}.onnx")
    blocks = _blocks(det, tiny_dataset[5])
    # bands of GRID's band rows (+ p - 1 samples), as wide as the windows they hold
    assert len(blocks) == 8 and blocks[0][0].shape[:2] == (1, 8) and blocks[0][0].shape[2] <= GRID["band"] + 5
    _assert_parity(coder, *_parity(path, blocks, model))
    # dynamic batch and size: other blocks, batched
    x = torch.cat([b[0][:, :, :20, :25] for b in blocks[:3]])
    v = torch.cat([b[1][:, :, :20, :25] for b in blocks[:3]])
    ref = det.scorer(x, v)
    got = OnnxScorer(path)(x, v)
    assert got.shape == (3, 4, 15, 20)
    _assert_parity(coder, *_parity(path, [(x, v, ref)], model))


def test_patch_normalized_model_exports_with_its_normalization(tiny_normed_model, tiny_dataset, tmp_path):
    """``patch_norm`` models: the graph normalizes each patch itself (per-channel convs and box
    means), and onnxruntime reproduces PyTorch on the detector's blocks."""
    model = variant(tiny_normed_model, None, torch.float32)
    det = FastDetector(model, **GRID)
    path = export_onnx(det, tmp_path / "normed.onnx")
    blocks = _blocks(det, tiny_dataset[5], n=4)
    _assert_parity("kmt", *_parity(path, blocks, model))
    # the graph is not the plain folded conv: that one is wrong on these blocks
    plain = QuadrantScoreNet.from_recognizer(model)
    plain.patch_norm = "none"
    x, v, ref = blocks[0]
    assert float((plain(x, v) - ref).abs().max()) > 1e-3 * float(ref.abs().max())


def test_metadata_and_graph(tiny_model, tmp_path):
    path = export_onnx(tiny_model, tmp_path / "m.onnx")
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["coder"] == '{"name": "kmt"}' and meta["patch_size"] == "6" and meta["crop_size"] == "24"
    assert meta["channel_order"] == '["R", "G", "B", "K", "D", "Nx", "Ny", "Nz"]'
    assert math.isclose(float(meta["quad_bias"]), float(FastDetector(tiny_model).scorer.quad_bias), rel_tol=1e-7)
    assert [i.name for i in proto.graph.input] == ["samples", "valid"] and [o.name for o in proto.graph.output] == ["quadrant_scores"]
    dims = [d.dim_param or d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["B", 8, "H", "W"]
    # the scores' sides are H - p + 1 and W - p + 1, not the inputs' (what a runtime plans buffers from)
    out = [d.dim_param or d.dim_value for d in proto.graph.output[0].type.tensor_type.shape.dim]
    assert out[:2] == ["B", 4] and out[2] not in ("H", "W") and out[3] not in ("H", "W", out[2])


def test_detector_runs_with_the_onnx_graph(tiny_model, tiny_dataset, tmp_path):
    """The exported graph IS the detector's model: swapped in as its scorer, the detector ranks alike."""
    det = FastDetector(tiny_model, top_k=5, precision="float32", **GRID)  # the graph is float32
    ref = det.detect(tiny_dataset[6])
    det.scorer = OnnxScorer(export_onnx(det, tmp_path / "d.onnx"))
    got = det.detect(tiny_dataset[6])
    assert got.n_candidates == ref.n_candidates
    # the graph runs on whole blocks; the detector's own matmul path codes only covered positions
    assert got.info["n_positions"] > ref.info["n_positions"]
    torch.testing.assert_close(got.scores, ref.scores, rtol=0, atol=1e-5 * max(float(ref.scores.abs().max()), 1.0))
    assert torch.equal(got.rects, ref.rects)


def test_float64_detector_exports_float32(tiny_model, tiny_dataset, tmp_path):
    det = FastDetector(variant(tiny_model), dtype=torch.float64, **GRID)
    blocks = _blocks(det, tiny_dataset[5], n=2)
    path = export_onnx(det, tmp_path / "f64.onnx")
    assert det.scorer.weight.dtype == torch.float64  # the detector's own net is untouched
    got = OnnxScorer(path)(*blocks[0][:2])
    ref = blocks[0][2]
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-4 * float(ref.abs().max()))


def test_real_cornell_image(tiny_model, cornell_root, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the subset's NaN rectangles (counted in test_cli)
        ds = CornellDataset(cornell_root)
    for coder in ("kmt", "st"):
        model = variant(tiny_model, None if coder == "kmt" else coder, torch.float32)
        det = FastDetector(model, **GRID)
        blocks = _blocks(det, ds[0], n=6)
        _assert_parity(coder, *_parity(export_onnx(det, tmp_path / f"{coder}.onnx"), blocks, model))


@pytest.mark.parametrize("coder", ["lars", "mlars", "momp"])
def test_iterative_coders_are_refused(tiny_model, tmp_path, coder):
    model = variant(tiny_model, coder, torch.float32)
    for obj in (model, FastDetector(model)):
        with pytest.raises(ConfigError, match=f"coder '{coder}' is not exportable to ONNX.*exportable coders: st, kmt, omp"):
            export_onnx(obj, tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()


def test_errors(tmp_path):
    with pytest.raises(NotFittedError, match="not fitted"):
        export_onnx(GraspRecognizer(TINY), tmp_path / "x.onnx")
    with pytest.raises(TypeError, match="GraspRecognizer, a FastDetector or a QuadrantScoreNet"):
        export_onnx(torch.nn.Linear(2, 2), tmp_path / "x.onnx")
    with pytest.raises(DataFormatError, match="not found"):
        OnnxScorer(tmp_path / "absent.onnx")
