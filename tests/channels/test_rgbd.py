import numpy as np
import pytest
import torch

from dlsr_torch.channels import BT601, CHANNEL_NAMES, CameraIntrinsics, RGBDChannels, depth_normals, rgbd_to_channels
from dlsr_torch.errors import DTypeError, ShapeError

K = CameraIntrinsics(fx=100.0, fy=100.0, cx=15.5, cy=11.5, width=32, height=24)


def plane(normal=(0.2, -0.3, -1.0), offset=-1.0, dtype=torch.float64):
    n = torch.tensor(normal, dtype=dtype)
    n = n / n.norm()
    return offset / torch.einsum("c,chw->hw", n, K.rays(24, 32, dtype=dtype)), n


def inputs(b=2):
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (b, 3, 24, 32), dtype=torch.uint8, generator=g)
    d, n = plane()
    depth = d.expand(b, 24, 32).clone()
    mask = torch.ones(b, 24, 32, dtype=torch.bool)
    return rgb, depth, mask, n


def test_channel_order_values_and_shapes():
    rgb, depth, mask, n = inputs()
    ch, valid = rgbd_to_channels(rgb, depth, mask, K)
    assert CHANNEL_NAMES == ("R", "G", "B", "K", "D", "Nx", "Ny", "Nz")
    assert ch.shape == (2, 8, 24, 32) and valid.shape == (2, 24, 32)
    assert ch.dtype == torch.float32 and valid.dtype == torch.bool
    torch.testing.assert_close(ch[:, :3], rgb.float() / 255)
    torch.testing.assert_close(ch[:, 4], depth.float())
    torch.testing.assert_close(ch[:, 5:], n.float()[None, :, None, None].expand(2, 3, 24, 32), atol=1e-4, rtol=0)
    assert bool(valid.all())


def test_gray_is_bt601_like_opencv():
    cv2 = pytest.importorskip("cv2")
    rgb, depth, mask, _ = inputs(1)
    ch, _ = rgbd_to_channels(rgb, depth, mask, K, dtype=torch.float64)
    assert BT601 == (0.299, 0.587, 0.114)
    expect = rgb[0].double() / 255
    expect = 0.299 * expect[0] + 0.587 * expect[1] + 0.114 * expect[2]
    torch.testing.assert_close(ch[0, 3], expect, atol=1e-12, rtol=0)
    # OpenCV's own RGB->gray on float images uses the same weights
    img = (rgb[0].permute(1, 2, 0).numpy() / 255).astype(np.float32)
    np.testing.assert_allclose(ch[0, 3].numpy(), cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), atol=1e-6)


def test_unbatched_input_float_rgb_and_default_mask():
    rgb, depth, mask, _ = inputs(1)
    ch1, v1 = rgbd_to_channels(rgb[0], depth[0], mask[0], K)
    ch2, v2 = rgbd_to_channels(rgb.float() / 255, depth, None, K)
    assert ch1.shape == (1, 8, 24, 32) and v1.shape == (1, 24, 32)
    torch.testing.assert_close(ch1, ch2)
    assert torch.equal(v1, v2)


def test_holes_propagate_to_mask_and_zero_depth_and_normals():
    rgb, depth, mask, _ = inputs(1)
    mask[0, 5:8, 5:9] = False
    mask[0, 20, 0:2] = False  # leaves pixel (20, 2)... still has neighbours
    mask[0, 0, 1] = False
    mask[0, 1, 0] = False  # pixel (0, 0): no neighbour along either axis
    depth[0][~mask[0]] = float("nan")
    ch, valid = rgbd_to_channels(rgb, depth, mask, K)
    _, normal_ok = depth_normals(torch.where(mask, depth, 1.0), mask, K)
    assert torch.equal(valid, mask & normal_ok)
    assert not bool(valid[0, 0, 0]) and bool(mask[0, 0, 0])  # valid depth but no normal
    assert torch.isfinite(ch).all()
    assert bool((ch[:, 4:][:, :, ~valid[0]] == 0).all())
    torch.testing.assert_close(ch[0, :3], rgb[0].float() / 255)  # colour kept everywhere


def test_module_equals_function():
    rgb, depth, mask, _ = inputs()
    mod = RGBDChannels(K, dtype=torch.float64)
    assert "dtype=torch.float64" in repr(mod)
    a = mod(rgb, depth, mask)
    b = rgbd_to_channels(rgb, depth, mask, K, dtype=torch.float64)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_float32_vs_float64():
    rgb, depth, mask, _ = inputs()
    depth = depth * (1 + 0.02 * torch.cos(torch.arange(32.0, dtype=torch.float64) / 2))
    c32, v32 = rgbd_to_channels(rgb, depth.float(), mask, K)
    c64, v64 = rgbd_to_channels(rgb, depth, mask, K, dtype=torch.float64)
    assert c32.dtype == torch.float32 and c64.dtype == torch.float64
    assert torch.equal(v32, v64)
    torch.testing.assert_close(c32.double(), c64, atol=1e-4, rtol=0)


def test_errors():
    rgb, depth, mask, _ = inputs()
    with pytest.raises(ShapeError, match=r"rgb \(2, 3, 24, 32\) and depth \(2, 24, 31\) disagree"):
        rgbd_to_channels(rgb, depth[..., :31], mask[..., :31], K)
    with pytest.raises(ShapeError, match=r"mask \(2, 24, 31\) and depth \(2, 24, 32\) must have the same shape"):
        rgbd_to_channels(rgb, depth, mask[..., :31], K)
    with pytest.raises(ShapeError, match="rgb must have 3 channels"):
        rgbd_to_channels(rgb[:, :2], depth, mask, K)
    with pytest.raises(ShapeError, match=r"rgb must have shape \(B, 3, H, W\) or \(3, H, W\)"):
        rgbd_to_channels(rgb[0, 0], depth, mask, K)
    with pytest.raises(DTypeError, match="rgb must be uint8 or float"):
        rgbd_to_channels(rgb.int(), depth, mask, K)
    with pytest.raises(DTypeError, match="depth must be float32 or float64"):
        rgbd_to_channels(rgb, depth.half(), mask, K)
    with pytest.raises(DTypeError, match="mask must be bool"):
        rgbd_to_channels(rgb, depth, mask.int(), K)
    with pytest.raises(DTypeError, match="dtype must be torch.float32 or torch.float64"):
        rgbd_to_channels(rgb, depth, mask, K, dtype=torch.float16)
    with pytest.raises(ValueError, match=r"float rgb must lie in \[0, 1\]"):
        rgbd_to_channels(rgb.float(), depth, mask, K)
    with pytest.raises(ValueError, match="rgb contains NaN"):
        rgbd_to_channels(torch.full((2, 3, 24, 32), float("nan")), depth, mask, K)
    bad = depth.clone()
    bad[1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite or non-positive values where mask is True \(first at index \(1, 2, 3\)"):
        rgbd_to_channels(rgb, bad, mask, K)
    empty = mask.clone()
    empty[1] = False
    with pytest.raises(ValueError, match=r"image\(s\) \[1\] of the batch have no valid depth"):
        rgbd_to_channels(rgb, depth, empty, K)
    sparse = torch.zeros_like(mask)
    sparse[:, ::2, ::2] = True  # valid depth, but no pixel has a valid neighbour
    with pytest.raises(ValueError, match="have valid depth but no valid normal"):
        rgbd_to_channels(rgb, depth, sparse, K)
    with pytest.raises(ValueError, match=r"intrinsics.scaled\(24, 32\)"):
        rgbd_to_channels(rgb, depth, mask, CameraIntrinsics())
    with pytest.raises(DTypeError, match="dtype must be"):
        RGBDChannels(dtype=torch.int32)


def test_real_cornell_image(cornell_root):
    cv2 = pytest.importorskip("cv2")
    bgr = cv2.imread(str(cornell_root / "01" / "pcd0100r.png"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(cornell_root / "01" / "pcd0100d.tiff"), cv2.IMREAD_UNCHANGED)
    assert bgr is not None and depth is not None
    rgb = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1)
    depth = torch.from_numpy(depth.astype(np.float32))
    mask = torch.isfinite(depth) & (depth > 0)
    ch, valid = rgbd_to_channels(rgb, depth, mask)
    assert ch.shape == (1, 8, 480, 640)
    assert torch.isfinite(ch).all()
    assert valid.float().mean() > 0.99  # the d.tiff files are inpainted: almost all valid
    norms = ch[0, 5:].norm(dim=0)
    torch.testing.assert_close(norms[valid[0]], torch.ones(int(valid.sum())), atol=1e-5, rtol=0)
    assert bool((ch[0, 5:][:, ~valid[0]] == 0).all())
    # documented orientation: every normal points towards the camera
    pts = depth[None] * CameraIntrinsics().rays(480, 640, dtype=torch.float32)
    assert bool(((ch[0, 5:] * pts).sum(dim=0)[valid[0]] <= 0).all())
