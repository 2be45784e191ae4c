"""GraspNet: target maps, decoding, views, and the DLSR initialization equal to the stack's codes."""

import math

import pytest
import torch
import torch.nn.functional as F

from dlsr_torch.errors import ConfigError, ShapeError
from dlsr_torch.graspnet import GraspNet, decode_grasps, grasp_targets, image_view, threshold_crelu
from dlsr_torch.graspnet.targets import SIZE_NORM
from dlsr_torch.stacking import LayerConfig, StackedDLSR


def test_targets_fill_the_central_third_of_the_opening():
    rect = torch.tensor([[20.0, 30.0, 0.0, 12.0, 18.0]])  # plate edge along x (w = 12), opening along y (h = 18)
    t = grasp_targets(rect, 64, 64)
    q = t[0] > 0
    ys, xs = q.nonzero(as_tuple=True)
    assert xs.min() == 14 and xs.max() == 26  # |x - 20| <= 6
    assert ys.min() == 27 and ys.max() == 33  # |y - 30| <= 18 / 6 = 3
    assert torch.allclose(t[1][q], torch.ones(1)) and torch.allclose(t[2][q], torch.zeros(1))
    assert torch.allclose(t[3][q], torch.tensor(12 / SIZE_NORM)) and torch.allclose(t[4][q], torch.tensor(18 / SIZE_NORM))
    assert (t[:, ~q] == 0).all()
    turned = grasp_targets(torch.tensor([[20.0, 30.0, math.pi / 4, 12.0, 18.0]]), 64, 64)
    assert torch.allclose(turned[2][turned[0] > 0], torch.ones(1), atol=1e-6)  # sin 2t = 1
    assert grasp_targets(torch.zeros(0, 5), 8, 8).abs().sum() == 0


def test_decode_reads_the_peak_and_its_maps():
    maps = torch.full((1, 5, 40, 40), -10.0)
    maps[0, 0, 10, 25] = 10.0
    theta = 0.3
    maps[0, 1], maps[0, 2] = math.cos(2 * theta), math.sin(2 * theta)
    maps[0, 3], maps[0, 4] = 0.2, 0.1
    rects, scores = decode_grasps(maps, top_k=3)
    assert rects.shape == (1, 3, 5) and scores[0, 0] >= scores[0, 1]
    assert rects[0, 0, :2].tolist() == [25.0, 10.0]
    assert rects[0, 0, 2].item() == pytest.approx(theta, abs=1e-6)
    assert rects[0, 0, 3].item() == pytest.approx(0.2 * SIZE_NORM) and rects[0, 0, 4].item() == pytest.approx(0.1 * SIZE_NORM)
    valid = torch.ones(1, 40, 40, dtype=torch.bool)
    valid[0, :20] = False  # the peak is masked out: another position wins
    assert decode_grasps(maps, top_k=1, valid=valid)[0][0, 0, 1] >= 20


def test_decode_leaves_invalid_pixels_out_before_the_peak_test():
    from dlsr_torch.errors import DTypeError, ShapeError

    maps = torch.full((1, 5, 16, 16), -10.0)
    maps[0, 0, 8, 8], maps[0, 0, 8, 9], maps[0, 0, 2, 2] = 5.0, 4.0, 1.0
    valid = torch.ones(1, 16, 16, dtype=torch.bool)
    valid[0, 8, 8] = False  # missing depth at the highest logit: its valid neighbour must still win
    rects, scores = decode_grasps(maps, top_k=2, sigma=0, valid=valid)
    assert rects[0, 0, :2].tolist() == [9.0, 8.0] and rects[0, 1, :2].tolist() == [2.0, 2.0]
    # nothing valid: no detection, every score -inf
    rects, scores = decode_grasps(maps, top_k=3, sigma=0, valid=torch.zeros(1, 16, 16, dtype=torch.bool))
    assert torch.isinf(scores).all() and (scores < 0).all()
    with pytest.raises(ShapeError, match="maps must have shape"):
        decode_grasps(maps[0])
    with pytest.raises(ShapeError, match="valid must have shape"):
        decode_grasps(maps, valid=valid[:, None])
    with pytest.raises(DTypeError, match="valid must be a bool tensor"):
        decode_grasps(maps, valid=valid.float())


def test_view_coordinates_round_trip(synthetic_root):
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.geometry import corners_to_centre

    s = CornellDataset(synthetic_root)[0]
    v = image_view(s.rgb, s.depth, s.depth_mask, size=320, scale=0.5)
    assert v.channels.shape == (8, 160, 160) and v.mask.shape == (160, 160) and v.mask.dtype == torch.bool
    r = corners_to_centre(s.positives.double())
    assert torch.allclose(v.to_image(v.to_view(r)), r)
    # the view's pixels are the image's channels, averaged 2x2
    from dlsr_torch.channels import rgbd_to_channels

    ch, m = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
    ox, oy = v.origin
    block = ch[0, :, oy : oy + 2, ox : ox + 2]
    if m[0, oy : oy + 2, ox : ox + 2].all():
        assert torch.allclose(v.channels[:, 0, 0], block.mean(dim=(1, 2)), atol=1e-5)
    with pytest.raises(ConfigError, match="view size"):
        image_view(s.rgb, s.depth, s.depth_mask, size=1000)


@pytest.mark.parametrize("scale", [0.5, 0.25])
def test_view_coordinates_put_a_view_pixel_where_its_content_is(synthetic_root, scale, monkeypatch):
    """Area resampling: view pixel j holds image pixels origin + j / s .. origin + (j + 1) / s,
    centred at image x = origin + (j + 0.5) / s - 0.5 (it was mapped to origin + j / s: 0.5 px
    off at scale 0.5, 1.5 px at 0.25)."""
    from types import SimpleNamespace

    from dlsr_torch.data import CornellDataset
    from dlsr_torch.detection import region

    s = CornellDataset(synthetic_root)[0]
    h, w = s.depth.shape
    monkeypatch.setattr(region, "search_region", lambda *a, **k: SimpleNamespace(box=(100, 90, 300, 290)))  # a view at (100, 90)
    rgb = s.rgb.clone()
    rgb[0] = (torch.arange(w) - 100).clamp(0, 255).to(torch.uint8)[None].expand(h, w)  # red = the column, from the view's left
    rgb[1] = (torch.arange(h) - 90).clamp(0, 255).to(torch.uint8)[:, None].expand(h, w)  # green = the row
    filled = torch.where(s.depth_mask, s.depth, s.depth[s.depth_mask].median())  # every pixel valid: plain area means
    v = image_view(rgb, filled, torch.ones_like(s.depth_mask), size=200, scale=scale)
    assert v.origin == (100, 90)
    j = torch.arange(3, 12, dtype=torch.float64)
    rects = torch.zeros(9, 5, dtype=torch.float64)
    rects[:, 0], rects[:, 1] = j, j.flip(0)
    content_x = v.channels[0, rects[:, 1].long(), rects[:, 0].long()].double() * 255 + 100
    content_y = v.channels[1, rects[:, 1].long(), rects[:, 0].long()].double() * 255 + 90
    back = v.to_image(rects)
    torch.testing.assert_close(back[:, 0], content_x, atol=1e-3, rtol=0)
    torch.testing.assert_close(back[:, 1], content_y, atol=1e-3, rtol=0)
    torch.testing.assert_close(v.to_view(back), rects)


@pytest.fixture(scope="module")
def stack_and_windows(synthetic_root):
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.data import CornellDataset

    ds = CornellDataset(synthetic_root)
    wins, masks = [], []
    for i in range(3):
        s = ds[i]
        ch, m = rgbd_to_channels(s.rgb, s.depth, s.depth_mask)
        for y in range(100, 300, 40):
            for x in range(150, 450, 40):
                wins.append(ch[0, :, y : y + 24, x : x + 24])
                masks.append(m[0, y : y + 24, x : x + 24])
    wins, masks = torch.stack(wins), torch.stack(masks)
    layers = [
        LayerConfig(n_channels=8, patch_size=6, n_components=12, learner="nkm", coder="st", tau=0.2, pool_size=3, pool_stride=2,
                    learner_kwargs={"max_iter": 5}),
        LayerConfig(n_channels=24, patch_size=2, n_components=10, learner="nkm", coder="st", tau=0.1, learner_kwargs={"max_iter": 5}),
    ]
    return StackedDLSR(layers).fit(wins, masks), wins, masks


def test_load_stack_gives_the_stack_codes(stack_and_windows):
    stack, wins, masks = stack_and_windows
    net = GraspNet(12, 10)
    mean, std = torch.rand(8), 0.5 + torch.rand(8)
    net.set_input_stats(mean, std).load_stack(stack)
    assert (net.tau1, net.tau2) == (0.2, 0.1)
    full = masks.all(dim=(1, 2))
    x, m = wins[full][:4].double(), masks[full][:4]
    net = net.double()
    a = net.conv1(F.pad(net.normalize(x, m), (2, 3, 2, 3)))[:, :, 2:21, 2:21]  # positions of the 19x19 valid patches
    codes, _ = stack.layers[0].encode(x, m)
    # ST codes = soft-thresholded correlations; compare the split forms (float32 folded weights)
    ref = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=1)
    assert torch.allclose(threshold_crelu(a, net.tau1), ref, atol=2e-4, rtol=1e-4)
    # layer 2: conv2 on layer 1's pooled maps = the stack's layer-2 codes
    pooled, valid = stack.layers[0].pool(codes, torch.ones_like(codes[:, 0], dtype=torch.bool))
    c2, _ = stack.layers[1].encode(pooled, valid)
    a2 = net.conv2(pooled)
    assert torch.allclose(threshold_crelu(a2, net.tau2), torch.cat([c2.clamp_min(0), (-c2).clamp_min(0)], dim=1), atol=2e-4, rtol=1e-4)


def test_network_shapes_and_errors(stack_and_windows):
    stack, _, _ = stack_and_windows
    net = GraspNet(12, 10, head_channels=8)
    assert net(torch.zeros(2, 8, 32, 32)).shape == (2, 5, 32, 32)
    with pytest.raises(ShapeError, match="multiple of 4"):
        net(torch.zeros(1, 8, 30, 30))
    with pytest.raises(ConfigError, match="atoms"):
        GraspNet(16, 10).load_stack(stack)
    with pytest.raises(ConfigError, match="k1"):
        GraspNet(0, 4)
    kmt = StackedDLSR([LayerConfig(n_components=12, coder="n", pool_size=3, pool_stride=2), LayerConfig(n_channels=24, patch_size=2, n_components=10, coder="st")])
    kmt.load_state_dict(stack.state_dict())
    with pytest.raises(ConfigError, match="'kmt'"):
        GraspNet(12, 10).load_stack(kmt)
    # a stack whose first layer normalizes each patch: the network's convolutions cannot
    normed = StackedDLSR([LayerConfig(n_components=12, coder="st", tau=0.2, pool_size=3, pool_stride=2, patch_norm="standardize"),
                          LayerConfig(n_channels=24, patch_size=2, n_components=10, coder="st")])
    normed.load_state_dict(stack.state_dict())
    with pytest.raises(ConfigError, match=r"layer 1 .*patch_norm='standardize'"):
        GraspNet(12, 10).load_stack(normed)
    # layer 2's atoms were learned on 3 x 3 / 2 pooled maps: a stack pooling otherwise is refused
    unpooled = StackedDLSR([LayerConfig(n_components=12, coder="st", tau=0.2), LayerConfig(n_channels=24, patch_size=2, n_components=10, coder="st")])
    unpooled.load_state_dict(stack.state_dict())
    with pytest.raises(ConfigError, match="the stack's layer 1 pools 1x1 with stride 1"):
        GraspNet(12, 10).load_stack(unpooled)
    # the statistics are folded into conv1 at load: setting them afterwards is refused
    loaded = GraspNet(12, 10).load_stack(stack)
    with pytest.raises(ConfigError, match="set_input_stats after load_stack"):
        loaded.set_input_stats(torch.zeros(8), torch.ones(8))
    with pytest.raises(ShapeError, match="mean must have shape"):
        GraspNet(12, 10).set_input_stats(torch.zeros(7), torch.ones(7))
    for bad in (float("nan"), -0.1, float("inf")):
        with pytest.raises(ConfigError, match="tau1 must be a finite number >= 0"):
            GraspNet(12, 10, tau1=bad)
