"""Synthetic RGB-D grasp scenes and the Cornell-layout writer."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from dlsr_torch.data import (
    SHAPES,
    CornellDataset,
    generate_scene,
    object_wise_folds,
    synthetic_image_ids,
    synthetic_object,
    write_synthetic_dataset,
)
from dlsr_torch.errors import ConfigError
from dlsr_torch.geometry import corners_to_centre, rectangularity_error

SEEDS = range(6)


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(s) for s in SEEDS]


def _at(t: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Values of an (H, W) tensor at rounded (x, y) points (N, 2)."""
    col = xy[:, 0].round().long().clamp(0, t.shape[1] - 1)
    row = xy[:, 1].round().long().clamp(0, t.shape[0] - 1)
    return t[row, col]


def test_shapes_dtypes_and_ranges(scenes):
    for s in scenes:
        assert s.rgb.shape == (3, 480, 640) and s.rgb.dtype == torch.uint8
        assert s.depth.shape == (480, 640) and s.depth.dtype == torch.float32
        assert s.depth_mask.dtype == torch.bool and s.labels.dtype == torch.int64
        assert s.positives.dtype == torch.float64 and s.positives.shape[1:] == (4, 2)
        assert s.negatives.dtype == torch.float64 and s.negatives.shape[1:] == (4, 2)
        assert 5 <= s.positives.shape[0] <= 13 and 3 <= s.negatives.shape[0] <= 6
        valid = s.depth[s.depth_mask]
        # a table at z = 0.7-0.9 m, objects above it; depth is the range along the ray, up to
        # 1.21 z in the image corners with the default Kinect intrinsics
        assert valid.min() > 0.4 and valid.max() < 1.05 * 1.21
        assert torch.all(s.depth[~s.depth_mask] == 0)
        assert 0 < (~s.depth_mask).float().mean() < 0.2  # Kinect-like holes, not too many
        assert s.category == s.objects[0].category and s.object_id >= 0
        assert torch.isfinite(s.depth).all()


def test_deterministic_for_a_seed():
    a, b, c = generate_scene(11), generate_scene(11), generate_scene(12)
    for name in ("rgb", "depth", "depth_mask", "positives", "negatives", "labels"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not torch.equal(a.rgb, c.rgb)
    torch.manual_seed(999)  # global state plays no part
    assert torch.equal(generate_scene(11).depth, a.depth)


def test_rectangles_inside_image_and_rectangular(scenes):
    for s in scenes:
        for r in (s.positives, s.negatives):
            assert (r[..., 0] >= 0).all() and (r[..., 0] <= 639).all()
            assert (r[..., 1] >= 0).all() and (r[..., 1] <= 479).all()
            assert (rectangularity_error(r) < 1e-3).all()  # rounded to 3 decimals only


def test_positives_lie_on_objects_and_the_gripper_fits(scenes):
    for s in scenes:
        centre = corners_to_centre(s.positives)
        label = _at(s.labels, centre[:, :2])
        assert (label >= 0).all(), "every positive is centred on an object"
        # Above the table: the noise-free table is at least 1.4 cm further than the object top.
        height = _at(s.table_depth, centre[:, :2]) - _at(s.depth, centre[:, :2])
        on = _at(s.depth_mask, centre[:, :2])
        assert (height[on] > 0.012).all()
        # The opening is wider than the object's narrow dimension (its diameter for a disc).
        spec = s.objects[0]
        main = label == 0
        assert main.sum() >= 5
        assert (centre[main, 4] > spec.width).all()


def test_plates_parallel_to_long_axis():
    # A long bar: the plate edge p0 -> p1 follows the bar, within the +-10 deg jitter.
    bar_id = SHAPES.index("bar")
    s = generate_scene(3, object_id=bar_id, n_objects=1)
    assert s.objects[0].shape == "bar"
    ys, xs = torch.nonzero(s.labels == 0, as_tuple=True)
    pts = torch.stack([xs, ys], 1).double()
    pts = pts - pts.mean(0)
    axis = torch.linalg.eigh(pts.T @ pts).eigenvectors[:, -1]
    phi = math.atan2(axis[1].item(), axis[0].item())
    theta = corners_to_centre(s.positives)[:, 2]
    diff = torch.remainder(theta - phi + math.pi / 2, math.pi) - math.pi / 2
    assert diff.abs().max() < math.radians(11)


def test_some_negatives_on_the_bare_table(scenes):
    for s in scenes:
        centre = corners_to_centre(s.negatives)[:, :2]
        on_table = _at(s.labels, centre) < 0
        assert on_table.any()
        # There the depth is the table's (up to noise), not an object's.
        valid = on_table & _at(s.depth_mask, centre)
        gap = (_at(s.table_depth, centre) - _at(s.depth, centre))[valid]
        assert (gap.abs() < 0.01).all()


def test_ir_shadow_left_of_objects():
    s = generate_scene(4, n_objects=1)
    obj = s.labels == 0
    rows = torch.nonzero(obj.any(1)).squeeze(1)
    left = obj[rows].float().argmax(1) - 1  # the pixel just left of the object on each row
    keep = left >= 0
    missing = ~s.depth_mask[rows[keep], left[keep]]
    assert missing.float().mean() > 0.95


def test_object_identity_is_stable():
    a, b = synthetic_object(7, family_seed=1), synthetic_object(7, family_seed=1)
    assert a == b and a != synthetic_object(7, family_seed=2)
    assert {synthetic_object(i).shape for i in range(5)} == set(SHAPES)
    s1 = generate_scene(1, object_id=7, family_seed=1)
    s2 = generate_scene(2, object_id=7, family_seed=1)
    assert s1.objects[0] == s2.objects[0] and s1.object_id == s2.object_id == 7


def test_image_ids_follow_cornell():
    ids = synthetic_image_ids(885)
    assert ids[0] == "0100" and ids[849] == "0949" and ids[850] == "1000" and ids[-1] == "1034"
    with pytest.raises(ConfigError, match="n_images must be between 1 and"):
        synthetic_image_ids(0)


def test_errors(tmp_path):
    with pytest.raises(ConfigError, match="depth_format must be"):
        write_synthetic_dataset(tmp_path, 2, depth_format="png")
    with pytest.raises(ConfigError, match="n_objects must be between 1 and n_images=2"):
        write_synthetic_dataset(tmp_path, 2, n_objects=3)
    with pytest.raises(ConfigError, match="at least 240x320"):
        generate_scene(0, height=100, width=100)
    with pytest.raises(ConfigError, match="n_objects must be 1, 2 or 3"):
        generate_scene(0, n_objects=4)
    # a bad seed is named, and nothing is written for it
    with pytest.raises(ConfigError, match="seed must be an integer >= 0"):
        write_synthetic_dataset(tmp_path / "neg", 2, seed=-1)
    assert not (tmp_path / "neg").exists()
    with pytest.raises(ConfigError, match="family_seed must be an integer >= 0"):
        generate_scene(0, family_seed=-3)
    with pytest.raises(ConfigError, match="seed must be an integer >= 0"):
        generate_scene([1, -2])
    generate_scene([1, 2], height=240, width=320)  # a sequence seed, as write_synthetic_dataset passes


def test_writing_over_another_dataset_is_refused(tmp_path):
    root = write_synthetic_dataset(tmp_path / "s", 4, seed=0, height=240, width=320)
    first = (root / "01" / "pcd0100r.png").read_bytes()
    write_synthetic_dataset(root, 4, seed=0, height=240, width=320)  # a re-run replaces every file
    assert CornellDataset(root).summary()["n_images"] == 4
    with pytest.raises(ConfigError, match=r"already holds 8 Cornell file\(s\).*01/pcd0102cneg.txt"):
        write_synthetic_dataset(root, 2, seed=1, height=240, width=320)  # fewer ids: 0102-0103 (4 files each) would stay
    with pytest.raises(ConfigError, match="already holds 4 Cornell file"):
        write_synthetic_dataset(root, 4, seed=1, depth_format="pcd", height=240, width=320)  # the tiffs would stay
    # refused before anything was written: the first dataset is intact
    assert (root / "01" / "pcd0100r.png").read_bytes() == first
    ds = CornellDataset(root)
    assert ds.summary()["n_images"] == 4 and ds.summary()["n_objects"] is not None
    write_synthetic_dataset(root, 6, seed=0, height=240, width=320)  # more ids: every old file replaced
    assert CornellDataset(root).summary()["n_images"] == 6


def test_writing_over_a_flat_dataset_or_a_real_mapping_is_refused(tmp_path):
    """A flat Cornell folder of the same ids (pcd0100* beside where 01/pcd0100* would go) and a
    mapping file the write did not make are refused before anything is written."""
    flat = tmp_path / "flat"
    root = write_synthetic_dataset(tmp_path / "s", 3, seed=0, height=240, width=320)
    flat.mkdir()
    for p in sorted((root / "01").iterdir()):  # the same ids, flat in the root
        (flat / p.name).write_bytes(p.read_bytes())
    real = "0100 26 Remote_Controller pcdb_0002\n0101 26 Remote_Controller pcdb_0002\n0102 27 Bowl pcdb_0003\n"
    (flat / "cgd_objects.txt").write_text(real)
    before = {p.name: p.read_bytes() for p in flat.iterdir()}
    with pytest.raises(ConfigError, match=r"already holds 12 Cornell file\(s\).*\(pcd0100cneg.txt, pcd0100cpos.txt"):
        write_synthetic_dataset(flat, 3, seed=0, height=240, width=320)
    assert {p.name: p.read_bytes() for p in flat.iterdir()} == before  # nothing written, the mapping kept
    assert CornellDataset(flat).summary()["n_images"] == 3
    # a mapping of another dataset, alone in the folder: replacing it would lose it
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "cgd_objects.txt").write_text(real)
    with pytest.raises(ConfigError, match=r"alone/cgd_objects.txt is not the object mapping of an earlier synthetic write"):
        write_synthetic_dataset(alone, 3, seed=0, height=240, width=320)
    assert sorted(p.name for p in alone.iterdir()) == ["cgd_objects.txt"] and (alone / "cgd_objects.txt").read_text() == real
    # a file where the folder 01/ goes
    blocked = tmp_path / "blocked"
    blocked.mkdir()
    (blocked / "01").write_text("x")
    with pytest.raises(ConfigError, match=r"blocked/01 is a file, where this write puts the images 01/pcdXXXX"):
        write_synthetic_dataset(blocked, 3, seed=0, height=240, width=320)
    # the write's own earlier mapping is replaced, as before
    write_synthetic_dataset(root, 5, seed=1, height=240, width=320)
    assert CornellDataset(root).summary()["n_images"] == 5


def test_written_dataset_reads_back(tmp_path):
    root = write_synthetic_dataset(tmp_path / "synth", 6, seed=5, depth_format="both", height=240, width=320)
    assert sorted(p.name for p in root.iterdir()) == ["01", "cgd_objects.txt"]
    assert len(list((root / "01").iterdir())) == 6 * 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing dropped, nothing to warn about
        by_tiff = CornellDataset(root, depth_source="tiff")
        by_pcd = CornellDataset(root, depth_source="pcd")
    assert by_tiff.image_ids == [f"{i:04d}" for i in range(100, 106)]
    summary = by_tiff.summary()
    assert summary["n_images"] == 6 and summary["n_dropped"] == 0 and summary["n_objects"] == 5
    for i in range(6):
        scene = generate_scene([5, i], 240, 320, object_id=by_tiff.object_ids[i], family_seed=5)
        for ds, atol in ((by_tiff, 0.0), (by_pcd, 1e-6)):
            s = ds[i]
            assert torch.equal(s.rgb, scene.rgb)
            assert torch.equal(s.depth_mask, scene.depth_mask)
            torch.testing.assert_close(s.depth, scene.depth, atol=atol, rtol=0)
            torch.testing.assert_close(s.positives, scene.positives, atol=1e-9, rtol=0)
            torch.testing.assert_close(s.negatives, scene.negatives, atol=1e-9, rtol=0)
            assert s.category == scene.category
    folds = object_wise_folds(by_tiff.object_ids, n_folds=5)
    assert len(folds) == 5


def test_depth_is_range_so_the_table_is_a_plane_in_3d(scenes):
    """The channels read depth as range along the pixel ray; back-projected, the noise-free
    synthetic table must then be a plane (as a real table is)."""
    from dlsr_torch.channels.camera import CameraIntrinsics

    s = scenes[0]
    h, w = s.table_depth.shape
    cam = CameraIntrinsics().scaled(h, w)
    rays = cam.rays(h, w, normalize=True).double()
    pts = (s.table_depth.double()[None] * rays).reshape(3, -1).T
    a = torch.cat([pts, torch.ones(len(pts), 1, dtype=torch.float64)], dim=1)
    # the smallest singular value of [P, 1] is ~0 iff the points lie on one plane
    sv = torch.linalg.svdvals(a[::97])
    assert sv[-1] / sv[0] < 1e-5  # z linear in the pixel (not a plane) gives ~4e-4
