import pytest
import torch

from dlsr_torch.errors import ConfigError, DTypeError, ShapeError
from dlsr_torch.patches import PatchExtractor, extract_patches, patch_grid


def _loop_patches(crops, mask, p, stride):
    n, c, s, _ = crops.shape
    out, outm = [], []
    for i in range(n):
        rows, rowsm = [], []
        for r in range(0, s - p + 1, stride):
            for q in range(0, s - p + 1, stride):
                rows.append(crops[i, :, r : r + p, q : q + p].reshape(-1))
                rowsm.append(mask[i, None, r : r + p, q : q + p].expand(c, p, p).reshape(-1))
        out.append(torch.stack(rows))
        outm.append(torch.stack(rowsm))
    return torch.stack(out), torch.stack(outm)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("stride", [1, 2])
def test_matches_loop_and_conv_order(dtype, stride):
    g = torch.Generator().manual_seed(1)
    crops = torch.randn(3, 8, 24, 24, generator=g, dtype=dtype)
    mask = torch.rand(3, 24, 24, generator=g) > 0.2
    patches, pm = extract_patches(crops, mask, 6, stride)
    ref, refm = _loop_patches(crops, mask, 6, stride)
    side = (24 - 6) // stride + 1
    assert patches.shape == (3, side * side, 288) and patches.dtype == dtype
    assert torch.equal(patches, ref) and torch.equal(pm, refm)
    # A (K, P) dictionary reshaped to a conv weight gives the same responses as a matmul.
    d = torch.randn(5, 288, generator=g, dtype=dtype)
    conv = torch.nn.functional.conv2d(crops, d.view(5, 8, 6, 6), stride=stride)
    torch.testing.assert_close(conv.flatten(2).transpose(1, 2), patches @ d.T, atol=1e-4, rtol=1e-4)


def test_grid_matches_positions():
    grid = patch_grid(24, 6, 1)
    assert grid.shape == (361, 2)
    assert grid[0].tolist() == [0, 0] and grid[1].tolist() == [0, 1] and grid[-1].tolist() == [18, 18]
    crops = torch.arange(24 * 24, dtype=torch.float64).view(1, 1, 24, 24)
    patches, _ = extract_patches(crops, None, 6, 3)
    g = patch_grid(24, 6, 3)
    torch.testing.assert_close(patches[0, :, 0], (g[:, 0] * 24 + g[:, 1]).double())


def test_default_mask_all_valid_and_module():
    crops = torch.randn(2, 3, 8, 8)
    p, m = extract_patches(crops)
    assert m.all() and p.shape == (2, 9, 108)
    mod = PatchExtractor(6, 1)
    p2, m2 = mod(crops)
    assert torch.equal(p, p2) and torch.equal(m, m2)
    assert "patch_size=6" in repr(mod)


def test_errors():
    with pytest.raises(ShapeError, match="crops"):
        extract_patches(torch.randn(2, 3, 8, 7))
    with pytest.raises(ShapeError, match="mask"):
        extract_patches(torch.randn(2, 3, 8, 8), torch.ones(2, 7, 8, dtype=torch.bool))
    with pytest.raises(DTypeError, match="mask"):
        extract_patches(torch.randn(2, 3, 8, 8), torch.ones(2, 8, 8))
    with pytest.raises(DTypeError, match="crops"):
        extract_patches(torch.zeros(2, 3, 8, 8, dtype=torch.int64))
    with pytest.raises(ConfigError, match="patch_size"):
        extract_patches(torch.randn(2, 3, 8, 8), patch_size=9)
    with pytest.raises(ConfigError, match="stride"):
        patch_grid(8, 6, 0)
    with pytest.raises(ConfigError, match="patch_size"):
        PatchExtractor(0)
