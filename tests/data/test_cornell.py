"""CornellDataset on the real subset and on small hand-made roots."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from dlsr_torch.data import CornellDataset, GraspSample, write_depth_tiff, write_pcd, write_rgb
from dlsr_torch.errors import ConfigError, DataFormatError, DroppedRectangleWarning

RECT = "1 1\n5 1\n5 3\n1 3\n"


def make_root(root: Path, ids=("0100", "0101"), size=(8, 10), depth="tiff", folder="01", mapping=True) -> Path:
    """A tiny Cornell-layout root: random images, one rectangle per file."""
    g = torch.Generator().manual_seed(0)
    d = root / folder if folder else root
    d.mkdir(parents=True, exist_ok=True)
    for i in ids:
        write_rgb(d / f"pcd{i}r.png", torch.randint(0, 256, (3, *size), dtype=torch.uint8, generator=g))
        (d / f"pcd{i}cpos.txt").write_text(RECT * 2)
        (d / f"pcd{i}cneg.txt").write_text(RECT)
        values = 0.5 + torch.rand(size, generator=g)
        if depth in ("tiff", "both"):
            write_depth_tiff(d / f"pcd{i}d.tiff", values)
        if depth in ("pcd", "both"):
            write_pcd(d / f"pcd{i}.txt", values)
    if mapping:
        (root / "cgd_objects.txt").write_text("".join(f"{i} {int(i) % 3} Thing pcdb_0001\n" for i in ids))
    return root


# ---------------------------------------------------------------- the real subset
@pytest.fixture(scope="module")
def real(cornell_root):
    with pytest.warns(DroppedRectangleWarning) as record:
        ds = CornellDataset(cornell_root)
    return ds, [str(w.message) for w in record if issubclass(w.category, DroppedRectangleWarning)]


def test_real_summary(real):
    ds, _ = real
    assert ds.summary() == {"n_images": 80, "n_positive": 381, "n_negative": 234, "n_dropped": 3, "n_objects": 21}
    assert len(ds) == 80 and ds.image_ids[0] == "0100" and ds.image_ids == sorted(ds.image_ids)
    assert len(set(ds.object_ids)) == 21 and ds.object_ids[0] == 26


def test_real_one_warning_counting_the_nan_rectangles(real):
    _, messages = real
    assert len(messages) == 1
    assert "3 rectangles with NaN corners dropped (pcd0132cpos.txt: 2, pcd0165cpos.txt: 1)" in messages[0]
    assert "not rectangular" not in messages[0]  # every real rectangle is within the tolerance


def test_real_sample(real):
    ds, _ = real
    s = ds[0]
    assert isinstance(s, GraspSample) and s.image_id == "0100"
    assert s.rgb.shape == (3, 480, 640) and s.rgb.dtype == torch.uint8
    assert s.depth.shape == (480, 640) and s.depth.dtype == torch.float32
    assert s.depth_mask.shape == (480, 640) and s.depth_mask.dtype == torch.bool
    assert s.positives.shape == (4, 4, 2) and s.positives.dtype == torch.float64
    assert s.negatives.shape == (3, 4, 2) and s.negatives.dtype == torch.float64
    assert (s.object_id, s.category) == (26, "Remote_Controller")
    assert s.depth_path.name == "pcd0100d.tiff" and s.rgb_path.name == "pcd0100r.png"
    pos, neg = ds.rectangles(0)
    assert torch.equal(pos, s.positives) and torch.equal(neg, s.negatives)
    assert ds[-1].image_id == ds.image_ids[-1]


def test_real_pcd_source_reports_missing_cloud(cornell_root):
    # The subset ships no point clouds; asking for them names the missing file.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DroppedRectangleWarning)
        ds = CornellDataset(cornell_root, depth_source="pcd")
    with pytest.raises(DataFormatError, match=r"pcd0100.txt: point-cloud file not found"):
        ds[0]


# ---------------------------------------------------------------- hand-made roots
def test_flat_root_and_pcd_source(tmp_path):
    root = make_root(tmp_path, folder=None, depth="pcd")
    ds = CornellDataset(root)  # auto: no tiff, so the point cloud
    s = ds[1]
    assert s.image_id == "0101" and s.depth_path.name == "pcd0101.txt"
    assert s.depth.shape == (8, 10) and s.depth_mask.all()
    assert ds.summary() == {"n_images": 2, "n_positive": 4, "n_negative": 2, "n_dropped": 0, "n_objects": 2}


def test_auto_prefers_tiff(tmp_path):
    ds = CornellDataset(make_root(tmp_path, depth="both"))
    assert ds[0].depth_path.name == "pcd0100d.tiff"
    assert CornellDataset(tmp_path, depth_source="pcd")[0].depth_path.name == "pcd0100.txt"


def test_no_mapping(tmp_path):
    ds = CornellDataset(make_root(tmp_path / "data", mapping=False))
    assert ds.object_ids == [None, None] and ds.summary()["n_objects"] is None
    assert ds[0].object_id is None and ds[0].category is None


def test_mapping_in_parent_and_processed_data(tmp_path):
    make_root(tmp_path / "cornell", mapping=False)
    (tmp_path / "processedData").mkdir()
    (tmp_path / "processedData" / "z.txt").write_text("0100 7 Cup bg\n0101 8 Pen bg\n")
    ds = CornellDataset(tmp_path / "cornell")
    assert ds.object_ids == [7, 8] and ds.categories == ["Cup", "Pen"]


def test_nan_rows_one_summary_warning(tmp_path):
    root = make_root(tmp_path)
    (root / "01" / "pcd0100cpos.txt").write_text(RECT + "NaN NaN\n1 2\n3 4\nNaN NaN\n")
    (root / "01" / "pcd0101cneg.txt").write_text("NaN NaN\n" * 4 + RECT + "nan 1\n1 1\n1 1\n1 1\n")
    with pytest.warns(DroppedRectangleWarning) as record:
        ds = CornellDataset(root)
    assert len(record) == 1
    assert "3 rectangles with NaN corners dropped (pcd0100cpos.txt: 1, pcd0101cneg.txt: 2)" in str(record[0].message)
    assert ds.summary()["n_dropped"] == 3
    assert ds.rectangles(1)[1].shape == (1, 4, 2)


def test_errors(tmp_path):
    with pytest.raises(DataFormatError, match=r"empty: no Cornell images \(pcdXXXXr.png\) found"):
        (tmp_path / "empty").mkdir()
        CornellDataset(tmp_path / "empty")
    with pytest.raises(DataFormatError, match="dataset root is not a folder"):
        CornellDataset(tmp_path / "absent")
    with pytest.raises(ConfigError, match="depth_source must be"):
        CornellDataset(tmp_path, depth_source="png")


def test_missing_rectangle_file_reads_as_none_and_is_counted(tmp_path):
    from dlsr_torch.errors import DataWarning

    root = make_root(tmp_path)
    n_pos, n_neg = (int(r.shape[0]) for r in CornellDataset(root).rectangles(1))
    assert n_neg > 0
    (root / "01" / "pcd0101cneg.txt").unlink()
    with pytest.warns(DataWarning, match=r"1 rectangle file\(s\) missing, read as no rectangles \(pcd0101cneg.txt\)"):
        ds = CornellDataset(root)
    pos, neg = ds.rectangles(1)
    assert pos.shape[0] == n_pos and neg.shape == (0, 4, 2)
    assert [s.missing for s in ds.rectangle_stats()].count(True) == 1
    (root / "01" / "pcd0101cneg.txt").mkdir()  # there, but unreadable: still an error naming it
    with pytest.raises(DataFormatError, match=r"pcd0101cneg.txt: cannot read rectangle file"):
        CornellDataset(root)


def test_files_without_an_rgb_image_are_counted(tmp_path):
    from dlsr_torch.errors import DataWarning

    root = make_root(tmp_path)
    n = len(CornellDataset(root))
    (root / "01" / "pcd0101r.png").unlink()
    with pytest.warns(DataWarning, match=r"1 image id\(s\) have files but no RGB image pcdXXXXr.png and are skipped \(01/pcd0101"):
        ds = CornellDataset(root)
    assert len(ds) == n - 1 and ds.skipped_ids == ["0101"] and "0101" not in ds.image_ids


def test_malformed_rectangle_line_names_file_and_line(tmp_path):
    root = make_root(tmp_path)
    (root / "01" / "pcd0100cpos.txt").write_text(RECT + "1 1\n2 two\n")
    with pytest.raises(DataFormatError, match=r"pcd0100cpos.txt, line 6: expected two floats"):
        CornellDataset(root)


def test_unknown_mapping_id(tmp_path):
    root = make_root(tmp_path, ids=("0100", "0101", "0102"))
    (root / "cgd_objects.txt").write_text("0100 1 Cup bg\n0101 1 Cup bg\n")
    with pytest.raises(DataFormatError, match=r"cgd_objects.txt: unknown mapping id: 1 image id\(s\) .*\(0102\)"):
        CornellDataset(root)


def test_no_depth_names_both_paths(tmp_path):
    root = make_root(tmp_path)
    (root / "01" / "pcd0101d.tiff").unlink()
    ds = CornellDataset(root)
    with pytest.raises(DataFormatError, match=r"neither .*pcd0101d.tiff nor .*pcd0101.txt exists"):
        ds[1]
    with pytest.raises(DataFormatError, match=r"pcd0101d.tiff: depth image file not found"):
        CornellDataset(root, depth_source="tiff")[1]


def test_rgb_depth_size_mismatch(tmp_path):
    root = make_root(tmp_path)
    write_depth_tiff(root / "01" / "pcd0100d.tiff", torch.ones(9, 10))
    with pytest.raises(DataFormatError, match=r"pcd0100d.tiff: depth is 9x10 but the RGB image pcd0100r.png is 8x10"):
        CornellDataset(root)[0]


def test_corrupt_png(tmp_path):
    root = make_root(tmp_path)
    (root / "01" / "pcd0101r.png").write_bytes(b"not a png at all")
    ds = CornellDataset(root)  # lazy: listing does not decode
    with pytest.raises(DataFormatError, match=r"pcd0101r.png: cannot decode RGB image"):
        ds[1]


def test_duplicate_id_in_two_folders(tmp_path):
    root = make_root(tmp_path)
    make_root(tmp_path, ids=("0100",), folder="02", mapping=False)
    with pytest.raises(DataFormatError, match="image id 0100 appears twice"):
        CornellDataset(root)


def test_index_errors(tmp_path):
    ds = CornellDataset(make_root(tmp_path))
    with pytest.raises(IndexError, match="index 2 out of range"):
        ds[2]
    with pytest.raises(KeyError, match="'0999' is not in the dataset"):
        ds.index_of("0999")
    assert ds.index_of("0101") == 1


def test_rectangles_off_the_image_are_dropped_and_counted(tmp_path):
    root = make_root(tmp_path)
    before = CornellDataset(root).rectangles(1)[0]
    f = root / "01" / "pcd0101cpos.txt"
    f.write_text(f.read_text() + "-300 -300\n-260 -300\n-260 -280\n-300 -280\n")  # wholly off the image
    with pytest.warns(DroppedRectangleWarning, match=r"1 rectangle with the centre off the image dropped \(pcd0101cpos.txt: 1\)"):
        ds = CornellDataset(root)
    assert torch.equal(ds.rectangles(1)[0], before) and ds.summary()["n_dropped"] == 1


def test_a_dropped_rectangle_is_not_also_counted_as_kept(tmp_path):
    # a parallelogram (not rectangular) whose centre is off the image: dropped once, not also
    # reported as a kept rectangle that is not rectangular
    root = make_root(tmp_path)
    f = root / "01" / "pcd0101cpos.txt"
    f.write_text(f.read_text() + "-300 -300\n-260 -300\n-250 -280\n-290 -280\n")
    with pytest.warns(DroppedRectangleWarning) as record:
        ds = CornellDataset(root)
    text = " ".join(str(w.message) for w in record)
    assert "1 rectangle with the centre off the image dropped" in text and "not rectangular" not in text
    stats = [s for s in ds.rectangle_stats() if s.path.endswith("pcd0101cpos.txt")][0]
    assert (stats.n_outside, stats.n_not_rectangular, stats.n_off_image) == (1, 0, 1)
