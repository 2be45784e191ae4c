"""The pipeline, the coders and both detectors on another device: the CPU's numbers.

They run on the device ``DLSR_TEST_DEVICE`` names (``cuda``, ``cuda:1``; ``cpu`` runs them
against the CPU itself, which checks the tests), else on ``cuda`` where one is available, and skip
otherwise: ``DLSR_TEST_DEVICE=cuda python -m pytest tests/detection/test_devices.py``.

A model moved with ``.to(device)`` computes there; inputs (a dataset's CPU samples) are moved to
it by the detectors, and each result lives on the model's device.
"""

from __future__ import annotations

import copy
import os

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch.coding import kmeans_triangle, lasso_lars, masked_lasso_lars, masked_omp, omp, soft_threshold, unrolled_omp
from dlsr_torch.detection.exact import ExactDetector
from dlsr_torch.detection.fast import FastDetector
from dlsr_torch.geometry import centre_to_corners, rectangle_metric_matrix
from dlsr_torch.pipeline import GraspRecognizer, labelled_crops

from tests.detection.conftest import COARSE, TINY


def _device() -> torch.device | None:
    name = os.environ.get("DLSR_TEST_DEVICE", "").strip()
    if name:
        return torch.device(name)
    return torch.device("cuda") if torch.cuda.is_available() else None


DEVICE = _device()
pytestmark = pytest.mark.skipif(DEVICE is None, reason="no CUDA device (DLSR_TEST_DEVICE names another one)")


def _on_device(t: torch.Tensor) -> bool:
    return t.device.type == DEVICE.type


@pytest.fixture(scope="module")
def moved(tiny_model):
    """The tiny recognizer, fitted on the CPU, moved to the device."""
    return copy.deepcopy(tiny_model).to(DEVICE)


def test_moved_model_scores_like_the_cpu(tiny_model, moved, tiny_dataset):
    crops, mask, labels, _ = labelled_crops(tiny_dataset[i] for i in (4, 5))
    ref = tiny_model.decision_function(crops, mask)
    got = moved.decision_function(crops.to(DEVICE), mask.to(DEVICE))
    assert _on_device(got) and got.shape == ref.shape
    torch.testing.assert_close(got.cpu(), ref, rtol=0, atol=1e-4 * ref.abs().max().item())
    # on its own device's features too
    assert _on_device(moved.features(crops.to(DEVICE), mask.to(DEVICE)))


def test_fit_on_the_device(tiny_model, tiny_dataset):
    crops, mask, labels, _ = labelled_crops(tiny_dataset[i] for i in range(4))
    model = GraspRecognizer(TINY).fit(crops.to(DEVICE), mask.to(DEVICE), labels.to(DEVICE))
    d = model.features.dictionary
    assert _on_device(d) and d.shape == tiny_model.features.dictionary.shape
    torch.testing.assert_close(d.norm(dim=1).cpu(), torch.ones(d.shape[0], dtype=d.dtype), rtol=0, atol=1e-5)
    scores = model.decision_function(crops.to(DEVICE), mask.to(DEVICE))
    assert _on_device(scores) and bool(torch.isfinite(scores).all())
    # the device's random draws differ from the CPU's, so compare what the models do: their
    # training accuracies, within a few rectangles
    acc = ((scores > 0).cpu() == labels).double().mean().item()
    ref = ((tiny_model.decision_function(crops, mask) > 0) == labels).double().mean().item()
    assert acc > 0.5 and abs(acc - ref) < 0.1, (acc, ref)


def test_coders_give_the_cpu_codes():
    g = torch.Generator().manual_seed(0)
    d = F.normalize(torch.randn(24, 72, generator=g, dtype=torch.float64), dim=1)
    x = torch.randn(50, 72, generator=g, dtype=torch.float64)
    mask = torch.rand(50, 72, generator=g) > 0.3
    mask[:5] = True  # some fully observed rows
    coders = {
        "omp": lambda x, d, m: omp(x, d, 5),
        "masked_omp": lambda x, d, m: masked_omp(x, d, 5, m),
        "lasso_lars": lambda x, d, m: lasso_lars(x, d, 0.2),
        "masked_lasso_lars": lambda x, d, m: masked_lasso_lars(x, d, 0.2, m),
        "kmeans_triangle": lambda x, d, m: kmeans_triangle(x, d),
        "soft_threshold": lambda x, d, m: soft_threshold(x, d, 0.3),
    }
    for name, code in coders.items():
        ref = code(x, d, mask)
        got = code(x.to(DEVICE), d.to(DEVICE), mask.to(DEVICE))
        assert _on_device(got), name
        torch.testing.assert_close(got.cpu(), ref, rtol=0, atol=1e-9, msg=name)
    maps = torch.randn(1, 24, 5, 7, generator=g, dtype=torch.float64)
    gram = d @ d.T
    ref = unrolled_omp(maps, gram, 4)
    got = unrolled_omp(maps.to(DEVICE), gram.to(DEVICE), 4)
    assert _on_device(got)
    torch.testing.assert_close(got.cpu(), ref, rtol=0, atol=1e-9)


def test_rectangle_metric_on_the_device():
    g = torch.Generator().manual_seed(1)
    centre = torch.rand(60, 5, generator=g, dtype=torch.float64) * torch.tensor([40, 40, 3, 40, 40.0], dtype=torch.float64)
    c = centre_to_corners(centre + torch.tensor([0, 0, -1.5, 8, 8], dtype=torch.float64))
    ref = rectangle_metric_matrix(c)
    got = rectangle_metric_matrix(c.to(DEVICE))
    assert _on_device(got) and torch.equal(got.cpu(), ref)
    assert torch.equal(rectangle_metric_matrix(c.to(DEVICE), c[:7].to(DEVICE)).cpu(), rectangle_metric_matrix(c, c[:7]))


@pytest.mark.parametrize("detector", [FastDetector, ExactDetector])
def test_detectors_on_the_device_find_the_cpu_rectangles(tiny_model, moved, tiny_dataset, detector):
    # the sample stays on the CPU, as a dataset gives it: the detector moves it to its model
    sample = tiny_dataset[6]
    ref = detector(tiny_model, **COARSE).detect(sample)
    got = detector(moved, **COARSE).detect(sample)
    assert _on_device(got.rects) and _on_device(got.scores)
    assert got.n_candidates == ref.n_candidates and got.info["box"] == ref.info["box"]
    # float32 on two devices: the same rectangles, unless two scores tie within rounding
    scale = ref.scores.abs().max().item()
    torch.testing.assert_close(got.scores.cpu().double(), ref.scores.double(), rtol=0, atol=1e-4 * max(1.0, scale))
    torch.testing.assert_close(got.rects.cpu().double(), ref.rects.double(), rtol=0, atol=1e-6)


def test_bf16_fast_detector_on_the_device_scores_as_float32_on_the_cpu(tiny_model, moved, tiny_dataset):
    """One bfloat16 pass on the device: the CPU's float32 scores to bfloat16 rounding."""
    from dlsr_torch.channels import rgbd_to_channels

    sample = tiny_dataset[6]
    ref = FastDetector(tiny_model, precision="float32", **COARSE)
    rects = ref.detect(sample).rects.float()
    ch, mk = rgbd_to_channels(sample.rgb, sample.depth, sample.depth_mask)
    want, _ = ref.score_candidates(ch, mk, rects)
    det = FastDetector(moved, precision="bf16", **COARSE)
    got, _ = det.score_candidates(ch.to(DEVICE), mk.to(DEVICE), rects.to(DEVICE))
    assert det.precision == "bf16" and _on_device(got)
    assert float((got.cpu() - want).abs().max()) < 3e-2 * max(1.0, want.abs().max().item())


def test_score_rectangles_moves_the_sample(tiny_model, moved, tiny_dataset):
    sample = tiny_dataset[5]
    ref = tiny_model.score_rectangles(sample, sample.positives)
    got = moved.score_rectangles(sample, sample.positives)
    assert moved.device.type == DEVICE.type and _on_device(got)
    torch.testing.assert_close(got.cpu(), ref, rtol=0, atol=1e-4 * ref.abs().max().item())


def test_detection_evaluation_on_the_device(tiny_model, moved, tiny_dataset):
    from dlsr_torch.evaluation.detection import evaluate_detection

    kw = dict(detector="fast", indices=[5, 6, 7], progress=False, **COARSE)
    ref = evaluate_detection(tiny_model, tiny_dataset, **kw)
    got = evaluate_detection(moved, tiny_dataset, **kw)
    assert got["n_images"] == ref["n_images"] == 3
    assert [r["success"] for r in got["per_image"]] == [r["success"] for r in ref["per_image"]]


def test_cli_device_flag(tiny_model, tiny_dataset, tmp_path, capsys):
    """``dlsr-grasp detect`` and ``evaluate --task detection`` with ``--device``: the CPU's
    top-k; ``train --device`` learns there and saves a model that loads on the CPU."""
    import json

    from dlsr_torch.cli import main
    from dlsr_torch.io import load_model, save_model

    save_model(tiny_model, tmp_path / "m")
    root, image = tiny_dataset.root, tiny_dataset[6]
    d = next(p for p in root.rglob(f"pcd{image.image_id}r.png")).parent
    grid = ["--sizes", "20,40", "--angles", "0,90", "--stride", 20, "--size-prior", 0]
    src = ["detect", "--model", tmp_path / "m", "--rgb", d / f"pcd{image.image_id}r.png", "--depth", d / f"pcd{image.image_id}d.tiff",
           "--top-k", 3, *grid]
    tops = []
    for name, dev in (("cpu", "cpu"), ("dev", str(DEVICE))):
        assert main([str(a) for a in [*src, "--out", tmp_path / f"{name}.png", "--json", tmp_path / f"{name}.json", "--device", dev]]) == 0
        tops.append(json.loads((tmp_path / f"{name}.json").read_text())["top_k"])
    torch.testing.assert_close(torch.tensor([t["rect"] for t in tops[1]]), torch.tensor([t["rect"] for t in tops[0]]), rtol=0, atol=1e-6)
    assert [t["score"] for t in tops[0]] == pytest.approx([t["score"] for t in tops[1]], abs=1e-4 * max(1.0, abs(tops[0][0]["score"])))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 12\n  max_train_patches: 5000\n  random_negatives: 3\n")
    assert main([str(a) for a in ["train", "--data", root, "--config", cfg, "--out", tmp_path / "t", "--no-progress", "--device", str(DEVICE),
                                  "--json", tmp_path / "t.json"]]) == 0
    info = json.loads((tmp_path / "t.json").read_text())
    assert info["device"] == str(DEVICE) and info["train_accuracy"] > 0.5
    assert load_model(tmp_path / "t").features.dictionary.device.type == "cpu"
    # with mining (Table 2's detection model): the candidates cut on the CPU, scored on the device
    assert main([str(a) for a in ["train", "--data", root, "--config", cfg, "--out", tmp_path / "h", "--no-progress", "--device", str(DEVICE),
                                  "--hard-negatives", 2, "--json", tmp_path / "h.json"]]) == 0
    mined = json.loads((tmp_path / "h.json").read_text())["hard_negatives"]
    assert mined["per_image"] == 2 and mined["mined"] > 0
    capsys.readouterr()


def test_detector_mining_with_a_model_on_the_device(tiny_model, moved, tiny_dataset):
    """The detector answers on the model's device and the sample's grasps stay on the CPU:
    mining labels its candidates (the rectangle metric) and crops them where the sample is,
    the CPU model's crops."""
    from dlsr_torch.detection.mining import detector_crops

    s = tiny_dataset[0]
    ref = detector_crops(FastDetector(tiny_model, top_k=60, precision="float32", **COARSE), s, negatives=4, positives=3)
    got = detector_crops(FastDetector(moved, top_k=60, precision="float32", **COARSE), s, negatives=4, positives=3)
    assert torch.equal(got[2], ref[2]) and got[3] == ref[3]
    assert got[0].device == got[1].device == got[2].device == s.positives.device
    torch.testing.assert_close(got[0], ref[0], rtol=0, atol=1e-5)


def test_random_mining_with_a_model_on_the_device(tiny_model, moved, tiny_dataset):
    """Hard negative mining from random candidates (train --hard-negatives, the detection CV's
    folds) with a model on the device: the candidates drawn and cut on the CPU, scored and coded
    there; the CPU's mined counts and refitted SVM, the features on the device."""
    from dlsr_torch.detection.mining import fit_with_hard_negatives

    samples = [tiny_dataset[i] for i in (0, 1, 2)]
    crops, mask, labels, _ = labelled_crops(samples)
    ref_model, dev_model = copy.deepcopy(tiny_model), copy.deepcopy(moved)
    ref = fit_with_hard_negatives(ref_model, crops, mask, labels, samples, per_image=3, seed=0)
    got = fit_with_hard_negatives(dev_model, crops.to(DEVICE), mask.to(DEVICE), labels.to(DEVICE), samples, per_image=3, seed=0)
    assert got["mined"] == ref["mined"] and got["n_train"] == ref["n_train"] > labels.numel()
    assert _on_device(got["features"][0]) and _on_device(got["features"][1])
    torch.testing.assert_close(got["features"][1].cpu(), ref["features"][1])
    coef = ref_model.svm.coef_
    torch.testing.assert_close(dev_model.svm.coef_.cpu(), coef, rtol=0, atol=1e-3 * coef.abs().max().item())
