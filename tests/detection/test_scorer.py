"""QuadrantScoreNet, the fast detector's per-position model, against the pipeline's own pieces
(standardize, ZCA, the library coder, polarity split, SVM) on every position of a block."""

import copy

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch import _compile
from dlsr_torch.coding import kmeans_triangle
from dlsr_torch.coding.natural import Coder
from dlsr_torch.detection import scorer as scorer_module
from dlsr_torch.detection.fast import FastDetector
from dlsr_torch.detection.folding import svm_quadrant_weights
from dlsr_torch.detection.scorer import EXPORTABLE_CODERS, QuadrantScoreNet, kmeans_triangle_maps, quadrant_scores
from dlsr_torch.errors import ConfigError, DTypeError, NotFittedError, ShapeError
from dlsr_torch.pipeline import GraspRecognizer

from tests.detection.conftest import TINY


def _variant(model, coder=None):
    m = copy.deepcopy(model).double()
    if coder is not None:
        m.features.coder = Coder(coder, n_nonzero_coefs=3, tau=0.1, alpha=0.05)
    return m


def _block(model, dtype=torch.float64, seed=0, height=11, width=13):
    """Raw samples with the standardizer's statistics and a validity map with holes."""
    g = torch.Generator().manual_seed(seed)
    st = model.features.standardizer
    x = torch.randn(2, 8, height, width, generator=g, dtype=torch.float64) * st.std_[None, :, None, None] + st.mean_[None, :, None, None]
    valid = torch.rand(2, 1, height, width, generator=g) > 0.25
    valid[1, :, :7, :7] = False  # some positions see no valid sample at all
    return x.to(dtype), valid


def _reference(model, x, valid):
    """Per position: the pipeline's standardize (masked) + ZCA + coder, polarity split, SVM quadrant weights."""
    feats, p = model.features, model.config.patch_size
    b, c, h, w = x.shape
    rows = F.unfold(x, p).transpose(1, 2).reshape(-1, c * p * p)
    mask = F.unfold(valid.expand(-1, c, -1, -1).double(), p).transpose(1, 2).reshape(-1, c * p * p) > 0.5
    y = feats.whitening.transform(feats.standardizer.transform(rows, mask))
    codes = feats.coder(y, feats.dictionary.double(), mask if feats.coder.uses_mask else None)
    split = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=1)
    qw, _ = svm_quadrant_weights(model)
    s = (split @ qw.T) * mask.any(dim=1, keepdim=True)
    return s.reshape(b, h - p + 1, w - p + 1, 4).permute(0, 3, 1, 2)


@pytest.mark.parametrize("coder", [None, "st", "omp", "lars", "mlars", "momp"])  # None: natural KMT
def test_net_equals_pipeline_per_position(tiny_model, coder):
    model = _variant(tiny_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    x, valid = _block(model)
    got = net(x, valid)
    assert got.shape == (2, 4, 6, 8) and got.dtype == torch.float64
    ref = _reference(model, x, valid)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-7 * ref.abs().max().item())
    assert bool((got[1, :, :2, :2] == 0).all())  # no valid sample under these patches
    assert net.exportable == ((coder or "kmt") in EXPORTABLE_CODERS)
    # float validity (the ONNX input) and bool validity agree; invalid samples may hold anything
    junk = torch.where(valid, x, torch.full_like(x, 1e6))
    torch.testing.assert_close(net(junk, valid.double()), got, rtol=0, atol=0)


def test_fast_detector_uses_the_net(tiny_model):
    det = FastDetector(tiny_model)
    assert isinstance(det.scorer, QuadrantScoreNet)
    assert "scorer.weight" in det.state_dict() and "coder=kmt" in repr(det.scorer)
    ref = QuadrantScoreNet.from_recognizer(tiny_model)
    x, valid = _block(tiny_model, torch.float32)
    torch.testing.assert_close(det.scorer(x, valid), ref(x, valid), rtol=0, atol=0)
    assert det.scorer.flops(100) > 2 * 288 * 16 * 100


def test_kmeans_triangle_maps_equal_the_coder():
    g = torch.Generator().manual_seed(0)
    d = F.normalize(torch.randn(7, 12, generator=g, dtype=torch.float64), dim=1)
    y = torch.randn(2, 12, 3, 4, generator=g, dtype=torch.float64)
    corr = torch.einsum("kp,bphw->bkhw", d, y)
    got = kmeans_triangle_maps(corr, y.square().sum(dim=1, keepdim=True), d.square().sum(dim=1))
    ref = kmeans_triangle(y.permute(0, 2, 3, 1).reshape(-1, 12), d).reshape(2, 3, 4, 7).permute(0, 3, 1, 2)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


def test_quadrant_scores_polarity_split():
    codes = torch.tensor([1.0, -2.0]).reshape(1, 2, 1, 1)
    w = torch.arange(16.0).reshape(4, 4)  # columns: +c0, +c1, -c0, -c1
    got = quadrant_scores(codes, torch.ones(1, 1, 1, 1), w)
    torch.testing.assert_close(got.flatten(), w[:, 0] * 1.0 + w[:, 3] * 2.0)
    assert bool((quadrant_scores(codes, torch.zeros(1, 1, 1, 1), w) == 0).all())


def test_float32_close_to_float64(tiny_model):
    x, valid = _block(tiny_model)
    s64 = QuadrantScoreNet.from_recognizer(_variant(tiny_model), torch.float64)(x, valid)
    s32 = QuadrantScoreNet.from_recognizer(tiny_model)(x.float(), valid)
    assert s32.dtype == torch.float32
    # float32 round-off in the KMT distances (||y||² - 2a + ||d||², cancellation): ~2e-4 of the max
    torch.testing.assert_close(s32.double(), s64, rtol=0, atol=1e-3 * s64.abs().max().item())


def test_errors(tiny_model):
    with pytest.raises(NotFittedError, match="not fitted"):
        QuadrantScoreNet.from_recognizer(GraspRecognizer(TINY))
    net = QuadrantScoreNet.from_recognizer(tiny_model)
    args = dict(weight=net.weight, bias=net.bias, quad_weights=net.quad_weights, quad_bias=net.quad_bias,
                channel_mean=net.channel_mean, dictionary=net.dictionary)
    with pytest.raises(ConfigError, match="coder 'st' needs 16"):
        QuadrantScoreNet(**args, coder=Coder("st"))  # KMT weight has K + P outputs
    with pytest.raises(ConfigError, match="n_nonzero_coefs = 17 > K = 16"):
        QuadrantScoreNet(**{**args, "weight": net.weight[:16], "bias": net.bias[:16]}, coder=Coder("omp", n_nonzero_coefs=17))
    with pytest.raises(ShapeError, match="quad_weights"):
        QuadrantScoreNet(**{**args, "quad_weights": net.quad_weights[:3]}, coder=Coder("kmt"))


@pytest.mark.parametrize("coder", [None, "st", "omp"])  # the matmul path's coders (None: KMT)
def test_matmul_path_equals_conv_path(tiny_model, coder):
    model = _variant(tiny_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    x, valid = _block(model, height=17, width=19)
    conv = net(x[:1], valid[:1])[0]  # (4, 12, 14)
    # chunks that do not divide the 168 positions
    rows = net.score_block(x[:1], valid[:1].double(), step=1)
    torch.testing.assert_close(rows, conv, rtol=0, atol=1e-9 * conv.abs().max().item())
    for step in (2, 3):  # every step-th position: the same scores at those positions
        sub = net.score_block(x[:1], valid[:1].double(), step=step)
        torch.testing.assert_close(sub, conv[:, ::step, ::step], rtol=0, atol=1e-9 * conv.abs().max().item())


@pytest.mark.parametrize("coder", [None, "st", "omp"])
def test_score_positions_codes_only_the_chosen_positions(tiny_model, coder):
    model = _variant(tiny_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    x, valid = _block(model, height=20, width=23)
    conv = net(x[:1], valid[:1])[0]  # (4, 15, 18)
    g = torch.Generator().manual_seed(3)
    pick = torch.randperm(15 * 18, generator=g)[:37]
    rows, cols = pick // 18, pick % 18
    got = net.score_positions(x[:1], valid[:1].double(), rows, cols, chunk=10)
    assert got.shape == (37, 4)
    torch.testing.assert_close(got, conv[:, rows, cols].T, rtol=0, atol=1e-9 * conv.abs().max().item())
    with pytest.raises(ConfigError, match="matmul path"):
        QuadrantScoreNet.from_recognizer(_variant(tiny_model, "lars")).score_positions(x[:1].float(), valid[:1], rows, cols)


@pytest.mark.parametrize("coder", [None, "st", "omp"])
def test_turned_scores_are_those_of_the_turned_patches(tiny_model, coder):
    """``turned=True``: the first four columns are the plain scores, the last four those of each
    patch turned a quarter turn (entry ``(i, j)`` = entry ``(p - 1 - j, i)``), i.e. the scores of
    the turned block at the turned position."""
    model = _variant(tiny_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    h, w = 17, 19
    x, valid = _block(model, height=h, width=w)
    x, v = x[:1], valid[:1].double()
    p = net.patch_size
    g = torch.Generator().manual_seed(4)
    rows, cols = torch.randint(0, h - p + 1, (40,), generator=g), torch.randint(0, w - p + 1, (40,), generator=g)
    both = net.score_positions(x, v, rows, cols, turned=True, chunk=16)
    assert both.shape == (40, 8)
    scale = both.abs().max().item()
    assert scale > 0
    torch.testing.assert_close(both[:, :4], net.score_positions(x, v, rows, cols), rtol=0, atol=1e-12 * scale)
    # the turned block xt[a, b] = x[H - 1 - b, a]: the turned patch at (r, c) is xt's patch at (c, H - p - r)
    xt, vt = x.flip(2).transpose(2, 3).contiguous(), v.flip(2).transpose(2, 3).contiguous()
    ref = net(xt, vt)[0][:, cols, h - p - rows].T
    torch.testing.assert_close(both[:, 4:], ref, rtol=0, atol=1e-9 * scale)
    assert not torch.allclose(both[:, 4:], both[:, :4])  # the coder and the SVM see orientation
    # float32 and bf16x3 (the detector's precisions): the turned columns within the plain paths' bounds
    net32 = QuadrantScoreNet.from_recognizer(_variant(tiny_model, coder).float(), torch.float32)
    for precision, bound in (("float32", 1e-3), ("bf16x3", 1e-2)):  # the bounds of the plain paths (below)
        got = net32.score_positions(x.float(), v.float(), rows, cols, turned=True, precision=precision).double()
        assert (got[:, 4:] - ref).abs().max().item() < bound * scale


def test_matmul_path_follows_loaded_buffers(tiny_model):
    """The matmul path derives its weights from the buffers: a net that loads another's state
    scores as that one, also after it has scored with its own."""
    model = _variant(tiny_model)
    other = _variant(tiny_model, "st")
    other.features.coder = model.features.coder  # same coder, another SVM: shift its weights
    other.svm.coef_ = other.svm.coef_ * 0.5 + 0.1
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    ref = QuadrantScoreNet.from_recognizer(other, torch.float64)
    x, valid = _block(model, height=14, width=15)
    before = net.score_block(x[:1], valid[:1].double())
    net.load_state_dict(ref.state_dict())
    after = net.score_block(x[:1], valid[:1].double())
    torch.testing.assert_close(after, ref.score_block(x[:1], valid[:1].double()), rtol=0, atol=1e-12)
    assert not torch.allclose(before, after)


def test_matmul_path_bf16_is_close_and_float32_is_float32(tiny_model):
    from dlsr_torch.detection.scorer import matmul_precision, resolve_precision

    model = _variant(tiny_model)
    x, valid = _block(model, height=30, width=30)
    ref = QuadrantScoreNet.from_recognizer(model, torch.float64)(x[:1], valid[:1])[0]
    net = QuadrantScoreNet.from_recognizer(model, torch.float32)
    x32, v32 = x[:1].float(), valid[:1].float()
    f32 = net.score_block(x32, v32, precision="float32")
    scale = ref.abs().max().item()
    assert (f32.double() - ref).abs().max().item() < 1e-3 * scale  # KMT distances cancel: ~1e-4
    b16 = net.score_block(x32, v32, precision="bf16")
    # bfloat16 products: a few per mille of the scores' size, never the size itself
    assert (b16.double() - ref).abs().max().item() < 3e-2 * scale
    assert b16.dtype == torch.float32 and not torch.equal(b16, f32)
    # one bfloat16 term per entry (bf16x3: three), the rows and weights of a float32 matmul's depth
    depth = net._row_weights("float32")[1].shape[0]
    for precision, terms in (("bf16", 1), ("bf16x3", 3)):
        w = net._row_weights(precision)[1]
        assert w.dtype == torch.bfloat16 and w.shape[0] == terms * depth
    with matmul_precision("bf16"):
        pass  # restores the previous setting
    assert (net.score_block(x32, v32, precision="float32") - f32).abs().max().item() == 0
    assert resolve_precision("float32", torch.device("cpu")) == "float32"
    assert resolve_precision("auto", torch.device("cpu")) in ("float32", "bf16x3")
    # split bfloat16 operands: the products are float32-exact, the output is rounded to bfloat16
    # once (on these random samples that rounding is all the error; see the Cornell test below)
    b16x3 = net.score_block(x32, v32, precision="bf16x3")
    assert b16x3.dtype == torch.float32
    assert (b16x3.double() - ref).abs().max().item() < 1e-2 * scale
    with pytest.raises(ConfigError, match="precision"):
        net.score_block(x32, v32, precision="auto")
    with pytest.raises(ConfigError, match="precision"):
        resolve_precision("fp8", torch.device("cpu"))
    with pytest.raises(ConfigError, match="precision"):
        FastDetector(tiny_model, precision="half")
    with pytest.raises(ConfigError, match="min_spacing"):
        FastDetector(tiny_model, min_spacing=-1)


def test_min_spacing_codes_fewer_positions_and_keeps_the_ranking(tiny_model, tiny_dataset):
    from tests.detection.conftest import COARSE

    sample = tiny_dataset[5]
    full = FastDetector(tiny_model, top_k=20, precision="float32", **COARSE).detect(sample)
    sub = FastDetector(tiny_model, top_k=20, precision="float32", min_spacing=2.0, **COARSE).detect(sample)
    assert sub.info["n_positions"] < full.info["n_positions"]
    assert sub.info["gflop"] < full.info["gflop"]
    # the same candidates, scored from every position vs from a sub-lattice: close, same best few
    top_full = {tuple(r.tolist()) for r in full.rects[:20]}
    top_sub = {tuple(r.tolist()) for r in sub.rects[:20]}
    assert len(top_full & top_sub) >= 10


def test_min_spacing_scores_do_not_depend_on_the_other_candidates(tiny_model, tiny_dataset):
    """The m x m cells are anchored on the map's lattice: adding a candidate whose window starts
    one lattice row higher (the map patch's origin moves) leaves the others' scores as they were."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.detection.region import search_region

    s = tiny_dataset[5]
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask, dtype=torch.float64)
    x0, y0, x1, y1 = search_region(s.depth, s.depth_mask, rgb=s.rgb).box
    big, step = 20.0, 20.0 / 24
    g = torch.Generator().manual_seed(0)
    # candidates on the (theta = 0, L = 20) lattice: centres (a + 1/2) step, (b + 1/2) step
    a = torch.randint(int(x0 / step) + 20, int(x1 / step) - 20, (6,), generator=g).double()
    b = torch.randint(int(y0 / step) + 20, int(y1 / step) - 20, (6,), generator=g).double()
    rects = torch.stack([(a + 0.5) * step, (b + 0.5) * step, torch.zeros(6, dtype=torch.float64), torch.full((6,), big),
                         torch.full((6,), big)], dim=1)
    extra = rects[:1].clone()
    extra[0, 1] = rects[:, 1].min() - step  # one lattice row above the highest window
    det = FastDetector(tiny_model.double(), dtype=torch.float64, min_spacing=2.0)
    assert det._step(big) == 2
    alone, _ = det.score_candidates(ch, mk, rects)
    together, _ = det.score_candidates(ch, mk, torch.cat([rects, extra]))
    torch.testing.assert_close(together[:6], alone, atol=1e-9, rtol=0)
    # and each alone, by itself
    for i in range(6):
        torch.testing.assert_close(det.score_candidates(ch, mk, rects[i : i + 1])[0], alone[i : i + 1], atol=1e-9, rtol=0)


@pytest.mark.parametrize("row0", [0, 1, 3])
def test_min_spacing_codes_each_cell_once_across_bands(tiny_model, tiny_dataset, row0):
    """Bands of map rows start on the cells' absolute lattice (multiples of m): when the map
    patch's origin ``row0`` is not a multiple of m, bands that started at ``row0 + k band``
    coded the cells crossing a band edge in both bands (1352 codes for 1313 cells in a review
    repro), inflating the GFLOP and time of the coarse spacings."""
    from dlsr_torch.channels import rgbd_to_channels

    s = tiny_dataset[5]
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
    det = FastDetector(tiny_model, min_spacing=2.0, band=8)
    big = 10.0
    m = det._step(big)
    assert m == 4
    out_h, out_w, col0 = 70, 30, 2
    needed = torch.ones(out_h, out_w, dtype=torch.bool)
    image = torch.cat([ch, mk[:, None].to(ch.dtype)], dim=1)  # as score_candidates builds it
    smap, _, positions = det._score_map(image, 0.0, big, 100 + row0, 300 + col0, needed)
    cr = torch.div(torch.arange(out_h) + 100 + row0, m, rounding_mode="floor")  # each map row's cell row
    cc = torch.div(torch.arange(out_w) + 300 + col0, m, rounding_mode="floor")
    assert positions == cr.unique().numel() * cc.unique().numel()
    # the positions of one cell share its scores, whichever band they lie in
    for i in range(out_h):
        for j in range(out_w):
            i0 = int((cr == cr[i]).nonzero()[0])
            j0 = int((cc == cc[j]).nonzero()[0])
            assert torch.equal(smap[i, j], smap[i0, j0])
    assert smap.abs().sum() > 0


def test_bad_candidates_and_positions_are_refused(tiny_model, tiny_dataset):
    from dlsr_torch.channels import rgbd_to_channels

    s = tiny_dataset[5]
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
    det = FastDetector(tiny_model)
    good = torch.tensor([[200.0, 150.0, 0.0, 40.0, 20.0]], dtype=torch.float64)
    for bad in ([float("nan"), 150.0, 0.0, 40.0, 20.0], [200.0, 150.0, 0.0, 40.0, -20.0], [200.0, 150.0, 0.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match=r"rects\[1\] = .* non-finite values or w, h <= 0"):
            det.score_candidates(ch, mk, torch.cat([good, torch.tensor([bad], dtype=torch.float64)]))
    net = det.scorer
    x, v = ch[:, :, :30, :30], mk[:, None, :30, :30]
    p = net.patch_size
    ok = net.score_positions(x, v, torch.tensor([0, 30 - p]), torch.tensor([0, 30 - p]), precision="float32")
    assert ok.shape == (2, 4)
    for rows, cols in (([3], [-1]), ([-1], [0]), ([0], [30 - p + 1]), ([30 - p + 1], [0])):
        with pytest.raises(ValueError, match="positions must have 0 <= rows"):
            net.score_positions(x, v, torch.tensor(rows), torch.tensor(cols), precision="float32")


def test_mask_variants_of_patches_above_8_x_8():
    """Masks of p >= 9 (81 entries) do not fit the int64 bit packing: two masks that differ only
    at entry 80 stay two variants."""
    from dlsr_torch.detection.scorer import _mask_variants

    m = torch.ones(3, 9, 9, dtype=torch.bool)
    m[1, 8, 8] = False  # entry 80
    masks, ids = _mask_variants(m, None, 3, 9)
    assert masks.shape == (2, 81) and ids[0] == ids[2] != ids[1]
    torch.testing.assert_close(masks[ids], m.reshape(3, 81))
    small = torch.ones(2, 8, 8, dtype=torch.bool)
    small[1, 7, 7] = False  # bit 63, the sign bit: still two variants, decoded right
    masks, ids = _mask_variants(small, None, 2, 8)
    torch.testing.assert_close(masks[ids], small.reshape(2, 64))


def test_bf16x3_beats_bf16_on_real_cornell_filters(cornell_root):
    """The whitened filters of a model trained on real patches have large weights that cancel:
    rounding them to bfloat16 moves window sums by ~1e-3 to 1e-2 of the largest, splitting them
    into hi + lo parts (bf16x3) by a few 1e-4, against float64."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.pipeline import PipelineConfig, labelled_crops

    ds = CornellDataset(cornell_root)
    crops, mask, labels, _ = labelled_crops(ds[i] for i in range(0, len(ds), max(1, len(ds) // 5)))
    cfg = PipelineConfig(learner="nkm", coder="n", n_components=32, max_train_patches=10000)
    model = GraspRecognizer(cfg).fit(crops, mask, labels)
    s = ds[3]
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
    x, v = ch[:, :, 200:260, 280:340], mk[:, None, 200:260, 280:340]  # the table's middle: the object
    ref = QuadrantScoreNet.from_recognizer(model.double(), torch.float64)(x.double(), v.double())[0]
    net = QuadrantScoreNet.from_recognizer(model, torch.float32)

    def window_error(precision):
        got = net.score_block(x.float(), v.float(), precision=precision).double()
        wins = F.avg_pool2d(torch.stack([got, ref]), 19, stride=1) * 361  # the 24 x 24 crops' sums
        return float((wins[0] - wins[1]).abs().max() / wins[1].abs().max())

    split, plain = window_error("bf16x3"), window_error("bf16")
    assert split < 1e-3
    # bf16 multiplies bfloat16 tensors on every CPU (natively or emulated), so it always rounds
    assert split < 0.25 * plain and plain < 3e-2
    assert window_error("float32") < 1e-5


@pytest.mark.parametrize("coder", [None, "st", "omp"])  # None: natural KMT
def test_compiled_coder_equals_eager(tiny_model, coder, monkeypatch):
    """``compiled=True`` (torch.compile of the ST / KMT steps, of OMP's kernel) gives the eager
    scores to float32 rounding, in float32 and bf16x3, for chunk sizes that differ (dynamic
    shapes; OMP also in blocks of 255 rows, so that a full chunk of 256 positions leaves a last
    block of 1, padded for the compiled kernel)."""
    monkeypatch.setattr(scorer_module, "_OMP_ROWS", 255)
    from dlsr_torch.detection import scorer

    if "failed" in _compile._COMPILE_STATE:
        pytest.skip(f"torch.compile failed earlier in this process: {_compile._COMPILE_STATE['failed']}")
    model = _variant(tiny_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float32)
    x, valid = _block(model, height=24, width=25)
    x32, v32 = x[:1].float(), valid[:1].float()
    n = 19 * 20
    rows, cols = torch.arange(n) // 20, torch.arange(n) % 20
    chunk = 256 if coder == "omp" else 150  # OMP: the 256th position of a chunk is a block of its own
    for precision in ("float32", "bf16x3"):
        eager = net.score_positions(x32, v32, rows, cols, precision=precision, chunk=chunk)
        with torch.no_grad():
            got = net.score_positions(x32, v32, rows, cols, precision=precision, chunk=chunk, compiled=True)
        assert "failed" not in _compile._COMPILE_STATE, _compile._COMPILE_STATE.get("failed")
        assert got.dtype == torch.float32 and got.shape == (n, 4)
        ref = QuadrantScoreNet.from_recognizer(model, torch.float64).score_positions(x[:1], valid[:1].double(), rows, cols)
        scale = ref.abs().max().item()
        # KMT's distances cancel, so float32 reorderings show at ~1e-4 of the scores' size: the
        # compiled error against float64 is of the eager one's size, and both are small
        err_eager = (eager.double() - ref).abs().max().item()
        err_compiled = (got.double() - ref).abs().max().item()
        # (bounds of the eager paths' own test above: bf16x3's output rounding on random samples)
        bound = {"float32": 1e-3, "bf16x3": 1e-2}[precision]
        if coder != "omp" or precision == "float32":
            # (in bf16x3 OMP's atom choice flips on some patches, eager or compiled alike)
            assert err_compiled < bound * scale and err_compiled < 3 * err_eager + 1e-6 * scale, (precision, err_compiled, err_eager)
        assert (got - eager).abs().max().item() < 5e-4 * scale


def test_omp_runs_in_blocks_of_rows_with_the_same_scores(tiny_model, monkeypatch):
    """The matmul path's OMP codes a chunk's rows in blocks of ``_OMP_ROWS`` (cache-sized), into
    one scratch buffer kept across calls: each row is coded on its own, so any block size gives
    the same scores, bit for bit."""
    net = QuadrantScoreNet.from_recognizer(_variant(tiny_model, "omp"), torch.float32)
    x, valid = _block(tiny_model, height=20, width=23)
    n = 15 * 18
    rows, cols = torch.arange(n) // 18, torch.arange(n) % 18
    whole = net.score_positions(x[:1].float(), valid[:1].float(), rows, cols, chunk=200)
    for size in (7, 64):
        monkeypatch.setattr(scorer_module, "_OMP_ROWS", size)
        for turned in (False, True):
            got = net.score_positions(x[:1].float(), valid[:1].float(), rows, cols, chunk=200, turned=turned)
            assert torch.equal(got[:, :4], whole), (size, turned)
        assert net.__dict__["_omp_scratch"].shape == (net.coder.n_nonzero_coefs, size, net.n_atoms)


def test_compiled_keys_have_dynamo_budgets_of_their_own(monkeypatch):
    """Two keys compiling one function build on code objects of their own: dynamo's kernels, and
    its limit of 8 builds per code object (past which it runs eagerly), are not shared between
    them, and the function itself stays uncompiled. With one code object a process detecting
    with a KMT and an ST model in float32 and bf16 had spent the coder's 8 builds by its third."""
    from torch._dynamo.eval_frame import _debug_get_cache_entry_list

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {})

    def scaled(x):
        return (x * 2.0).sum(dim=1)

    a, b = _compile.compiled("a", scaled, rows=(0,)), _compile.compiled("b", scaled, rows=(0,))
    x = torch.randn(6, 3)
    torch.testing.assert_close(a(x), scaled(x))
    for y in (torch.randn(9, 5), torch.randn(4, 7), torch.randn(11, 5)):
        torch.testing.assert_close(b(y), scaled(y))
    codes = {k: _compile._COMPILE_STATE[k] for k in ("a", "b")}
    assert len(codes) == 2
    assert len(_debug_get_cache_entry_list(scaled.__code__)) == 0  # the function itself is never compiled
    # a: one build (3 columns); b: one per column count (5, 7), the row count symbolic
    entries = [len(_debug_get_cache_entry_list(code)) for code in _compiled_codes(codes)]
    assert entries == [1, 2], entries


def _compiled_codes(state):
    """The code objects the compiled wrappers of ``_compile._COMPILE_STATE`` entries run."""
    out = []
    for wrapper in state.values():
        built = dict(zip(wrapper.__code__.co_freevars, (c.cell_contents for c in wrapper.__closure__)))["built"]
        out.append(built._torchdynamo_orig_callable.__code__)
    return out


def test_compile_failure_falls_back_to_eager_with_a_warning(tiny_model, monkeypatch):
    from dlsr_torch.detection import scorer

    def broken(*args):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"fn:kmt:torch.float32": broken})
    net = QuadrantScoreNet.from_recognizer(_variant(tiny_model), torch.float32)
    x, valid = _block(tiny_model, height=14, width=15)
    rows, cols = torch.arange(9), torch.arange(9)
    eager = net.score_positions(x[:1].float(), valid[:1].float(), rows, cols)
    with pytest.warns(RuntimeWarning, match="torch.compile .* failed .*no C\\+\\+ compiler.*eagerly"):
        got = net.score_positions(x[:1].float(), valid[:1].float(), rows, cols, compiled=True)
    assert torch.equal(got, eager)
    assert scorer.compiled_coder_scores() is None and not scorer.compile_enabled()
    # and the detector's default follows: off once compiling has failed, even with DLSR_COMPILE=1
    monkeypatch.setenv("DLSR_COMPILE", "1")
    assert FastDetector(tiny_model).compile is False
    monkeypatch.setattr(_compile, "_COMPILE_STATE", {})
    assert FastDetector(tiny_model).compile is True and FastDetector(tiny_model, compile=False).compile is False
    for unset in ("0", ""):  # off unless DLSR_COMPILE=1
        monkeypatch.setenv("DLSR_COMPILE", unset)
        assert FastDetector(tiny_model).compile is False and FastDetector(tiny_model, compile=True).compile is True
    monkeypatch.delenv("DLSR_COMPILE")
    assert FastDetector(tiny_model).compile is False
    with pytest.raises(ConfigError, match="compile must be"):
        FastDetector(tiny_model, compile="yes")


def test_runs_over_many_images_compile_by_default(tiny_model, tiny_dataset, monkeypatch):
    """Unset (or ``auto``), ``DLSR_COMPILE`` compiles for runs of ``COMPILE_MIN_IMAGES`` images or
    more; ``0`` and ``1`` force it; evaluate_detection passes its image count, to either detector."""
    from dlsr_torch.detection import scorer
    from dlsr_torch.evaluation import detection as evaluation

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {})
    n = scorer.COMPILE_MIN_IMAGES
    for mode in (None, "auto", "AUTO", ""):
        if mode is None:
            monkeypatch.delenv("DLSR_COMPILE", raising=False)
        else:
            monkeypatch.setenv("DLSR_COMPILE", mode)
        assert scorer.compile_enabled(n) and not scorer.compile_enabled(n - 1) and not scorer.compile_enabled()
        assert scorer.default_compile(torch.device("cpu"), n) and not scorer.default_compile(torch.device("meta"), n)
    monkeypatch.setenv("DLSR_COMPILE", "0")
    assert not scorer.compile_enabled(10 * n)
    monkeypatch.setenv("DLSR_COMPILE", "1")
    assert scorer.compile_enabled() and scorer.compile_enabled(1)
    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"failed": "no compiler"})
    assert not scorer.compile_enabled(10 * n)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {})
    monkeypatch.delenv("DLSR_COMPILE")
    seen = []

    def spy(model, detector="exact", **kwargs):
        seen.append(kwargs.get("compile"))
        raise RuntimeError("stop")  # the choice is all this test needs

    monkeypatch.setattr(evaluation, "make_detector", spy)
    for detector in ("fast", "exact"):  # the exact detector's batched OMP compiles too
        for count, want in ((n, True), (n - 1, False)):
            with pytest.raises(RuntimeError, match="stop"):
                evaluation.evaluate_detection(tiny_model, [tiny_dataset[0]] * count, detector, progress=False)
            assert seen[-1] is want
    with pytest.raises(RuntimeError, match="stop"):  # an explicit choice is kept
        evaluation.evaluate_detection(tiny_model, [tiny_dataset[0]] * n, "fast", progress=False, compile=False)
    assert seen[-1] is False


def test_triangular_norm_keeps_the_distances():
    """KMT's whitened-patch columns as a lower-triangular factor: every atom's squared distance
    ``corr + ||y||^2`` is unchanged, with ``min(D, P)`` columns for rows of ``D`` entries, no
    bias on them, and their output ``j`` reading only the entries ``i >= j``."""
    from dlsr_torch.detection.scorer import _triangular_norm, norm_block_edges

    g = torch.Generator().manual_seed(0)
    k = 5
    for d, n_out in ((12, 17), (12, 12), (12, 9)):  # D rows' entries, P whitened entries
        w = torch.randn(d, k + n_out, generator=g, dtype=torch.float64)
        bias = torch.randn(k + n_out, generator=g, dtype=torch.float64)
        x = torch.randn(50, d, generator=g, dtype=torch.float64)
        w2, b2 = _triangular_norm(w, bias, k)
        assert w2.shape == (d, k + min(d, n_out)) and b2.shape == (k + min(d, n_out),)
        before, after = x @ w + bias, x @ w2 + b2
        torch.testing.assert_close(after[:, :k] + after[:, k:].square().sum(1, keepdim=True),
                                   before[:, :k] + before[:, k:].square().sum(1, keepdim=True), rtol=1e-12, atol=1e-12)
        tri = w2[:, k:]
        assert torch.equal(b2[k:], torch.zeros(tri.shape[1], dtype=torch.float64)) and torch.equal(torch.tril(tri), tri)
        assert bool((tri.diagonal().abs() > 0).all())  # a full-rank W_y: no column left empty
    w32, b32 = _triangular_norm(w.float(), bias.float(), k)
    assert w32.dtype == b32.dtype == torch.float32
    # block starts on pixel boundaries (8 and 7 entries per pixel), at most one block per pixel
    assert norm_block_edges(288, 8) == [0, 72, 144, 216] and norm_block_edges(252, 7) == [0, 63, 126, 189]
    assert norm_block_edges(12, 3, blocks=8) == [0, 3, 6, 9] and norm_block_edges(40, 8, blocks=1) == [0]


@pytest.mark.parametrize("turned", [False, True])
def test_blocked_norm_columns_give_the_whole_factors_scores(tiny_model, turned, monkeypatch):
    """KMT's float matmul in blocks of norm columns (QuadrantScoreNet._norm_plan) scores what
    the whole triangular factor does, in fewer flops, and what the pipeline does."""
    model = _variant(tiny_model)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    x, valid = _block(model, height=20, width=23)
    x, valid = x[:1], valid[:1].double()
    p = net.patch_size
    rows, cols = torch.meshgrid(torch.arange(20 - p + 1), torch.arange(23 - p + 1), indexing="ij")
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    w1, _, blocks = net._norm_plan(turned, False)
    assert len(blocks) == 3 and [e for e, _ in blocks] == [72, 144, 216]  # P = 288: 4 blocks of 9 pixels
    assert w1.shape == (288, (2 if turned else 1) * (net.n_atoms + 72))
    stats, whole_stats = {}, {}
    got = net.score_positions(x, valid, rows, cols, chunk=50, turned=turned, stats=stats)
    monkeypatch.setattr(QuadrantScoreNet, "_norm_plan", lambda self, turned, gray, precision="float32": None)
    whole = net.score_positions(x, valid, rows, cols, chunk=50, turned=turned, stats=whole_stats)
    monkeypatch.undo()
    scale = whole.abs().max().item()
    torch.testing.assert_close(got, whole, rtol=0, atol=1e-10 * scale)
    ref = _reference(model, x, valid > 0.5)[0][:, rows, cols].T
    torch.testing.assert_close(got[:, :4], ref, rtol=0, atol=1e-9 * scale)
    assert stats["positions"] == whole_stats["positions"] and stats["flops"] < 0.85 * net.flops(stats["positions"])
    # bf16 runs the same blocks in bfloat16 (the rest of ||y||^2 summed in float32): the same
    # flops as the float32 blocks, the whole factor's scores to bfloat16 rounding
    net32 = QuadrantScoreNet.from_recognizer(tiny_model, torch.float32)
    x32, v32 = x.float(), valid.float()
    b16_stats, b16_whole_stats = {}, {}
    b16 = net32.score_positions(x32, v32, rows, cols, chunk=50, turned=turned, precision="bf16", stats=b16_stats)
    monkeypatch.setattr(QuadrantScoreNet, "_norm_plan", lambda self, turned, gray, precision="float32": None)
    b16_whole = net32.score_positions(x32, v32, rows, cols, chunk=50, turned=turned, precision="bf16", stats=b16_whole_stats)
    monkeypatch.undo()
    assert b16_stats["flops"] == stats["flops"] and b16_whole_stats["flops"] == whole_stats["flops"]
    assert float((b16.double() - whole).abs().max()) < 3e-2 * scale
    assert float((b16_whole.double() - whole).abs().max()) < 3e-2 * scale
    assert not torch.equal(b16, b16_whole)  # the blocked path ran: other roundings


def test_kmt_with_one_pixel_patches_has_one_norm_block():
    """p = 1: the norm columns are one block (one pixel), so the matmul path has no rest of
    ||y||^2 to add and still scores what the conv does, at the unblocked flops."""
    from dlsr_torch.detection.scorer import norm_block_edges

    g = torch.Generator().manual_seed(0)
    k, c = 5, 8
    d = F.normalize(torch.randn(k, c, generator=g, dtype=torch.float64), dim=1)
    net = QuadrantScoreNet(torch.randn(k + c, c, 1, 1, generator=g, dtype=torch.float64), torch.randn(k + c, generator=g, dtype=torch.float64),
                           torch.randn(4, 2 * k, generator=g, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64),
                           torch.zeros(c, dtype=torch.float64), d, Coder("kmt"))
    assert norm_block_edges(c, c) == [0] and net._norm_plan(False, False)[2] == []
    x = torch.randn(1, c, 5, 6, generator=g, dtype=torch.float64)
    v = torch.ones(1, 1, 5, 6, dtype=torch.float64)
    rows, cols = (t.reshape(-1) for t in torch.meshgrid(torch.arange(5), torch.arange(6), indexing="ij"))
    stats = {}
    got = net.score_positions(x, v, rows, cols, stats=stats)
    torch.testing.assert_close(got, net(x, v)[0][:, rows, cols].T, rtol=0, atol=1e-12)
    assert stats == {"flops": net.flops(30), "positions": 30}


def test_gray_channel_folds_into_rgb_when_it_is_their_mix(tiny_model, tiny_dataset, monkeypatch):
    """Samples from rgbd_to_channels have gray = BT.601 mix of R, G, B: the matmul path drops
    the channel (weights moved onto R, G, B) with the same scores; samples that break the
    identity keep all eight channels."""
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.channels.rgbd import BT601

    s = tiny_dataset[5]
    ch, mk = rgbd_to_channels(s.rgb, s.depth, s.depth_mask, dtype=torch.float64)
    x, v = ch[:, :, 40:70, 60:95], mk[:, None, 40:70, 60:95].double()
    net = QuadrantScoreNet.from_recognizer(_variant(tiny_model), torch.float64)
    # centred gray = mix of centred R, G, B needs mu_gray = the mix of their means; a float32
    # standardizer is ~1e-9 off, under float32 rounding (that model folds float32 samples) but
    # not float64's: set it exactly here
    with torch.no_grad():
        net.channel_mean[3] = (torch.tensor(BT601, dtype=torch.float64) * net.channel_mean[:3]).sum()
    ref = net(x, v)[0]  # the conv path: all 8 channels
    centred = (torch.where(v[0] > 0.5, x[0], net.channel_mean[:, None, None]) - net.channel_mean[:, None, None])
    assert net._gray_folds(centred)
    rows, cols = torch.meshgrid(torch.arange(ref.shape[1]), torch.arange(ref.shape[2]), indexing="ij")
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    stats = {}
    folded = net.score_positions(x, v, rows, cols, turned=True, stats=stats)
    # KMT: the norm columns shrink to the folded rows' 7 p^2 entries (_triangular_norm)
    assert net._row_weights("float32", gray=True)[1].shape == (7 * 36, net.n_atoms + 7 * 36)
    # the flops counted are those of the 7-channel rows, their K correlations and the 7 p^2
    # triangular norm columns in 4 blocks of 9 pixels (each from the first entry it reads), both orientations
    n2, k = 2 * rows.numel(), net.n_atoms
    kmt_steps = 2.0 * 7 * 36 + 6.0 * k + 16.0 * k  # ||y||^2, distances and triangle, quadrant weights
    norm = sum((252 - e) * 63 for e in (0, 63, 126, 189))
    assert stats["positions"] == n2
    assert stats["flops"] == pytest.approx(n2 * (2.0 * (252 * k + norm) + kmt_steps), rel=1e-12)
    assert stats["flops"] < net.flops(n2)
    scale = ref.abs().max().item()
    torch.testing.assert_close(folded[:, :4], ref[:, rows, cols].T, rtol=0, atol=1e-10 * scale)
    monkeypatch.setattr(QuadrantScoreNet, "_gray_folds", lambda self, x: False)
    torch.testing.assert_close(net.score_positions(x, v, rows, cols, turned=True), folded, rtol=0, atol=1e-10 * scale)
    monkeypatch.undo()
    # a gray channel that is not the mix: no fold, and still the conv's scores
    bent = x.clone()
    bent[:, 3] += 1e-3 * torch.randn(bent[:, 3].shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert not net._gray_folds(torch.where(v[0] > 0.5, bent[0], net.channel_mean[:, None, None]) - net.channel_mean[:, None, None])
    stats = {}
    torch.testing.assert_close(net.score_positions(bent, v, rows, cols, stats=stats), net(bent, v)[0][:, rows, cols].T, rtol=0,
                               atol=1e-10 * scale)
    assert stats == {"flops": net.flops(rows.numel(), blocked=True), "positions": rows.numel()}
    norm = sum((288 - e) * 72 for e in (0, 72, 144, 216))
    assert stats["flops"] == pytest.approx(rows.numel() * (2.0 * (288 * k + norm) + 2.0 * 288 + 22.0 * k), rel=1e-12)
    assert net.flops(rows.numel()) == pytest.approx(rows.numel() * (2.0 * 288 * (k + 288) + 2.0 * 288 + 22.0 * k), rel=1e-12)
    # float32 samples from float32 channels fold with the model's own means (to float32 rounding)
    net32 = QuadrantScoreNet.from_recognizer(tiny_model, torch.float32)
    ch32, _ = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
    mu = net32.channel_mean[:, None, None]
    assert net32._gray_folds(torch.where(mk[0], ch32[0], mu) - mu)


@pytest.mark.parametrize("coder", [None, "st", "omp"])  # None: natural KMT
def test_entry_mask_scores_the_patch_with_those_entries_invalid(tiny_model, coder):
    """A dropped entry counts as an invalid sample of that patch alone (the padding band of a
    crop): each position's score equals the pipeline's on the block whose samples under the
    dropped entries are marked invalid, for that position."""
    check_entry_mask(tiny_model, coder)


def check_entry_mask(tiny_model, coder):
    """The body of the entry-mask test, for the plain and the patch-normalized models."""
    model = _variant(tiny_model, coder)
    net = QuadrantScoreNet.from_recognizer(model, torch.float64)
    x, valid = _block(model, height=20, width=23)
    x, valid = x[:1], valid[:1]
    p = net.patch_size
    g = torch.Generator().manual_seed(5)
    pick = torch.randperm(15 * 18, generator=g)[:12]
    rows, cols = pick // 18, pick % 18
    lines = torch.arange(p)
    masks = []
    for t in range(len(rows)):  # drop the first / last lines or columns, as band edges do
        a, b = t % 3, (t // 3) % 3
        keep = (lines >= a) & (lines < p - b) if a + b else lines >= 1
        masks.append(keep[:, None].expand(p, p) if t % 2 else keep[None, :].expand(p, p))
    masks = torch.stack(masks)
    masks[0] = False  # no entry kept: scores 0, as a patch with no valid sample
    masks[1] = (lines[:, None] + lines[None, :]) % 2 == 0  # not a block: the rows keep every entry, the others 0
    masks[2] = (lines == p - 1)[:, None].expand(p, p)  # one line or column kept: a box one short would count none
    masks[3] = (lines == p - 1)[None, :].expand(p, p)
    stats = {}
    got = net.score_positions(x, valid.double(), rows, cols, chunk=5, entry_mask=masks, stats=stats)
    # a mask whose kept entries are a block multiplies those alone; the others (and an empty
    # mask) multiply whole rows, KMT's norm columns block by block (QuadrantScoreNet._norm_plan)
    def is_block(m):
        li, lj = m.any(1).nonzero().flatten(), m.any(0).nonzero().flatten()
        return li.numel() > 0 and int(m.sum()) == li.numel() * lj.numel() and bool(m[li[0] : li[-1] + 1, lj[0] : lj[-1] + 1].all())

    def depth(m):
        return 8 * (int(m.sum()) if is_block(m) else p * p)
    assert depth(masks[1]) == 8 * p * p and depth(masks[2]) == 8 * p and depth(masks[0]) == 8 * p * p
    assert stats["positions"] == len(rows)
    assert stats["flops"] == pytest.approx(sum(net.flops(1, depth=depth(m), blocked=not is_block(m)) for m in masks), rel=1e-12)
    for t in range(len(rows)):
        v = valid.clone()
        r, c = int(rows[t]), int(cols[t])
        v[0, 0, r : r + p, c : c + p] &= masks[t]
        ref = _reference(model, x, v)[0, :, r, c]
        torch.testing.assert_close(got[t], ref, rtol=0, atol=1e-9 * max(1.0, ref.abs().max().item()))
    assert bool((got[0] == 0).all())
    # float32 and bf16x3 rows of the kept entries only: within the plain paths' bounds
    net32 = QuadrantScoreNet.from_recognizer(_variant(tiny_model, coder).float(), torch.float32)
    scale = got.abs().max().item()
    for precision, bound in (("float32", 1e-3), ("bf16x3", 1e-2)):
        low = net32.score_positions(x.float(), valid.float(), rows, cols, precision=precision, entry_mask=masks).double()
        assert (low - got).abs().max().item() < bound * scale, precision
    plain = net.score_positions(x, valid.double(), rows, cols)
    assert (got - plain).abs().max().item() > 1e-3  # the masks do change the scores
    # one mask per variant and each position's index into them, in any order: the same scores
    uniq, index = torch.unique(masks.reshape(len(rows), -1), dim=0, return_inverse=True)
    perm = torch.randperm(len(rows), generator=g)
    for order in (perm, torch.argsort(index)):  # shuffled, and sorted by variant (no reordering)
        by_index = net.score_positions(x, valid.double(), rows[order], cols[order], chunk=5, entry_mask=uniq.reshape(-1, p, p),
                                       mask_index=index[order])
        torch.testing.assert_close(by_index, got[order], rtol=0, atol=1e-12 * max(1.0, scale))
    with pytest.raises(ShapeError, match="entry_mask"):
        net.score_positions(x, valid.double(), rows, cols, entry_mask=masks[:, :3])
    with pytest.raises(DTypeError, match="entry_mask must be bool"):
        net.score_positions(x, valid.double(), rows, cols, entry_mask=masks.double())
    with pytest.raises(ShapeError, match="mask_index"):
        net.score_positions(x, valid.double(), rows, cols, entry_mask=uniq.reshape(-1, p, p), mask_index=index[:3])
    with pytest.raises(DTypeError, match="mask_index must be int64"):
        net.score_positions(x, valid.double(), rows, cols, entry_mask=uniq.reshape(-1, p, p), mask_index=index.int())
    with pytest.raises(ConfigError, match=r"mask_index must lie in \[0, "):
        net.score_positions(x, valid.double(), rows, cols, entry_mask=uniq.reshape(-1, p, p), mask_index=index + uniq.shape[0])
    with pytest.raises(ConfigError, match="entry_mask is None"):
        net.score_positions(x, valid.double(), rows, cols, mask_index=index)
