import pytest
import torch

from dlsr_torch.channels.camera import KINECT_V1, CameraIntrinsics


def test_defaults_are_kinect_v1_at_640x480():
    k = CameraIntrinsics()
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (585.0, 585.0, 320.0, 240.0, 640, 480)
    assert KINECT_V1 == k
    assert torch.equal(k.matrix(), torch.tensor([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]], dtype=torch.float64))


def test_rays_unit_and_through_principal_point():
    k = CameraIntrinsics(fx=500.0, fy=510.0, cx=3.0, cy=2.0, width=8, height=6)
    r = k.rays(6, 8)
    assert r.shape == (3, 6, 8)
    torch.testing.assert_close(r.norm(dim=0), torch.ones(6, 8, dtype=torch.float64))
    torch.testing.assert_close(r[:, 2, 3], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    z1 = k.rays(6, 8, normalize=False)
    assert torch.equal(z1[2], torch.ones(6, 8, dtype=torch.float64))
    assert z1[0, 0, 5].item() == pytest.approx((5 - 3.0) / 500.0)
    assert z1[1, 4, 0].item() == pytest.approx((4 - 2.0) / 510.0)


def test_project_inverts_rays():
    k = CameraIntrinsics()
    pts = k.rays(480, 640) * 1.7
    uv = k.project(pts.permute(1, 2, 0))
    v, u = torch.meshgrid(torch.arange(480.0, dtype=torch.float64), torch.arange(640.0, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(uv, torch.stack([u, v], dim=-1))


def test_scaled_maps_pixel_centres_consistently():
    k = CameraIntrinsics(fx=585.0, fy=580.0, cx=321.0, cy=239.0)
    s = k.scaled(240, 320)
    assert (s.width, s.height) == (320, 240)
    assert s.fx == pytest.approx(292.5) and s.fy == pytest.approx(290.0)
    # the new pixel u' covers old coordinate (u' + 0.5) * 2 - 0.5: same ray
    for u_new in (0, 100, 319):
        u_old = (u_new + 0.5) * 2 - 0.5
        assert (u_new - s.cx) / s.fx == pytest.approx((u_old - k.cx) / k.fx)
    assert k.for_image(480, 640) is k
    assert k.for_image(240, 320) == s


def test_errors():
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        CameraIntrinsics(fx=0.0)
    with pytest.raises(ValueError, match="image size must be positive"):
        CameraIntrinsics(width=0)
    with pytest.raises(ValueError, match="height and width must be positive"):
        KINECT_V1.scaled(0, 10)
    with pytest.raises(ValueError, match="use intrinsics.scaled"):
        KINECT_V1.rays(240, 320)
