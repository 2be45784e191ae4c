import math

import numpy as np
import pytest
import torch

from dlsr_torch.crops import MASK_TOLERANCE, RectangleCrops, crop_rectangles, rectangle_band
from dlsr_torch.errors import DTypeError, ShapeError
from tests._reference.crops_opencv import affine_matrix, crop_rectangles_exact, crop_rectangles_opencv


def random_rects(rng, n, height, width):
    """Rectangles of all angles, many crossing the image border or partly outside it."""
    return np.column_stack(
        [
            rng.uniform(-5, width + 5, n),
            rng.uniform(-5, height + 5, n),
            rng.uniform(-math.pi / 2, math.pi / 2, n),
            rng.uniform(2, 40, n),
            rng.uniform(2, 40, n),
        ]
    )


def smooth_images(rng, b, c, height, width):
    """Images with small, known pixel-to-pixel differences (sums of low-frequency sines)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    out = np.zeros((b, c, height, width))
    for bi in range(b):
        for ci in range(c):
            for _ in range(3):
                fx, fy, ph = rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(0, 6.3)
                out[bi, ci] += np.sin(fx * x + fy * y + ph) / 3
    return out


@pytest.fixture
def scene():
    rng = np.random.default_rng(1)
    img = rng.random((3, 4, 36, 44))
    mask = np.ones((3, 36, 44), dtype=bool)
    mask[0, 8:14, 10:22] = False  # a hole of missing depth
    mask[2, 20, 30] = False
    mask[1, :, :3] = False
    rects = random_rects(rng, 40, 36, 44)
    bi = rng.integers(0, 3, 40)
    return img, mask, rects, bi


def run(img, mask, rects, bi=None, **kw):
    return crop_rectangles(
        torch.from_numpy(img), torch.from_numpy(mask), torch.from_numpy(rects), None if bi is None else torch.from_numpy(bi), **kw
    )


@pytest.mark.parametrize("chunk_size", [4096, 7, 1])
def test_matches_exact_bilinear_loop(scene, chunk_size):
    img, mask, rects, bi = scene
    crops, cmask = run(img, mask, rects, bi, chunk_size=chunk_size)
    assert crops.shape == (40, 4, 24, 24) and cmask.shape == (40, 24, 24)
    assert crops.dtype == torch.float64 and cmask.dtype == torch.bool
    ref, ref_mask = crop_rectangles_exact(img, mask, rects, bi)
    np.testing.assert_allclose(crops.numpy(), ref, atol=1e-12, rtol=0)
    np.testing.assert_array_equal(cmask.numpy(), ref_mask)
    assert 0.05 < ref_mask.mean() < 0.95  # the scene exercises both outcomes


def test_matches_opencv_warp_affine():
    """Against cv2.warpAffine. OpenCV rounds each sample position to 1/32 pixel (INTER_BITS=5)
    before interpolating, so values can differ by up to (max|dI/dx| + max|dI/dy|) / 32; on these
    smooth images that is ~1e-2 of their unit range, while any error in the map (a half-pixel
    shift, swapped axes, a wrong angle sign) moves samples by far more than 1/32 pixel."""
    rng = np.random.default_rng(2)
    img = smooth_images(rng, 2, 3, 40, 50)
    mask = np.ones((2, 40, 50), dtype=bool)
    mask[1, 5:15, 20:35] = False
    rects = random_rects(rng, 60, 40, 50)
    bi = rng.integers(0, 2, 60)
    crops, cmask = run(img, mask, rects, bi)
    ref, ref_mask = crop_rectangles_opencv(img, mask, rects, bi)
    dx = np.abs(np.diff(img, axis=3)).max()
    dy = np.abs(np.diff(img, axis=2)).max()
    tol = (dx + dy) / 32 + 1e-9
    both = cmask.numpy() & ref_mask
    diff = np.abs(crops.numpy() - ref)
    assert diff.transpose(1, 0, 2, 3)[:, both].max() <= tol
    # (at the image border the zero padding is a jump, not a smooth gradient: excluded)
    # the map itself is wrong if values differ by much more than the rounding of positions
    shifted, _ = run(img, mask, rects + np.array([0.5, 0, 0, 0, 0]), bi)
    assert np.abs(shifted.numpy() - ref).max() > 4 * tol
    # masks: OpenCV's rounded positions may flip pixels whose sample lies within 1/32 px of a
    # pixel-centre line next to an invalid pixel or the border; nothing else may differ
    diff_mask = cmask.numpy() != ref_mask
    for r, i, j in zip(*np.nonzero(diff_mask)):
        px, py = affine_matrix(rects[r], 24) @ np.array([j, i, 1.0])
        assert min(abs(px - round(px)), abs(py - round(py))) < 1 / 32 + 1e-9
    assert diff_mask.mean() < 0.01


def test_axis_aligned_square_copies_pixels():
    img = np.random.default_rng(3).random((1, 2, 30, 40))
    mask = np.ones((1, 30, 40), dtype=bool)
    rect = np.array([[5 + 12 - 0.5, 3 + 12 - 0.5, 0.0, 24.0, 24.0]])  # pixel (i, j) samples (5 + j, 3 + i)
    crops, cmask = run(img, mask, rect)
    np.testing.assert_allclose(crops[0].numpy(), img[0, :, 3:27, 5:29], atol=1e-12, rtol=0)
    assert bool(cmask.all())


def test_orientation_columns_along_plate_edge_rows_along_opening():
    height, width = 60, 70
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    img = np.stack([x, y])[None]  # bilinear interpolation of linear ramps is exact
    mask = np.ones((1, height, width), dtype=bool)
    theta, w, h = 0.7, 20.0, 10.0
    rect = np.array([[35.0, 30.0, theta, w, h]])
    crops, cmask = run(img, mask, rect, size=24)
    a = (np.arange(24) + 0.5) / 24 - 0.5
    u, v = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
    expect = np.array([35.0, 30.0])[:, None, None] + a[None, None, :] * w * u[:, None, None] + a[None, :, None] * w * v[:, None, None]
    band = rectangle_band(torch.from_numpy(rect), 24)[0].numpy()
    np.testing.assert_allclose(crops[0].numpy(), expect * band, atol=1e-10, rtol=0)
    # moving right in the crop moves along u (the plate edge), down along v (the opening)
    step_j = crops[0, :, 12, 13] - crops[0, :, 12, 12]
    step_i = crops[0, :, 13, 12] - crops[0, :, 12, 12]
    np.testing.assert_allclose(step_j.numpy(), w / 24 * u, atol=1e-10)
    np.testing.assert_allclose(step_i.numpy(), w / 24 * v, atol=1e-10)


def test_padding_band_masked_and_zero():
    img = np.random.default_rng(4).random((1, 3, 50, 50)) + 1.0  # no zeros in the image
    mask = np.ones((1, 50, 50), dtype=bool)
    rect = np.array([[25.0, 25.0, 0.3, 30.0, 15.0]])  # h = w / 2: half the rows are padding
    crops, cmask = run(img, mask, rect)
    rows = cmask[0].any(dim=1)
    # |(i + 0.5)/24 - 0.5| * 30 <= 7.5  <=>  i in 6..17
    assert rows.tolist() == [False] * 6 + [True] * 12 + [False] * 6
    assert bool(cmask[0, 6:18].all())
    assert bool((crops[0, :, :6] == 0).all() and (crops[0, :, 18:] == 0).all())
    assert bool((crops[0, :, 6:18] > 0).all())
    tall = np.array([[25.0, 25.0, 0.3, 15.0, 30.0]])  # w = h / 2: columns padded instead
    _, tmask = run(img, mask, tall)
    assert tmask[0].any(dim=0).tolist() == [False] * 6 + [True] * 12 + [False] * 6


def test_hole_maps_exactly():
    img = np.random.default_rng(5).random((1, 1, 40, 40))
    mask = np.ones((1, 40, 40), dtype=bool)
    mask[0, 10:14, 20:23] = False
    # theta = 0, L = 24 over 24 pixels, centre on a pixel: crop pixel (i, j) samples
    # (x, y) = (8 + j + 0.5, 6 + i + 0.5), between pixel centres, so touches columns
    # 8 + j and 9 + j, rows 6 + i and 7 + i
    rect = np.array([[20.0, 18.0, 0.0, 24.0, 24.0]])
    _, cmask = run(img, mask, rect)
    expect = np.ones((24, 24), dtype=bool)
    for i in range(24):
        for j in range(24):
            rows, cols = {6 + i, 7 + i}, {8 + j, 9 + j}
            if rows & set(range(10, 14)) and cols & set(range(20, 23)):
                expect[i, j] = False
    np.testing.assert_array_equal(cmask[0].numpy(), expect)
    assert (~expect).sum() == 5 * 4


def test_samples_on_pixel_centres_next_to_holes_are_valid_in_either_dtype():
    """θ = 0 / 90°, L = 24 px centred on a half pixel: every crop pixel samples a pixel centre,
    which is valid exactly when that pixel is, in float64 and in float32 (whose normalised
    coordinates put the point ~1e-5 px off the centre: MASK_TOLERANCE must clear that)."""
    rng = np.random.default_rng(7)
    height, width = 480, 640
    mask = rng.random((1, height, width)) > 0.1  # 10 % scattered holes
    img = rng.random((1, 1, height, width))
    # L = 24 px at theta = 0 or 90 deg, centre on a half pixel: crop pixel (i, j) samples a pixel centre
    cx = rng.integers(30, width - 30, 200) + 0.5
    cy = rng.integers(30, height - 30, 200) + 0.5
    theta = np.where(np.arange(200) % 2 == 0, 0.0, math.pi / 2)
    rects = np.column_stack([cx, cy, theta, np.full(200, 24.0), np.full(200, 24.0)])
    j = np.arange(24) - 11.5
    for dtype in (torch.float64, torch.float32):
        _, valid = crop_rectangles(torch.from_numpy(img).to(dtype), torch.from_numpy(mask), torch.from_numpy(rects).to(dtype))
        for n in range(200):
            a, b = j[None, :], j[:, None]  # crop column along u, row along v
            c, s = (1.0, 0.0) if theta[n] == 0 else (0.0, 1.0)
            px = np.rint(cx[n] + a * c - b * s).astype(int)
            py = np.rint(cy[n] + a * s + b * c).astype(int)
            np.testing.assert_array_equal(valid[n].numpy(), mask[0, py, px], err_msg=f"{dtype} rect {n}")


def test_outside_image_is_masked():
    img = np.ones((1, 1, 20, 20))
    mask = np.ones((1, 20, 20), dtype=bool)
    rect = np.array([[0.0, 10.0, 0.0, 12.0, 12.0]])  # left half outside
    crops, cmask = run(img, mask, rect, size=12)
    # crop column j samples x = j - 5.5: inside (both neighbours in the image) from x >= 0
    assert cmask[0].all(dim=0).tolist() == [False] * 6 + [True] * 6
    assert bool((crops[0, 0, :, :5] == 0).all())  # no neighbour inside: exactly the zero padding
    assert crops[0, 0, 0, 5].item() == pytest.approx(0.5)  # half the weight inside


def test_turn_by_pi_flips_the_crop(scene):
    img, mask, rects, bi = scene
    crops, cmask = run(img, mask, rects, bi)
    turned = rects.copy()
    turned[:, 2] += math.pi
    crops_t, cmask_t = run(img, mask, turned, bi)
    torch.testing.assert_close(crops_t, crops.flip(-1, -2), atol=1e-10, rtol=0)
    # only sample points within rounding of a pixel-centre line may flip validity
    assert (cmask_t != cmask.flip(-1, -2)).float().mean() < 1e-3


def test_float32_matches_float64(scene):
    img, mask, rects, bi = scene
    c64, m64 = run(img, mask, rects, bi)
    c32, m32 = run(img.astype(np.float32), mask, rects.astype(np.float32), bi)
    assert c32.dtype == torch.float32
    torch.testing.assert_close(c32.double(), c64, atol=1e-4, rtol=0)
    assert (m32 != m64).float().mean() < 1e-3  # only knife-edge samples may flip


def test_single_image_without_batch_index_and_module_equals_function(scene):
    img, mask, rects, _ = scene
    c1, m1 = run(img[:1], mask[:1], rects)
    c2, m2 = run(img[:1], mask[:1], rects, np.zeros(40, dtype=np.int64))
    assert torch.equal(c1, c2) and torch.equal(m1, m2)
    mod = RectangleCrops(size=16, chunk_size=5)
    assert "size=16" in repr(mod) and "chunk_size=5" in repr(mod)
    c3, m3 = mod(torch.from_numpy(img[:1]), torch.from_numpy(mask[:1]), torch.from_numpy(rects))
    c4, m4 = run(img[:1], mask[:1], rects, size=16, chunk_size=5)
    assert c3.shape == (40, 4, 16, 16)
    assert torch.equal(c3, c4) and torch.equal(m3, m4)


def test_empty_and_unbalanced_batches():
    rng = np.random.default_rng(6)
    img = rng.random((4, 2, 20, 30))
    mask = np.ones((4, 20, 30), dtype=bool)
    c, m = run(img, mask, np.zeros((0, 5)), np.zeros(0, dtype=np.int64))
    assert c.shape == (0, 2, 24, 24) and m.shape == (0, 24, 24)
    rects = random_rects(rng, 30, 20, 30)
    bi = np.array([3] * 25 + [0] * 5)  # one image with most rectangles, one image with none
    crops, cmask = run(img, mask, rects, bi, chunk_size=8)
    ref, ref_mask = crop_rectangles_exact(img, mask, rects, bi, size=24)
    np.testing.assert_allclose(crops.numpy(), ref, atol=1e-12, rtol=0)
    np.testing.assert_array_equal(cmask.numpy(), ref_mask)


def test_errors():
    ch = torch.zeros(2, 3, 10, 10)
    mk = torch.ones(2, 10, 10, dtype=torch.bool)
    r = torch.tensor([[5.0, 5.0, 0.0, 4.0, 4.0]] * 3)
    bi = torch.tensor([0, 1, 1])
    with pytest.raises(ShapeError, match="channels must have shape"):
        crop_rectangles(ch[0], mk, r, bi)
    with pytest.raises(DTypeError, match="channels must be float32 or float64"):
        crop_rectangles(ch.half(), mk, r, bi)
    with pytest.raises(DTypeError, match="mask must be a bool tensor"):
        crop_rectangles(ch, mk.float(), r, bi)
    with pytest.raises(ShapeError, match=r"mask must have shape \(B, H, W\) = \(2, 10, 10\) to match channels \(2, 3, 10, 10\), got \(2, 10, 9\)"):
        crop_rectangles(ch, mk[..., :9], r, bi)
    with pytest.raises(ShapeError, match="rects must have shape"):
        crop_rectangles(ch, mk, r[:, :4], bi)
    with pytest.raises(DTypeError, match="rects must be a float tensor"):
        crop_rectangles(ch, mk, r.long(), bi)
    with pytest.raises(ValueError, match="batch_index is required"):
        crop_rectangles(ch, mk, r)
    with pytest.raises(ShapeError, match="batch_index must have shape"):
        crop_rectangles(ch, mk, r, bi[:2])
    with pytest.raises(DTypeError, match="batch_index must be an integer tensor"):
        crop_rectangles(ch, mk, r, bi.float())
    with pytest.raises(ValueError, match=r"rectangle\(s\) \[1\] have \[2\]"):
        crop_rectangles(ch, mk, r, torch.tensor([0, 2, 1]))
    with pytest.raises(ValueError, match=r"rectangle\(s\) \[0\] have \[-1\]"):
        crop_rectangles(ch, mk, r, torch.tensor([-1, 0, 1]))
    nan_ch = ch.clone()
    nan_ch[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="channels contain NaN/inf"):
        crop_rectangles(nan_ch, mk, r, bi)
    bad = r.clone()
    bad[1, 3] = 0.0
    bad[2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"2 rectangle\(s\) have NaN/inf entries or zero area .*indices \[1, 2\]"):
        crop_rectangles(ch, mk, bad, bi)
    with pytest.raises(ValueError, match="size must be a positive integer"):
        crop_rectangles(ch, mk, r, bi, size=0)
    with pytest.raises(ValueError, match="chunk_size must be a positive integer"):
        crop_rectangles(ch, mk, r, bi, chunk_size=0)
    with pytest.raises(ValueError, match="size must be a positive integer"):
        RectangleCrops(size=-1)
    assert MASK_TOLERANCE == 1e-3
