"""Symmetry copies of crops: the 180-degree turn is the crop of the turned rectangle, the mirror is
the crop of the mirrored image with the normals reflected, and the copies stack as documented."""

from __future__ import annotations

import math

import pytest
import torch

from dlsr_torch.crops import check_augment, crop_rectangles, mirror_crops, n_copies, symmetry_copies, turn_crops
from dlsr_torch.errors import ConfigError


def _image(seed: int = 0, h: int = 60, w: int = 80):
    g = torch.Generator().manual_seed(seed)
    channels = torch.rand(1, 8, h, w, generator=g, dtype=torch.float64)
    mask = torch.rand(1, h, w, generator=g) > 0.1
    return channels, mask


def test_turn_is_the_crop_of_the_rectangle_turned_by_180_degrees():
    channels, mask = _image()
    rects = torch.tensor([[40.0, 30.0, 0.3, 30.0, 18.0], [35.5, 28.0, -1.2, 14.0, 26.0]], dtype=torch.float64)
    crops, cmask = crop_rectangles(channels, mask, rects, None, size=24)
    turned = rects.clone()
    turned[:, 2] += math.pi
    want, want_mask = crop_rectangles(channels, mask, turned, None, size=24)
    got, got_mask = turn_crops(crops, cmask)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    assert torch.equal(got_mask, want_mask)


@pytest.mark.parametrize("theta, flip_dim, normal", [(0.0, -1, 5), (math.pi / 2, -2, 6)])
def test_mirror_is_the_crop_of_the_mirrored_image(theta, flip_dim, normal):
    """At theta = 0 the plate edge u is the image x axis: mirroring the crop is mirroring the image
    left-right about the rectangle's centre, with Nx negated; at 90 degrees, up-down with Ny."""
    channels, mask = _image(1)
    h, w = channels.shape[-2:]
    rect = torch.tensor([[41.0, 29.0, theta, 30.0, 20.0]], dtype=torch.float64)
    crops, cmask = crop_rectangles(channels, mask, rect, None, size=24)
    mirrored = channels.flip(flip_dim).clone()
    mirrored[:, normal] *= -1
    other = rect.clone()
    if flip_dim == -1:
        other[:, 0] = w - 1 - rect[:, 0]
    else:
        other[:, 1] = h - 1 - rect[:, 1]
    want, want_mask = crop_rectangles(mirrored, mask.flip(flip_dim), other, None, size=24)
    got, got_mask = mirror_crops(crops, cmask, rect[:, 2])
    torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    assert torch.equal(got_mask, want_mask)


def test_mirror_reflects_the_normal_along_the_plate_edge_only():
    g = torch.Generator().manual_seed(2)
    crops = torch.randn(5, 8, 6, 6, generator=g, dtype=torch.float64)
    mask = torch.rand(5, 6, 6, generator=g) > 0.3
    theta = torch.tensor([0.0, 0.4, -1.1, 1.5, -0.7], dtype=torch.float64)
    got, got_mask = mirror_crops(crops, mask, theta)
    u = torch.stack([theta.cos(), theta.sin()], 1)[:, :, None, None]
    v = torch.stack([-theta.sin(), theta.cos()], 1)[:, :, None, None]
    n, m = crops.flip(-1)[:, 5:7], got[:, 5:7]
    torch.testing.assert_close((m * u).sum(1), -(n * u).sum(1))
    torch.testing.assert_close((m * v).sum(1), (n * v).sum(1))
    torch.testing.assert_close(got[:, [0, 1, 2, 3, 4, 7]], crops.flip(-1)[:, [0, 1, 2, 3, 4, 7]])
    assert torch.equal(got_mask, mask.flip(-1))
    again, again_mask = mirror_crops(got, got_mask, theta)  # an involution
    torch.testing.assert_close(again, crops)
    assert torch.equal(again_mask, mask)


def test_symmetry_copies_stack_copy_major_with_their_source():
    g = torch.Generator().manual_seed(3)
    crops = torch.randn(3, 8, 6, 6, generator=g)
    mask = torch.rand(3, 6, 6, generator=g) > 0.2
    theta = torch.tensor([0.1, -0.5, 1.0])
    out, out_mask, src = symmetry_copies(crops, mask, theta, ["mirror", "turn"])
    assert out.shape == (12, 8, 6, 6) and out_mask.shape == (12, 6, 6) and n_copies(["turn", "mirror"]) == 4
    assert src.tolist() == [0, 1, 2] * 4
    turned, turned_mask = turn_crops(crops, mask)
    assert torch.equal(out[:3], crops) and torch.equal(out[3:6], turned)
    assert torch.equal(out[6:9], mirror_crops(crops, mask, theta)[0])
    assert torch.equal(out[9:], mirror_crops(turned, turned_mask, theta)[0])
    only, _, src1 = symmetry_copies(crops, mask, None, ["turn"])
    assert only.shape[0] == 6 and src1.tolist() == [0, 1, 2, 0, 1, 2] and n_copies([]) == 1
    same, same_mask, src0 = symmetry_copies(crops, mask, None, [])
    assert torch.equal(same, crops) and torch.equal(same_mask, mask) and src0.tolist() == [0, 1, 2]
    with pytest.raises(ConfigError, match="'mirror' needs each crop's rectangle angle theta"):
        symmetry_copies(crops, mask, None, ["mirror"])


@pytest.mark.parametrize(
    "bad, match",
    [("turn", "augment must be a list"), (["flip"], r"unknown augment \['flip'\]"), (["turn", "turn"], "names a copy twice"),
     (None, "augment must be a list")],
)
def test_check_augment_errors(bad, match):
    with pytest.raises(ConfigError, match=match):
        check_augment(bad)


def test_check_augment_orders_canonically():
    assert check_augment(("mirror", "turn")) == ["turn", "mirror"] and check_augment([]) == []
