"""Per-patch normalization (``patch_norm``: ``"center"``, ``"standardize"``) through the whole
pipeline: the fold is exact on fully valid centred patches, the per-position net and its matmul
path normalize the patches themselves, the fast detector reproduces the exact pipeline next to
holes, and exports that a single conv cannot honour are refused."""

import copy

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch import _compile
from dlsr_torch.coding.natural import Coder
from dlsr_torch.crops import crop_rectangles
from dlsr_torch.detection.fast import FastDetector
from dlsr_torch.detection.folding import folded_affine
from dlsr_torch.detection.scorer import QuadrantScoreNet
from dlsr_torch.errors import ConfigError
from dlsr_torch.patches import extract_patches
from dlsr_torch.pipeline import PipelineConfig

from tests.detection.test_fast import _lattice_squares, image  # noqa: F401 (fixture)
from tests.detection.test_scorer import _block, _reference


def _variant(model, coder=None):
    m = copy.deepcopy(model).double()
    if coder is not None:
        m.features.coder = Coder(coder, n_nonzero_coefs=3, tau=0.1, alpha=0.05)
    return m


def test_config_option(tiny_normed_model, tiny_model, tmp_path):
    from dlsr_torch.io import load_model, save_model

    norm = tiny_normed_model.config.patch_norm
    assert tiny_normed_model.features.standardizer.patch_norm == norm != "none" and tiny_model.features.standardizer.patch_norm == "none"
    with pytest.raises(ConfigError, match="patch_norm must be one of none, center, standardize"):
        PipelineConfig(patch_norm="yes")
    for eps in (0, -1.0, float("nan"), True):
        with pytest.raises(ConfigError, match="patch_norm_eps"):
            PipelineConfig(patch_norm="standardize", patch_norm_eps=eps)
    old = tiny_model.config.to_dict()
    del old["patch_norm"], old["patch_norm_eps"]  # a model saved before the option loads unnormalized
    assert PipelineConfig.from_dict(old).patch_norm == "none"
    save_model(tiny_normed_model, tmp_path / "m")
    back = load_model(tmp_path / "m")
    assert back.config.patch_norm == norm and back.features.standardizer.patch_norm == norm
    crops = torch.randn(3, 8, 24, 24, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(3, 24, 24, dtype=torch.bool)
    mask[0, :5] = False
    assert torch.equal(back.decision_function(crops, mask), tiny_normed_model.decision_function(crops, mask))


def test_fold_is_exact_on_fully_valid_patches_only(tiny_normed_model, tiny_dataset):
    from dlsr_torch.pipeline import rectangle_crops

    if tiny_normed_model.config.patch_norm == "standardize":
        pytest.skip("a standardized patch is not an affine map of the patch")
    feats = _variant(tiny_normed_model).features
    s = tiny_dataset[5]
    crops, mask = rectangle_crops(s, s.positives)
    crops = crops.double()
    mask[:, 10:14, 3:9] = False  # partial patches besides the padding band
    w, m = feats.patches(crops, mask)
    x, _ = extract_patches(crops, mask, 6)
    a, b = folded_affine(feats)
    y = x @ a + b
    full = m.all(dim=-1)
    assert full.any() and (~full & m.any(dim=-1)).any()
    torch.testing.assert_close(y[full], w[full], rtol=0, atol=1e-9)
    # where entries are masked, the plain fold is not the pipeline's map (the net corrects it)
    filled = torch.where(m, x, feats.standardizer.mean_features().double())
    assert ((filled @ a + b)[~full & m.any(dim=-1)] - w[~full & m.any(dim=-1)]).abs().max() > 1e-3


@pytest.mark.parametrize("coder", [None, "st", "omp", "mlars"])  # None: natural KMT
def test_net_equals_centred_pipeline_per_position(tiny_normed_model, coder):
    model = _variant(tiny_normed_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    assert net.patch_norm == model.config.patch_norm
    x, valid = _block(model)  # holes everywhere, and patches with no valid sample
    got = net(x, valid)
    ref = _reference(model, x, valid)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-7 * ref.abs().max().item())
    # the normalization matters: the plain folded conv is wrong on these patches
    net.patch_norm = "none"
    assert (net(x, valid) - ref).abs().max() > 1e-3 * ref.abs().max()


@pytest.mark.parametrize("coder", [None, "st", "omp"])  # the matmul path's coders
def test_matmul_path_rebuilds_the_partial_patches(tiny_normed_model, coder):
    model = _variant(tiny_normed_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    x, valid = _block(model, height=20, width=23)
    valid[0, :, :11, :13] = True  # fully valid patches too, beside the partial ones
    x, v = x[:1], valid[:1].double()
    conv = net(x, v)[0]  # (4, 15, 18)
    scale = conv.abs().max().item()
    g = torch.Generator().manual_seed(3)
    pick = torch.randperm(15 * 18, generator=g)[:61]
    rows, cols = pick // 18, pick % 18
    full = F.avg_pool2d(v, 6, stride=1)[0, 0][rows, cols] == 1
    assert 5 <= int(full.sum()) < len(rows)
    got = net.score_positions(x, v, rows, cols, chunk=10)  # partial rows in several chunks
    torch.testing.assert_close(got, conv[:, rows, cols].T, rtol=0, atol=1e-9 * scale)
    # turned patches: the turned block's centred scores
    h, p = 20, net.patch_size
    both = net.score_positions(x, v, rows, cols, turned=True, chunk=16)
    xt, vt = x.flip(2).transpose(2, 3).contiguous(), v.flip(2).transpose(2, 3).contiguous()
    torch.testing.assert_close(both[:, 4:], net(xt, vt)[0][:, cols, h - p - rows].T, rtol=0, atol=1e-9 * scale)
    # float32 and bf16x3: within the plain paths' bounds (tests/detection/test_scorer.py)
    net32 = QuadrantScoreNet.from_recognizer(_variant(tiny_normed_model, coder).float(), torch.float32)
    for precision, bound in (("float32", 1e-3), ("bf16x3", 1e-2)):
        out = net32.score_positions(x.float(), v.float(), rows, cols, precision=precision).double()
        assert (out - conv[:, rows, cols].T).abs().max().item() < bound * scale


def test_fast_detector_equals_exact_next_to_holes(tiny_normed_model, image):  # noqa: F811
    model = _variant(tiny_normed_model)
    _, ch, mk, box = image
    mk = mk.clone()
    mk[:, 100:140, 150:200] = False  # a hole
    rects = torch.cat([_lattice_squares((130, 80, 220, 160), 30.0, 0.5, 10, 3), _lattice_squares(box, 40.0, -1.0, 10, 1),
                       _lattice_squares((0, 0, 40, 240), 48.0, 0.0, 10, 4)])
    crops, cm = crop_rectangles(ch, mk, rects, size=24)
    assert (~cm).any(dim=(1, 2)).float().mean() > 0.3
    scores, _ = FastDetector(model, dtype=torch.float64).score_candidates(ch, mk, rects)
    torch.testing.assert_close(scores, model.decision_function(crops, cm), rtol=0, atol=1e-4)


def test_single_conv_exports_are_refused(tiny_normed_model, tmp_path):
    from dlsr_torch.export import save_safetensors, to_conv2d, torchvision_model

    for export in (lambda: to_conv2d(tiny_normed_model), lambda: save_safetensors(tiny_normed_model, tmp_path / "a.safetensors"),
                   lambda: torchvision_model(tiny_normed_model)):
        with pytest.raises(ConfigError, match="patch_norm"):
            export()


def test_compiled_rows_equal_eager(tiny_normed_model):
    from dlsr_torch.detection import scorer

    if "failed" in _compile._COMPILE_STATE:
        pytest.skip(f"torch.compile failed earlier in this process: {_compile._COMPILE_STATE['failed']}")
    net = QuadrantScoreNet.from_recognizer(tiny_normed_model, torch.float32)
    x, valid = _block(tiny_normed_model, torch.float32, height=20, width=23)
    x, v = x[:1], valid[:1].float()
    g = torch.Generator().manual_seed(5)
    pick = torch.randperm(15 * 18, generator=g)[:150]
    rows, cols = pick // 18, pick % 18
    ref = QuadrantScoreNet.from_recognizer(_variant(tiny_normed_model), torch.float64)(x.double(), v.double())[0][:, rows, cols].T
    scale = float(ref.abs().max())
    # float32: the sums reordered (as the compiled coder); bf16x3: its output is rounded to
    # bfloat16, so compiled and eager rows may round apart; both within that path's bound
    for precision, bound in (("float32", 1e-3), ("bf16x3", 1e-2)):
        eager = net.score_positions(x, v, rows, cols, precision=precision, chunk=64)
        got = net.score_positions(x, v, rows, cols, precision=precision, chunk=64, compiled=True)
        assert "failed" not in _compile._COMPILE_STATE, _compile._COMPILE_STATE.get("failed")
        assert (got.double() - ref).abs().max().item() < bound * scale and (eager.double() - ref).abs().max().item() < bound * scale
        if precision == "float32":
            assert (got - eager).abs().max().item() < 5e-4 * scale


@pytest.mark.parametrize("split", [0, 1, 3])  # bfloat16 terms: none, bf16's hi, bf16x3's [hi, hi, lo]
def test_standardized_rows_equal_normalized_rows_on_full_patches(split):
    """The fast rows of fully valid patches (gathered rows, no mask) are the masked rows'."""
    from dlsr_torch.detection.scorer import normalized_rows, standardized_rows

    g = torch.Generator().manual_seed(0)
    h, w, c, p = 9, 11, 3, 4
    xs = torch.randn(h * w, c, generator=g, dtype=torch.float64) * torch.tensor([1.0, 5.0, 0.01], dtype=torch.float64)
    vs = torch.ones(h * w, dtype=torch.float64)
    base = torch.tensor([0, 5, 3 * w + 2, (h - p) * w + (w - p)])
    offsets = (torch.arange(p)[:, None] * w + torch.arange(p)[None, :]).reshape(-1)
    inv_var = torch.tensor([1.0, 0.04, 1e4], dtype=torch.float64)
    dt = torch.float32 if split else torch.float64  # bfloat16 rows are split from float32
    ref = normalized_rows(xs.to(dt), vs.to(dt), base, offsets, inv_var.to(dt), 0.1, True, split)
    rows = xs[base[:, None] + offsets[None, :]].reshape(len(base), -1).to(dt)  # the slab gather's rows
    got = standardized_rows(rows, inv_var.to(dt), 0.1, split)
    assert got.shape == ref.shape == (len(base), max(split, 1) * p * p * c) and got.dtype == ref.dtype
    if split == 3:  # hi + lo carries the value; the two roundings may split it apart by an ulp of hi
        def value(r):
            r = r.float().reshape(len(base), p * p, 3, c)
            return r[:, :, 0] + r[:, :, 2]
        torch.testing.assert_close(value(got), value(ref), rtol=0, atol=1e-6)
    elif split == 1:  # hi alone: the two float32 values may round to neighbouring bfloat16s
        assert got.dtype == torch.bfloat16
        torch.testing.assert_close(got.float(), ref.float(), rtol=2.0**-7, atol=1e-6)
    else:
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    # a hole: the masked rows differ, which is why score_positions rebuilds partial patches
    vs[base[1] + 1] = 0.0
    assert not torch.allclose(normalized_rows(xs, vs, base, offsets, inv_var, 0.1, True, False)[1],
                              standardized_rows(xs[base[:, None] + offsets[None, :]].reshape(len(base), -1), inv_var, 0.1, False)[1])


def test_exact_band_equals_exact_with_patch_norm(tiny_normed_model, image):  # noqa: F811
    """The band's masked entries leave the patch statistics as the exact crop's mask does."""
    from tests.detection.test_fast import _lattice_bands

    model = _variant(tiny_normed_model)
    _, ch, mk, box = image
    rects = torch.cat([_lattice_bands(box, 40.0, 0.3, 9, 0), _lattice_bands(box, 60.0, -1.0, 9, 1)])
    crops, cm = crop_rectangles(ch, mk, rects, size=24)
    scores, _ = FastDetector(model, dtype=torch.float64, exact_band=True).score_candidates(ch, mk, rects)
    torch.testing.assert_close(scores, model.decision_function(crops, cm), rtol=0, atol=1e-4)


@pytest.mark.parametrize("coder", [None, "st"])
def test_entry_mask_with_patch_norm(tiny_normed_model, coder):
    """Dropped entries are left out of the patch statistics (the rebuilt rows), in float64,
    float32 and bf16x3."""
    from tests.detection.test_scorer import check_entry_mask

    check_entry_mask(tiny_normed_model, coder)
