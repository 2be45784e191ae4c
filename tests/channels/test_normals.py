import math

import pytest
import torch

from dlsr_torch.channels.camera import CameraIntrinsics
from dlsr_torch.channels.normals import any_normal, depth_normals, depth_to_points, normal_support
from dlsr_torch.errors import DTypeError, ShapeError

K = CameraIntrinsics(fx=120.0, fy=110.0, cx=31.5, cy=23.0, width=64, height=48)


def plane_range(normal, offset, k=K, dtype=torch.float64):
    """Range image of the plane {X : n . X = offset} seen through the pinhole model."""
    n = torch.as_tensor(normal, dtype=dtype)
    n = n / n.norm()
    r = k.rays(k.height, k.width, dtype=dtype)
    return offset / torch.einsum("c,chw->hw", n, r), n


def full(shape):
    return torch.ones(shape, dtype=torch.bool)


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.3, -0.2, -1.0), (-0.5, 0.6, -0.7)])
def test_tilted_plane_recovers_its_normal(normal):
    d, n = plane_range(normal, -1.0)  # n . X = -1 < 0: the normal faces the camera
    assert bool((d > 0).all())
    normals, ok = depth_normals(d[None], full((1, 48, 64)), K)
    assert normals.shape == (1, 3, 48, 64) and ok.shape == (1, 48, 64)
    assert bool(ok.all())
    torch.testing.assert_close(normals[0], n[:, None, None].expand(3, 48, 64), atol=1e-10, rtol=0)


def test_orientation_towards_camera_whatever_the_plane_sign():
    d, n = plane_range((0.2, 0.1, 1.0), 1.0)  # the same plane family written with n . X > 0
    normals, ok = depth_normals(d[None], full((1, 48, 64)), K)
    torch.testing.assert_close(normals[0], -n[:, None, None].expand(3, 48, 64), atol=1e-10, rtol=0)
    pts = depth_to_points(d[None], K)
    assert bool(((normals * pts).sum(dim=1) <= 0).all())


def test_sphere_normals_are_radial():
    centre = torch.tensor([0.02, -0.01, 1.0], dtype=torch.float64)
    radius = 0.5
    r = K.rays(48, 64)
    # nearest intersection of each ray with the sphere: t^2 - 2 t (r . c) + |c|^2 - R^2 = 0
    b = torch.einsum("chw,c->hw", r, centre)
    disc = b**2 - (centre @ centre - radius**2)
    mask = disc > 0
    d = torch.where(mask, b - disc.clamp_min(0).sqrt(), torch.full_like(b, float("nan")))
    normals, ok = depth_normals(d[None], mask[None], K)
    pts = d[None, None] * r[None]
    expected = (pts - centre[None, :, None, None]) / radius  # outward = towards the camera here
    assert bool(ok[0, 10:38, 10:54].all())
    err = (normals - expected)[0].norm(dim=0)
    # the sphere fills the view: central differences inside (O(spacing^2) error), one-sided
    # on the image border (O(spacing), worse but still close)
    assert err[1:-1, 1:-1].max() < 1e-3
    assert err[ok[0]].max() < 2e-2
    assert not torch.isnan(normals).any()


def test_box_two_faces_exact_away_from_the_edge():
    left, n_left = plane_range((-1.0, 0.0, -1.0), -0.8)
    right, n_right = plane_range((1.0, 0.0, -1.0), -0.8)
    # a convex ridge z = 0.8 sqrt(2) + |x| pointing at the camera, its edge at column cx = 31.5:
    # the visible face is the farther plane
    assert bool((left > 0).all() and (right > 0).all())
    d = torch.maximum(left, right)
    normals, ok = depth_normals(d[None], full((1, 48, 64)), K)
    assert bool(ok.all())
    torch.testing.assert_close(normals[0, :, :, :31], n_left[:, None, None].expand(3, 48, 31), atol=1e-10, rtol=0)
    torch.testing.assert_close(normals[0, :, :, 33:], n_right[:, None, None].expand(3, 48, 31), atol=1e-10, rtol=0)
    # at the edge the central difference straddles both faces: a normal between the two
    mid = normals[0, :, 24, 31:33]
    assert bool((mid[0].abs() < n_right[0].abs()).all())


def test_holes_propagate_and_one_sided_differences_stay_exact():
    d, n = plane_range((0.3, -0.2, -1.0), -1.0)
    mask = full((48, 64))
    mask[10:14, 20:30] = False
    mask[30, 40] = False
    d = torch.where(mask, d, torch.full_like(d, float("nan")))  # missing depth may be NaN
    normals, ok = depth_normals(d[None], mask[None], K)
    assert not bool(ok[0][~mask].any())
    assert bool((normals[0][:, ~mask] == 0).all())
    assert bool(ok[0][mask].all())  # every valid pixel still has a neighbour per axis
    torch.testing.assert_close(normals[0][:, mask], n[:, None].expand(3, int(mask.sum())), atol=1e-10, rtol=0)
    assert torch.isfinite(normals).all()


def test_isolated_pixels_have_no_normal():
    d, _ = plane_range((0.0, 0.0, -1.0), -1.0)
    mask = torch.zeros(48, 64, dtype=torch.bool)
    mask[5, 5] = True  # no neighbour at all
    mask[20, 10:15] = True  # a single row: no neighbour along v
    normals, ok = depth_normals(d[None], mask[None], K)
    assert not bool(ok.any())
    assert bool((normals == 0).all())


def test_normal_support_is_where_a_plane_gets_normals():
    """On a plane no tangent pair is degenerate, so the normals exist exactly where the
    neighbour rule says (random holes, borders included)."""
    d, _ = plane_range((0.3, -0.2, -1.0), -1.0)
    g = torch.Generator().manual_seed(0)
    for keep in (0.9, 0.5, 0.25):
        mask = torch.rand(2, 48, 64, generator=g) < keep
        _, ok = depth_normals(d.expand(2, 48, 64), mask, K)
        support = normal_support(mask)
        assert support.dtype == torch.bool and torch.equal(support, ok)
        assert 0 < int(support.sum()) < int(mask.sum())


def test_any_normal_finds_the_degenerate_depth():
    """Depth that passes the neighbour rule may still have no normal: values so small that the
    float32 cross products underflow. The first supported row is checked alone, then the image."""
    k = CameraIntrinsics().scaled(48, 64)
    d, _ = plane_range((0.1, 0.1, -1.0), -1.0, k)
    d = d.float()
    full_mask = full((48, 64))
    assert any_normal(d, full_mask) and any_normal(d, full_mask, k)
    tiny = d * 1e-25
    assert not bool(depth_normals(tiny[None], full_mask[None])[1].any())
    assert not any_normal(tiny, full_mask)
    assert any_normal(tiny, full_mask, dtype=torch.float64)  # float64 keeps them
    # the first supported rows degenerate, the rest fine: found by the whole-image pass
    mixed = torch.where(torch.arange(48)[:, None] < 10, tiny, d)
    ok = depth_normals(mixed[None], full_mask[None])[1][0]
    assert not bool(ok[0].any()) and bool(ok[20:].all())
    assert any_normal(mixed, full_mask)
    # and the other way round: decided by the strip alone, the middle row's normals being the image's
    mixed = torch.where(torch.arange(48)[:, None] >= 10, tiny, d)
    assert any_normal(mixed, full_mask)
    # the neighbour rule: isolated pixels have none
    sparse = torch.zeros(48, 64, dtype=torch.bool)
    sparse[::2, ::2] = True
    assert not any_normal(d, sparse) and not bool(normal_support(sparse[None]).any())
    # a single supported row (the strip at the image's top edge)
    corner = torch.zeros(48, 64, dtype=torch.bool)
    corner[0, :3] = corner[1, 0] = True
    assert any_normal(d, corner) and int(normal_support(corner[None]).sum()) == 1
    with pytest.raises(ShapeError):
        any_normal(d[None], full_mask[None])


def test_batch_is_independent_and_default_intrinsics():
    k = CameraIntrinsics().scaled(48, 64)
    d1, n1 = plane_range((0.1, 0.1, -1.0), -1.0, k)
    d2, n2 = plane_range((-0.2, 0.4, -1.0), -0.7, k)
    normals, ok = depth_normals(torch.stack([d1, d2]), full((2, 48, 64)))  # None -> Kinect scaled
    torch.testing.assert_close(normals[0], n1[:, None, None].expand(3, 48, 64), atol=1e-10, rtol=0)
    torch.testing.assert_close(normals[1], n2[:, None, None].expand(3, 48, 64), atol=1e-10, rtol=0)


def test_float32_matches_float64():
    d, _ = plane_range((0.3, -0.2, -1.0), -1.0)
    d = d * (1 + 0.01 * torch.sin(torch.arange(64, dtype=torch.float64) / 3))  # not a plane
    n64, ok64 = depth_normals(d[None], full((1, 48, 64)), K)
    n32, ok32 = depth_normals(d[None].float(), full((1, 48, 64)), K)
    assert n32.dtype == torch.float32 and n64.dtype == torch.float64
    assert torch.equal(ok32, ok64)
    torch.testing.assert_close(n32.double(), n64, atol=1e-3, rtol=0)


def test_errors():
    d = torch.ones(1, 48, 64, dtype=torch.float64)
    m = full((1, 48, 64))
    with pytest.raises(ShapeError, match="depth must have shape"):
        depth_normals(d[0], m[0], K)
    with pytest.raises(ShapeError, match=r"mask must have the shape of depth \(1, 48, 64\), got \(1, 48, 63\)"):
        depth_normals(d, m[..., :63], K)
    with pytest.raises(DTypeError, match="depth must be float32 or float64"):
        depth_normals(d.half(), m, K)
    with pytest.raises(DTypeError, match="mask must be bool"):
        depth_normals(d, m.float(), K)
    bad = d.clone()
    bad[0, 3, 4] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite or non-positive values where mask is True \(first at index \(0, 3, 4\)"):
        depth_normals(bad, m, K)
    with pytest.raises(ValueError, match="non-positive"):
        depth_normals(d * 0, m, K)
    with pytest.raises(ValueError, match=r"intrinsics.scaled\(48, 64\)"):
        depth_normals(d, m, CameraIntrinsics())
