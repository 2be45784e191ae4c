"""Readers: rectangles, RGB, depth tiff, PCD, object mapping."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dlsr_torch.data import (
    check_depth_values,
    read_depth_tiff,
    read_object_mapping,
    read_pcd,
    read_rectangles,
    read_rgb,
    write_depth_tiff,
    write_pcd,
    write_rectangles,
    write_rgb,
)
from dlsr_torch.data.pcd import CameraIntrinsics
from dlsr_torch.errors import DataFormatError, DroppedRectangleWarning
from dlsr_torch.geometry import centre_to_corners


# ---------------------------------------------------------------- rectangles
def test_read_rectangles_real_file(cornell_root):
    corners, stats = read_rectangles(cornell_root / "01" / "pcd0100cpos.txt")
    assert corners.shape == (4, 4, 2) and corners.dtype == torch.float64
    # First rectangle of the real file, exactly as written.
    expected = torch.tensor([[253, 319.7], [309, 324], [307, 350], [251, 345.7]], dtype=torch.float64)
    assert torch.equal(corners[0], expected)
    assert stats.n_kept == 4 and stats.n_nan == 0 and stats.n_not_rectangular == 0


def test_read_rectangles_nan_rectangle_dropped_whole(cornell_root):
    # pcd0165cpos.txt: the third rectangle has two NaN corners and two numeric ones.
    with pytest.warns(DroppedRectangleWarning, match=r"1 rectangle with NaN corners dropped \(pcd0165cpos.txt: 1\)"):
        corners, stats = read_rectangles(cornell_root / "01" / "pcd0165cpos.txt")
    assert corners.shape == (2, 4, 2) and stats.n_nan == 1
    assert torch.isfinite(corners).all()


def test_read_rectangles_nan_and_blank_lines(tmp_path):
    f = tmp_path / "pcd0001cpos.txt"
    f.write_text("1 1\n5 1\n5 3\n1 3\nNaN NaN\n2 2\n3 3\nnan nan\n\n10 10 \n20 10\n20 15\n10 15")
    with pytest.warns(DroppedRectangleWarning, match="1 rectangle with NaN"):
        corners, stats = read_rectangles(f)
    assert corners.shape == (2, 4, 2)
    assert torch.equal(corners[1, 0], torch.tensor([10.0, 10.0], dtype=torch.float64))
    # warn=False: the caller summarises.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_rectangles(f, warn=False)


def test_read_rectangles_drops_unscorable_quadrilaterals(tmp_path):
    # rectangles nothing can crop or score: four equal corners, corners on a line, a bow-tie
    # (corners out of order), coordinates whose area overflows; each dropped, named by its line
    good = "1 1\n5 1\n5 3\n1 3\n"
    bad = {
        "zero": "300 300\n300 300\n300 300\n300 300\n",
        "line": "300 300\n340 300\n340 300\n300 300\n",
        "bowtie": "300 300\n340 300\n300 330\n350 320\n",
        "overflow": "1e300 1e300\n-1e300 1e300\n-1e300 -1e300\n1e300 -1e300\n",
    }
    for name, rows in bad.items():
        f = tmp_path / f"pcd0001{name}.txt"
        f.write_text(good + rows + good)
        with pytest.warns(DroppedRectangleWarning, match=rf"1 rectangle dropped: no convex quadrilateral .*pcd0001{name}.txt line 5\)"):
            corners, stats = read_rectangles(f)
        assert corners.shape == (2, 4, 2), name
        assert stats.n_unscorable == 1 and stats.unscorable_lines == (5,) and stats.n_kept == 2, name
    # what is kept can be scored by the rectangle metric: no error there
    from dlsr_torch.geometry import rectangle_iou_matrix

    assert rectangle_iou_matrix(corners, corners).diagonal().allclose(torch.ones(2, dtype=torch.float64))


@pytest.mark.parametrize(
    "text, line, match",
    [
        ("1 1\n5 1\n5 x\n1 3\n", 3, "two floats"),
        ("1 1\n5 1 7\n5 3\n1 3\n", 2, "3 fields"),
        ("1 1\n5 1\n5 3\n1 3\n2 2\n", 5, "not a multiple of 4"),
        ("1 1\n5 1\ninf 3\n1 3\n", 3, "two floats"),
    ],
)
def test_read_rectangles_malformed(tmp_path, text, line, match):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(DataFormatError, match=rf"bad.txt, line {line}: .*{match}") as info:
        read_rectangles(f)
    assert info.value.line == line and info.value.path.endswith("bad.txt")


def test_read_rectangles_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match=r"nope.txt: cannot read rectangle file"):
        read_rectangles(tmp_path / "nope.txt")


def test_read_rectangles_not_rectangular_kept_and_counted(tmp_path):
    f = tmp_path / "pcd0002cneg.txt"
    f.write_text("0 0\n40 0\n30 10\n10 10\n")  # a trapezoid: convex, far from a rectangle
    with pytest.warns(DroppedRectangleWarning, match=r"1 rectangle kept although not rectangular"):
        corners, stats = read_rectangles(f)
    assert corners.shape == (1, 4, 2) and stats.n_not_rectangular == 1 and stats.n_nan == 0
    assert stats.n_unscorable == 0
    # a bow tie (corners out of order) cannot be scored: dropped, not kept
    f.write_text("0 0\n10 0\n0 10\n10 10\n")
    with pytest.warns(DroppedRectangleWarning, match=r"1 rectangle dropped: no convex quadrilateral"):
        corners, stats = read_rectangles(f)
    assert corners.shape == (0, 4, 2) and stats.n_unscorable == 1 and stats.n_not_rectangular == 0


def test_write_read_rectangles_round_trip(tmp_path):
    rects = torch.tensor([[100.25, 200.5, 0.3, 30.0, 20.0], [50.0, 60.0, -1.2, 12.5, 40.0]], dtype=torch.float64)
    corners = torch.round(centre_to_corners(rects) * 1000) / 1000
    path = write_rectangles(tmp_path / "r.txt", corners)
    back, _ = read_rectangles(path)
    torch.testing.assert_close(back, corners, atol=1e-9, rtol=0)
    assert len(path.read_text().splitlines()) == 8
    # the same file saved by a Windows editor (byte-order mark, CRLF) reads the same
    bom = tmp_path / "bom.txt"
    bom.write_bytes(b"\xef\xbb\xbf" + path.read_bytes().replace(b"\n", b"\r\n"))
    assert torch.equal(read_rectangles(bom)[0], back)


# ---------------------------------------------------------------- RGB and depth tiff
def test_read_rgb_real(cornell_root):
    import cv2

    rgb = read_rgb(cornell_root / "01" / "pcd0100r.png")
    assert rgb.shape == (3, 480, 640) and rgb.dtype == torch.uint8
    bgr = cv2.imread(str(cornell_root / "01" / "pcd0100r.png"))
    assert torch.equal(rgb[0], torch.from_numpy(bgr[:, :, 2]))  # channel 0 is red


def test_rgb_round_trip_and_errors(tmp_path):
    rgb = torch.randint(0, 256, (3, 12, 16), dtype=torch.uint8)
    assert torch.equal(read_rgb(write_rgb(tmp_path / "a.png", rgb)), rgb)
    with pytest.raises(DataFormatError, match=r"missing.png: RGB image file not found"):
        read_rgb(tmp_path / "missing.png")
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    with pytest.raises(DataFormatError, match=r"corrupt.png: cannot decode RGB image"):
        read_rgb(bad)


def test_read_depth_tiff_real(cornell_root):
    depth, mask = read_depth_tiff(cornell_root / "01" / "pcd0100d.tiff")
    assert depth.shape == (480, 640) and depth.dtype == torch.float32 and mask.dtype == torch.bool
    # The shipped tiffs are inpainted ranges in metres: no holes, Kinect working range.
    assert mask.all()
    assert 0.5 < depth.median() < 1.6 and depth.max() < 2.5


def test_depth_tiff_missing_values_are_masked(tmp_path):
    import cv2

    raw = np.full((4, 5), 0.8, dtype=np.float32)
    raw[0, 0], raw[1, 1], raw[2, 2], raw[3, 3], raw[0, 4] = 0.0, -1.0, np.nan, np.inf, -np.inf
    cv2.imwrite(str(tmp_path / "d.tiff"), raw)
    depth, mask = read_depth_tiff(tmp_path / "d.tiff")
    assert mask.sum() == 15
    for r, c in [(0, 0), (1, 1), (2, 2), (3, 3), (0, 4)]:
        assert not mask[r, c] and depth[r, c] == 0
    assert torch.all(depth[mask] == 0.8)


def test_depth_tiff_uint16_is_millimetres(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "d.png"), np.array([[800, 0]], dtype=np.uint16))
    depth, mask = read_depth_tiff(tmp_path / "d.png")
    assert mask.tolist() == [[True, False]]
    torch.testing.assert_close(depth, torch.tensor([[0.8, 0.0]]))


def test_depth_tiff_write_round_trip_and_errors(tmp_path):
    depth = torch.rand(6, 7) + 0.5
    mask = torch.rand(6, 7) > 0.3
    d, m = read_depth_tiff(write_depth_tiff(tmp_path / "d.tiff", depth, mask))
    assert torch.equal(m, mask) and torch.equal(d[m], depth[m])
    with pytest.raises(DataFormatError, match=r"nothere.tiff: depth image file not found"):
        read_depth_tiff(tmp_path / "nothere.tiff")
    (tmp_path / "bad.tiff").write_bytes(b"II*\x00garbage")
    with pytest.raises(DataFormatError, match=r"bad.tiff: cannot decode depth image"):
        read_depth_tiff(tmp_path / "bad.tiff")
    write_rgb(tmp_path / "colour.png", torch.zeros(3, 4, 4, dtype=torch.uint8))
    with pytest.raises(DataFormatError, match=r"colour.png: depth image must have one channel"):
        read_depth_tiff(tmp_path / "colour.png")



def test_writers_refuse_names_that_lose_or_cannot_hold_the_values(tmp_path):
    depth = torch.full((4, 5), 0.8)
    for name in ("d.png", "d.jpg", "d"):  # OpenCV would write 8 bits there: 0.8 m as 1, or raise
        with pytest.raises(DataFormatError, match="must end in .tiff or .tif"):
            write_depth_tiff(tmp_path / name, depth)
    d, _ = read_depth_tiff(write_depth_tiff(tmp_path / "d.TIF", depth))
    assert torch.equal(d, depth)
    rgb = torch.zeros(3, 4, 4, dtype=torch.uint8)
    for name in ("c", "c.xyz"):
        with pytest.raises(DataFormatError, match="an RGB image name must end in one of"):
            write_rgb(tmp_path / name, rgb)
    with pytest.raises(DataFormatError, match="could not write the image"):
        write_rgb(tmp_path / "no" / "such" / "folder.png", rgb)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.TIF"]

# ---------------------------------------------------------------- PCD
def test_pcd_round_trip(tmp_path):
    g = torch.Generator().manual_seed(3)
    depth = 0.6 + torch.rand(48, 64, generator=g)
    mask = torch.rand(48, 64, generator=g) > 0.2
    rgb = torch.randint(0, 256, (3, 48, 64), dtype=torch.uint8, generator=g)
    camera = CameraIntrinsics().scaled(48, 64)
    path = write_pcd(tmp_path / "pcd0100.txt", depth, mask, intrinsics=camera, rgb=rgb)
    back, back_mask = read_pcd(path, height=48, width=64)
    assert back.dtype == torch.float32 and back_mask.dtype == torch.bool
    assert torch.equal(back_mask, mask)
    torch.testing.assert_close(back[mask], depth[mask], atol=1e-6, rtol=0)
    assert torch.all(back[~mask] == 0)
    lines = path.read_text().splitlines()
    assert lines[1] == "FIELDS x y z rgb index" and lines[8] == "DATA ascii"
    assert lines[7] == f"POINTS {int(mask.sum())}"
    # Points lie on the pinhole rays of their pixels: projecting them gives the pixel back.
    points = torch.tensor(np.loadtxt(lines[9:]), dtype=torch.float64)
    assert (points[:, 2] > 0).all()
    uv = camera.project(points[:, :3])
    index = points[:, 4].long()
    torch.testing.assert_close(uv[:, 0], (index % 64).double(), atol=1e-3, rtol=0)
    torch.testing.assert_close(uv[:, 1], (index // 64).double(), atol=1e-3, rtol=0)
    # rgb packed as PCL does: r << 16 | g << 8 | b in the bits of a float32.
    packed = torch.from_numpy(points[:, 3].numpy().astype(np.float32).view(np.int32)).long()
    flat = rgb.reshape(3, -1)[:, index].long()
    assert torch.equal(packed, flat[0] << 16 | flat[1] << 8 | flat[2])


def test_pcd_cornell_example_range_and_index(tmp_path):
    # The README's sample point: x y z in mm, index 25547 -> row 39, column 587.
    f = tmp_path / "pcd0100.txt"
    f.write_text(
        "# .PCD v.7 - Point Cloud Data file format\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\n"
        "TYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n"
        "1924.064 -647.111 -119.4176 0 25547\nnan nan nan 0 3\n"
    )
    depth, mask = read_pcd(f)
    assert mask.sum() == 1 and mask[39, 587]
    expected = np.sqrt(1924.064**2 + 647.111**2 + 119.4176**2) / 1000
    assert abs(depth[39, 587].item() - expected) < 1e-6


def test_pcd_with_a_utf8_byte_order_mark_reads(tmp_path):
    """Some editors save a UTF-8 byte-order mark before the first line: the header still parses
    (it was refused as an unknown entry, its name garbled)."""
    text = ("# .PCD v.7 - Point Cloud Data file format\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\n"
            "TYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1924.064 -647.111 -119.4176 0 25547\n")
    plain, marked = tmp_path / "pcd0100.txt", tmp_path / "pcd0101.txt"
    plain.write_text(text)
    marked.write_bytes(b"\xef\xbb\xbf" + text.encode())
    (d0, m0), (d1, m1) = read_pcd(plain), read_pcd(marked)
    assert torch.equal(m0, m1) and torch.equal(d0, d1) and bool(m1[39, 587])
    # past the first line a stray mark is still an error, with its line
    bad = tmp_path / "pcd0102.txt"
    bad.write_bytes(text.replace("FIELDS", "\ufeffFIELDS").encode())
    with pytest.raises(DataFormatError, match=r"pcd0102.txt, line 2: unexpected PCD header entry"):
        read_pcd(bad)


def test_pcd_nearest_point_wins(tmp_path):
    f = tmp_path / "p.txt"
    f.write_text("FIELDS x y z index\nPOINTS 3\nDATA ascii\n0 0 900 5\n0 0 700 5\n0 0 800 5\n")
    depth, mask = read_pcd(f, height=2, width=4)
    assert mask.sum() == 1 and abs(depth[1, 1].item() - 0.7) < 1e-6


@pytest.mark.parametrize(
    "header, data, line, match",
    [
        ("FIELDS x y rgb index\nPOINTS 1\nDATA ascii\n", "1 2 0 4\n", 1, "missing z"),
        ("FIELDS x y z index\nPOINTS 1\nDATA binary\n", "", 3, "only 'DATA ascii'"),
        ("FIELDS x y z index\nPOINTS 2\nDATA ascii\n", "1 2 3 4\n1 2 x 5\n", 5, "expected 4 numbers"),
        ("FIELDS x y z index\nPOINTS 2\nDATA ascii\n", "1 2 3 4\n1 2 3\n", 5, "expected 4 numbers"),
        ("FIELDS x y z index\nPOINTS 3\nDATA ascii\n", "1 2 3 4\n1 2 3 5\n", 2, "POINTS 3 but the data block has 2"),
        ("FIELDS x y z index\nPOINTS 2\nDATA ascii\n", "1 2 3 4\n1 2 3 99\n", 5, "index 99 is not a pixel"),
        # a blank line before it: the line named is the point's own
        ("FIELDS x y z index\nPOINTS 2\nDATA ascii\n", "\n1 2 3 4\n\n1 2 3 99\n", 7, "index 99 is not a pixel"),
        # one number too many, then one too few: the same total, but not one point per line
        ("FIELDS x y z index\nPOINTS 2\nDATA ascii\n", "0 0 1000 1 0\n0 2000 5\n", 4, "expected 4 numbers"),
        ("FIELDS x y z index\nBOGUS 1\nDATA ascii\n", "", 2, "unexpected PCD header entry 'BOGUS'"),
        ("FIELDS x y z index\nCOUNT 1 1 3 1\nDATA ascii\n", "", 2, "COUNT must be 1"),
    ],
)
def test_pcd_malformed(tmp_path, header, data, line, match):
    f = tmp_path / "pcd.txt"
    f.write_text(header + data)
    with pytest.raises(DataFormatError, match=rf"pcd.txt, line {line}: .*{match}"):
        read_pcd(f, height=2, width=4)


def test_pcd_blank_lines_are_allowed(tmp_path):
    f = tmp_path / "pcd.txt"
    f.write_text("FIELDS x y z index\nPOINTS 2\nDATA ascii\n\n0 0 1000 1\n   \n0 0 2000 5\n\n")
    depth, mask = read_pcd(f, height=2, width=4)
    assert mask.sum() == 2 and depth[0, 1] == 1.0 and depth[1, 1] == 2.0


def test_pcd_missing_and_no_data_line(tmp_path):
    with pytest.raises(DataFormatError, match=r"gone.txt: point-cloud file not found"):
        read_pcd(tmp_path / "gone.txt")
    f = tmp_path / "h.txt"
    f.write_text("FIELDS x y z index\n")
    with pytest.raises(DataFormatError, match=r"h.txt: PCD header has no 'DATA ascii' line"):
        read_pcd(f)


# ---------------------------------------------------------------- mapping
def test_mapping_real(cornell_root):
    mapping = read_object_mapping(cornell_root / "cgd_objects.txt")
    assert mapping["0100"] == (26, "Remote_Controller")
    assert len(mapping) == 1035 and "0000" in mapping and "1034" in mapping


@pytest.mark.parametrize(
    "text, line, match",
    [
        ("0100 26 Remote pcdb_0002\n0100 27 Remote pcdb_0002\n", 2, "maps to object 27 .* on line 1"),
        ("0100 26 Remote pcdb_0002\n0101 26 Remote\n", 2, "expected 'IMGID OBJID CATEGORY BACKGROUND'"),
        ("01a0 26 Remote pcdb_0002\n", 1, "integer ids"),
    ],
)
def test_mapping_malformed(tmp_path, text, line, match):
    f = tmp_path / "cgd_objects.txt"
    f.write_text(text)
    with pytest.raises(DataFormatError, match=rf"cgd_objects.txt, line {line}: .*{match}"):
        read_object_mapping(f)


def test_mapping_repeats_allowed(tmp_path):
    f = tmp_path / "m.txt"
    f.write_text("0100 26 Remote pcdb_0002\n0100 26 Remote pcdb_0002\n\n101 3 Cup pcdb_0001\n")
    assert read_object_mapping(f) == {"0100": (26, "Remote"), "0101": (3, "Cup")}
    f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())  # a byte-order mark before the first image id
    assert read_object_mapping(f) == {"0100": (26, "Remote"), "0101": (3, "Cup")}


# ---------------------------------------------------------------- depth values
def test_check_depth_values_refuses_no_depth_and_other_units(tmp_path):
    depth = torch.full((48, 64), 0.75)
    mask = torch.ones(48, 64, dtype=torch.bool)
    check_depth_values(depth, mask, tmp_path / "pcd0001d.tiff")  # metres: fine
    with pytest.raises(DataFormatError, match=r"pcd0001d.tiff: depth file has no valid pixel"):
        check_depth_values(torch.zeros(48, 64), torch.zeros(48, 64, dtype=torch.bool), tmp_path / "pcd0001d.tiff")
    with pytest.raises(DataFormatError, match=r"median valid depth of 750, implausible in metres"):
        check_depth_values(depth * 1000, mask, tmp_path / "pcd0001d.tiff")  # millimetres as float
    with pytest.raises(DataFormatError, match=r"median valid depth of 0.001 m, too near"):
        check_depth_values(torch.full((48, 64), 0.001), mask)  # metres written as uint16, read as mm
    with pytest.raises(DataFormatError, match="no valid pixel"):
        check_depth_values(torch.full((48, 64), float("nan")), mask)


def test_dataset_refuses_an_image_without_valid_depth(tmp_path):
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset

    ds = CornellDataset(write_synthetic_dataset(tmp_path, 2, seed=0, height=240, width=320))
    path = ds.paths(1)["tiff"]
    write_depth_tiff(path, torch.zeros(ds[1].depth.shape))
    ds[0]
    with pytest.raises(DataFormatError, match=rf"{path.name}: depth file has no valid pixel"):
        ds[1]
    write_depth_tiff(path, ds[0].depth * 1000)
    with pytest.raises(DataFormatError, match="implausible in metres"):
        ds[1]
