import json

import pytest

from dlsr_torch.errors import ConfigError
from dlsr_torch.evaluation._checkpoint import resume_folds, write_checkpoint


def test_resume_folds_with_a_key_older_checkpoints_lack(tmp_path):
    path = tmp_path / "cv.json"
    write_checkpoint(path, {"seed": 0, "folds": {"0": {"accuracy": 0.5}}})  # written before "mining" existed
    state = {"seed": 0, "mining": 0, "folds": {}}
    assert resume_folds(path, state, ("seed", "mining"), defaults={"mining": 0}) == {"0": {"accuracy": 0.5}}
    with pytest.raises(ConfigError, match="mining differ"):
        resume_folds(path, {**state, "mining": 3}, ("seed", "mining"), defaults={"mining": 0})
    with pytest.raises(ConfigError, match="mining differ"):  # no default: a missing key is a mismatch
        resume_folds(path, state, ("seed", "mining"))
    assert resume_folds(tmp_path / "none.json", state, ("seed",)) == {}
    assert not (tmp_path / "cv.json.tmp").exists() and json.loads(path.read_text())["seed"] == 0


def test_data_fingerprint_tells_datasets_apart(tmp_path):
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset
    from dlsr_torch.evaluation._checkpoint import data_fingerprint

    a = write_synthetic_dataset(tmp_path / "a", 3, seed=0, height=240, width=320)
    b = write_synthetic_dataset(tmp_path / "b", 3, seed=1, height=240, width=320)
    fa, fb = data_fingerprint(CornellDataset(a)), data_fingerprint(CornellDataset(b))
    assert fa["n_images"] == fb["n_images"] == 3 and fa != fb
    assert data_fingerprint(CornellDataset(a)) == fa  # the same data, read again
    ds = CornellDataset(a)
    in_memory = data_fingerprint([ds[i] for i in range(3)])  # samples in a list: the same ids and rectangles
    assert {k: fa[k] for k in in_memory} == in_memory and set(fa) - set(in_memory) == {"objects_sha1", "depth_source", "root", "depth_files"}
    path = tmp_path / "cv.json"
    write_checkpoint(path, {"seed": 0, "data": fa, "folds": {"0": {"accuracy": 0.5}}})
    assert resume_folds(path, {"seed": 0, "data": in_memory, "folds": {}}, ("seed", "data")) == {"0": {"accuracy": 0.5}}
    # another depth reader or another object mapping (other object-wise folds) is refused
    assert data_fingerprint(CornellDataset(a, depth_source="tiff"))["depth_source"] == "tiff"
    with pytest.raises(ConfigError, match="data differ"):
        resume_folds(path, {"seed": 0, "data": data_fingerprint(CornellDataset(a, depth_source="tiff")), "folds": {}}, ("seed", "data"))
    mapping = a / "cgd_objects.txt"  # "<image id> <object id> <category> <background>" per line
    text = mapping.read_text().splitlines()
    swapped = text[:]
    swapped[0], swapped[1] = text[0][:5] + text[1][5:], text[1][:5] + text[0][5:]  # images 0100 and 0101 trade objects
    mapping.write_text("\n".join(swapped) + "\n")
    moved = data_fingerprint(CornellDataset(a))
    assert moved["sha1"] == fa["sha1"] and moved["objects_sha1"] != fa["objects_sha1"]
    with pytest.raises(ConfigError, match="data differ"):
        resume_folds(path, {"seed": 0, "data": moved, "folds": {}}, ("seed", "data"))
    # an older checkpoint's fingerprint, without the later entries, is checked on what it has
    write_checkpoint(path, {"seed": 0, "data": {"n_images": 3, "sha1": fa["sha1"]}, "folds": {"0": {"accuracy": 0.5}}})
    assert resume_folds(path, {"seed": 0, "data": moved, "folds": {}}, ("seed", "data")) == {"0": {"accuracy": 0.5}}
    mapping.write_text("\n".join(text) + "\n")
    lines = (a / "01" / "pcd0101cpos.txt").read_text().splitlines()
    (a / "01" / "pcd0101cpos.txt").write_text("\n".join(lines[:-4]) + "\n")  # one label fewer
    assert data_fingerprint(CornellDataset(a)) != fa
    # a run resumed on other data is refused; a checkpoint from before the key existed is not checked
    path = tmp_path / "cv.json"
    write_checkpoint(path, {"seed": 0, "data": fa, "folds": {"0": {"accuracy": 0.5}}})
    with pytest.raises(ConfigError, match="data differ"):
        resume_folds(path, {"seed": 0, "data": fb, "folds": {}}, ("seed", "data"))
    write_checkpoint(path, {"seed": 0, "folds": {"0": {"accuracy": 0.5}}})
    assert resume_folds(path, {"seed": 0, "data": fb, "folds": {}}, ("seed", "data")) == {"0": {"accuracy": 0.5}}


def test_data_fingerprint_records_the_root_and_the_depth_files_read(tmp_path):
    """Another root with the same labels, or tiffs added beside a cloud-only root (which
    --depth-source auto then reads), is refused, naming what differs; the same root resumes."""
    import shutil

    from dlsr_torch.data import CornellDataset, read_pcd, write_depth_tiff, write_synthetic_dataset
    from dlsr_torch.evaluation._checkpoint import data_fingerprint

    a = write_synthetic_dataset(tmp_path / "a", 2, seed=0, depth_format="pcd", height=240, width=320)
    b = tmp_path / "b"
    shutil.copytree(a, b)  # the same ids, labels and mapping in another root
    fa = data_fingerprint(CornellDataset(a))
    assert fa["root"] == str(a.resolve()) and fa["depth_files"]["n_pcd"] == 2 and fa["depth_files"]["n_tiff"] == 0
    path = tmp_path / "cv.json"
    write_checkpoint(path, {"seed": 0, "data": fa, "folds": {"0": {"accuracy": 0.5}}})
    done = {"0": {"accuracy": 0.5}}
    assert resume_folds(path, {"seed": 0, "data": data_fingerprint(CornellDataset(a)), "folds": {}}, ("seed", "data")) == done
    fb = data_fingerprint(CornellDataset(b))
    assert {k: v for k, v in fb.items() if k != "root"} == {k: v for k, v in fa.items() if k != "root"}
    with pytest.raises(ConfigError, match=f"data differ: root {a.resolve()} in the checkpoint, {b.resolve()} now"):
        resume_folds(path, {"seed": 0, "data": fb, "folds": {}}, ("seed", "data"))
    for image_id in ("0100", "0101"):  # d.tiff beside each cloud: auto now reads the tiffs
        depth, mask = read_pcd(a / "01" / f"pcd{image_id}.txt", height=240, width=320)
        write_depth_tiff(a / "01" / f"pcd{image_id}d.tiff", depth, mask)
    with_tiff = data_fingerprint(CornellDataset(a))
    assert with_tiff["depth_source"] == fa["depth_source"] == "auto" and with_tiff["sha1"] == fa["sha1"]
    with pytest.raises(ConfigError, match=r"data differ: the depth files read \(0 tiff, 2 point cloud in the checkpoint, "
                                          r"2 tiff, 0 point cloud now\)"):
        resume_folds(path, {"seed": 0, "data": with_tiff, "folds": {}}, ("seed", "data"))
    # --depth-source pcd reads the clouds still: the checkpoint's data
    assert data_fingerprint(CornellDataset(a, depth_source="pcd"))["depth_files"] == fa["depth_files"]


def test_corrupt_checkpoints_are_named(tmp_path):
    from dlsr_torch.errors import DataFormatError

    path = tmp_path / "cv.json"
    write_checkpoint(path, {"seed": 0, "folds": {"0": {"accuracy": 0.5}}})
    path.write_text(path.read_text()[:20])  # cut mid-file
    with pytest.raises(DataFormatError, match=r"cv.json: cannot read this checkpoint \(JSONDecodeError"):
        resume_folds(path, {"seed": 0, "folds": {}}, ("seed",))
    path.write_text("[1, 2]")
    with pytest.raises(DataFormatError, match="not a cross-validation checkpoint"):
        resume_folds(path, {"seed": 0, "folds": {}}, ("seed",))
    write_checkpoint(path, {"seed": 0, "folds": {"0": {"accuracy": 0.5}, "1": {"acc": 0.5}}})
    with pytest.raises(DataFormatError, match=r"fold\(s\) 1 of this checkpoint have no accuracy"):
        resume_folds(path, {"seed": 0, "folds": {}}, ("seed",))
