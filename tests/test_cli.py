"""The dlsr-grasp command line, run in-process through dlsr_torch.cli.main."""

import json
import re
from pathlib import Path

import pytest
import torch

from dlsr_torch.cli import main
from dlsr_torch.data import CornellDataset
from dlsr_torch.pipeline import PipelineConfig
from tests.conftest import PROJECT_ROOT


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_data_info_on_cornell(cornell_root, tmp_path, capsys):
    with pytest.warns(UserWarning, match="3 rectangles"):
        rc, out, err = _run(["data-info", "--data", cornell_root, "--json", tmp_path / "i.json"], capsys)
    assert rc == 0
    info = json.loads((tmp_path / "i.json").read_text())
    assert info == {"n_images": 80, "n_positive": 381, "n_negative": 234, "n_dropped": 3, "n_objects": 21,
                    "rectangles": {"n_nan": 3, "n_unscorable": 0, "n_not_rectangular": 0, "missing_files": [],
                                   "n_off_image": 0, "n_centre_off_image": 0},
                    "skipped_ids": [], "depth": {"depth_source": "auto", "n_tiff": 80, "n_pcd": 0, "without_depth": []}}
    # the shared subset has no point clouds: asking for them is reported up front, per image
    from dlsr_torch.errors import DataWarning

    with pytest.warns(DataWarning, match=r"80 image\(s\) have no depth file that depth_source='pcd' reads \(0100, 0101"):
        rc, _, _ = _run(["data-info", "--data", cornell_root, "--depth-source", "pcd", "--json", tmp_path / "p.json"], capsys)
    assert rc == 0 and len(json.loads((tmp_path / "p.json").read_text())["depth"]["without_depth"]) == 80
    # --check reads all 80 (TIFF depth): every one reads
    with pytest.warns(UserWarning, match="3 rectangles"):
        rc, _, _ = _run(["data-info", "--data", cornell_root, "--check", "--no-progress", "--json", tmp_path / "c.json"], capsys)
    assert rc == 0 and json.loads((tmp_path / "c.json").read_text())["check"] == {"n_read": 80, "unreadable": []}


def test_synth_then_data_info_and_draw(tmp_path, capsys):
    rc, out, _ = _run(["synth", "--out", tmp_path / "s", "--n", 3, "--seed", 1, "--depth-format", "pcd"], capsys)
    assert rc == 0
    rc, _, _ = _run(["data-info", "--data", tmp_path / "s", "--json", tmp_path / "i.json"], capsys)
    info = json.loads((tmp_path / "i.json").read_text())
    assert info["n_images"] == 3 and info["n_positive"] > 0 and info["n_dropped"] == 0
    assert info["depth"] == {"depth_source": "auto", "n_tiff": 0, "n_pcd": 3, "without_depth": []}
    rc, out, _ = _run(["draw", "--data", tmp_path / "s", "--out", tmp_path / "d.png"], capsys)
    assert rc == 0 and (tmp_path / "d.png").stat().st_size > 1000
    # draw reads no depth: a depth source this root lacks (point clouds only) draws all the same, with a note
    rc, _, err = _run(["draw", "--data", tmp_path / "s", "--depth-source", "tiff", "--out", tmp_path / "t.png"], capsys)
    assert rc == 0 and "--depth-source has no effect" in err
    rc, _, _ = _run(["draw", "--data", tmp_path / "s", "--depth-source", "pcd", "--out", tmp_path / "p.png"], capsys)
    assert rc == 0


def test_draw_from_a_root_reads_no_depth(tmp_path, capsys):
    """draw --data draws the RGB image and its rectangles: an image whose depth file is missing
    or corrupt draws, the same picture as draw from the files."""
    from dlsr_torch.data import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=4, height=240, width=320)
    d = root / "01"
    (d / "pcd0100d.tiff").write_bytes(b"II*\x00 not a tiff")
    (d / "pcd0101d.tiff").unlink()
    for image_id in ("0100", "0101"):
        rc, out, err = _run(["draw", "--data", root, "--id", image_id, "--out", tmp_path / f"{image_id}.png"], capsys)
        assert rc == 0 and "positive" in out and err == "", err
        rc, _, err = _run(["draw", "--rgb", d / f"pcd{image_id}r.png", "--pos", d / f"pcd{image_id}cpos.txt",
                           "--neg", d / f"pcd{image_id}cneg.txt", "--out", tmp_path / f"{image_id}_files.png"], capsys)
        assert rc == 0, err
        assert (tmp_path / f"{image_id}.png").read_bytes() == (tmp_path / f"{image_id}_files.png").read_bytes()


def test_data_info_counts_the_rectangles_off_the_image(tmp_path, capsys):
    """data-info's rectangles block counts the labelled rectangles with a corner off the image,
    partly off (kept) or with the centre off too (dropped, in n_dropped as before)."""
    from dlsr_torch.data import write_synthetic_dataset
    from dlsr_torch.errors import DroppedRectangleWarning

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=1, height=240, width=320)
    rc, _, _ = _run(["data-info", "--data", root, "--json", tmp_path / "before.json"], capsys)
    before = json.loads((tmp_path / "before.json").read_text())
    assert rc == 0 and before["rectangles"]["n_off_image"] == before["rectangles"]["n_centre_off_image"] == 0
    f = root / "01" / "pcd0100cpos.txt"
    f.write_text(f.read_text() + "-10 100\n30 100\n30 120\n-10 120\n"  # partly off, on the left
                 "290 220\n330 220\n330 250\n290 250\n"  # partly off, at the bottom right corner
                 "400 100\n440 100\n440 120\n400 120\n")  # wholly off, on the right
    with pytest.warns(DroppedRectangleWarning, match="1 rectangle with the centre off the image"):
        rc, _, _ = _run(["data-info", "--data", root, "--json", tmp_path / "after.json"], capsys)
    after = json.loads((tmp_path / "after.json").read_text())
    assert rc == 0 and after["rectangles"]["n_off_image"] == 3 and after["rectangles"]["n_centre_off_image"] == 1
    assert after["n_positive"] == before["n_positive"] + 2 and after["n_dropped"] == before["n_dropped"] + 1
    # the other lines are as before
    assert {k: v for k, v in after["rectangles"].items() if not k.endswith("off_image")} == \
        {k: v for k, v in before["rectangles"].items() if not k.endswith("off_image")}


def test_data_info_check_reads_every_image_and_lists_the_bad_ones(tmp_path, capsys):
    rc, _, _ = _run(["synth", "--out", tmp_path / "s", "--n", 3, "--seed", 2, "--depth-format", "pcd"], capsys)
    assert rc == 0
    rc, _, _ = _run(["data-info", "--data", tmp_path / "s", "--check", "--no-progress", "--json", tmp_path / "ok.json"], capsys)
    assert rc == 0 and json.loads((tmp_path / "ok.json").read_text())["check"] == {"n_read": 3, "unreadable": []}
    # without --check nothing is read: no "check" entry
    rc, _, _ = _run(["data-info", "--data", tmp_path / "s", "--json", tmp_path / "plain.json"], capsys)
    assert rc == 0 and "check" not in json.loads((tmp_path / "plain.json").read_text())
    d = tmp_path / "s" / "01"
    (d / "pcd0100r.png").write_bytes(b"\x89PNG not an image")  # a corrupt RGB file
    cloud = d / "pcd0102.txt"
    text = cloud.read_text()
    cloud.write_text(text[: len(text) // 2])  # a point cloud cut in the middle of a line
    from dlsr_torch.errors import DataWarning

    with pytest.warns(DataWarning, match=r"2 of 3 image\(s\) cannot be read: .*pcd0100r\.png"):
        rc, _, _ = _run(["data-info", "--data", tmp_path / "s", "--check", "--no-progress", "--json", tmp_path / "bad.json"], capsys)
    assert rc == 1
    check = json.loads((tmp_path / "bad.json").read_text())["check"]
    assert check["n_read"] == 1
    assert [(b["id"], Path(b["path"]).name) for b in check["unreadable"]] == [("0100", "pcd0100r.png"), ("0102", "pcd0102.txt")]
    assert "cannot decode" in check["unreadable"][0]["error"] and "line" in check["unreadable"][1]["error"]
    # training stops at the first of them, naming it
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n")
    rc, _, err = _run(["train", "--data", tmp_path / "s", "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 2 and "pcd0100r.png" in err


def _isolated_pixels(depth, mask):
    """Depth valid only on every other row and column: no pixel has the neighbours a normal needs."""
    sparse = torch.zeros_like(mask)
    sparse[::2, ::2] = mask[::2, ::2]
    return depth, sparse


def _underflowing_block(depth, mask):
    """The isolated pixels (plausible values, so check_depth_values passes the file) and one 3 x 3
    block, ringed by invalid pixels, of values so small that its float32 normals underflow: the
    neighbour rule passes, and still no normal exists."""
    depth, sparse = _isolated_pixels(depth, mask)
    sparse[99:106, 99:106] = False
    sparse[101:104, 101:104] = True
    depth = depth.clone()
    depth[101:104, 101:104] = 1e-25
    return depth, sparse


@pytest.mark.parametrize("breaks, load_error, check_words, channels_error", [
    (_isolated_pixels, r"depth file is valid on \d+ isolated pixels .* no surface normal", ("no surface normal", "too sparse"),
     "have valid depth but no valid normal .* too sparse for surface normals"),
    (_underflowing_block, r"depth file has no surface normal .* underflow", ("no surface normal", "another unit"),
     "no valid normal .* underflows to 0 .* another unit"),
], ids=["isolated pixels", "underflow"])
def test_depth_without_normals_is_a_data_error_naming_the_file(tmp_path, capsys, breaks, load_error, check_words, channels_error):
    """Depth on which no surface normal exists: data-info --check lists its file, and loading it,
    train and detect stop with an error naming it, not a bare ValueError of rgbd_to_channels."""
    from dlsr_torch.data import CornellDataset, read_depth_tiff, write_depth_tiff, write_synthetic_dataset
    from dlsr_torch.errors import DataFormatError, DataWarning

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=1, height=240, width=320)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 8\n  max_train_patches: 2000\n  random_negatives: 2\n")
    rc, _, err = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0, err
    d = root / "01"
    tiff = d / "pcd0100d.tiff"
    depth, mask = breaks(*read_depth_tiff(tiff))
    write_depth_tiff(tiff, depth, mask)
    again, again_mask = read_depth_tiff(tiff)
    assert torch.equal(again_mask, mask)
    with pytest.raises(DataFormatError, match=r"pcd0100d\.tiff: " + load_error):
        CornellDataset(root)[0]
    with pytest.warns(DataWarning, match=r"1 of 2 image\(s\) cannot be read: .*pcd0100d\.tiff"):
        rc, _, _ = _run(["data-info", "--data", root, "--check", "--no-progress", "--json", tmp_path / "c.json"], capsys)
    check = json.loads((tmp_path / "c.json").read_text())["check"]
    assert rc == 1 and check["n_read"] == 1 and [(b["id"], Path(b["path"]).name) for b in check["unreadable"]] == [("0100", tiff.name)]
    assert all(w in check["unreadable"][0]["error"] for w in check_words)
    rc, _, err = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m2", "--no-progress"], capsys)
    assert rc == 2 and re.search(re.escape(f"{tiff}: ") + load_error, err), err
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", tiff, "--out", tmp_path / "o.png",
                       "--sizes", "20", "--angles", "0,90", "--stride", 40], capsys)
    assert rc == 2 and re.search(re.escape(f"{tiff}: ") + load_error, err) and not (tmp_path / "o.png").exists(), err
    # arrays keep rgbd_to_channels's ValueError, which says what to do
    from dlsr_torch.channels import rgbd_to_channels

    with pytest.raises(ValueError, match=channels_error):
        rgbd_to_channels(torch.zeros(3, 240, 320, dtype=torch.uint8), again, again_mask)


def test_draw_from_files(cornell_root, tmp_path, capsys):
    d = cornell_root / "01"
    rc, out, _ = _run(["draw", "--rgb", d / "pcd0100r.png", "--pos", d / "pcd0100cpos.txt", "--out", tmp_path / "x.png"], capsys)
    assert rc == 0 and "positive" in out
    import cv2

    img = cv2.imread(str(tmp_path / "x.png"))
    assert img.shape == (480, 640, 3)


def test_train_evaluate_cv(synthetic_root, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n")
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0 and (tmp_path / "m" / "model.safetensors").is_file()
    # the detectors' size prior is stored beside the model, fitted on the same labels
    from dlsr_torch.detection.prior import SizePrior

    stored = SizePrior.from_dict(json.loads((tmp_path / "m" / "model.json").read_text())["extra"]["size_prior"])
    assert stored.sizes == tuple(range(10, 91, 10)) and float(stored.log_ratio.max()) > 0
    from dlsr_torch.cli import _model_size_prior

    assert _model_size_prior(tmp_path / "m", 0.0) is None
    assert torch.equal(_model_size_prior(tmp_path / "m", 2.0).log_ratio, stored.log_ratio)
    rc, _, _ = _run(["evaluate", "--task", "recognition", "--model", tmp_path / "m", "--data", synthetic_root,
                     "--json", tmp_path / "e.json", "--no-progress"], capsys)
    e = json.loads((tmp_path / "e.json").read_text())
    assert set(e) == {"task", "n_images", "n_rectangles", "n_dropped_rectangles", "accuracy", "seconds"}
    assert e["task"] == "recognition" and e["n_images"] == 10 and 0.8 < e["accuracy"] <= 1.0
    rc, _, _ = _run(["cv", "--task", "recognition", "--data", synthetic_root, "--config", cfg, "--split", "image",
                     "--folds", 2, "--inner-folds", 2, "--json", tmp_path / "cv.json", "--no-progress"], capsys)
    cv = json.loads((tmp_path / "cv.json").read_text())
    assert cv["complete"] and len(cv["folds"]) == 2 and 0 <= cv["accuracy_mean"] <= 1


def test_train_honours_the_configs_negatives(synthetic_root):
    """train adds a config's random and turned negatives to the labelled rectangles."""
    from dlsr_torch.cli import train_recognizer
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.pipeline import PipelineConfig, rotated_negative_rectangles

    ds = CornellDataset(synthetic_root)
    n_labelled = sum(ds[i].positives.shape[0] + ds[i].negatives.shape[0] for i in range(len(ds)))
    n_turned = sum(rotated_negative_rectangles(ds[i].positives, 2).shape[0] for i in range(len(ds)))
    config = PipelineConfig(learner="nkm", coder="n", n_components=8, max_train_patches=5000, rotated_negatives=2)
    _, info = train_recognizer(synthetic_root, config, progress=False)
    assert n_turned > 0 and info["n_rectangles"] == n_labelled + n_turned
    assert info["n_positive"] == sum(ds[i].positives.shape[0] for i in range(len(ds)))
    copied = config.replace(rotated_negatives=0, augment=["turn", "mirror"])
    _, info = train_recognizer(synthetic_root, copied, progress=False)
    assert info["n_rectangles"] == n_labelled and info["n_training_crops"] == 4 * n_labelled
    assert info["n_positive"] == sum(ds[i].positives.shape[0] for i in range(len(ds)))


def test_train_mines_hard_negatives_as_the_detection_cv_trains_a_fold(synthetic_root, tmp_path, capsys):
    """train --random-negatives R --hard-negatives N is the detection CV's training of a fold
    (fit_detection_model, Table 2's models) on every image of the root: the same model, to the bit;
    the mining refits the SVM, and is recorded."""
    from dlsr_torch.evaluation.detection import fit_detection_model
    from dlsr_torch.evaluation.recognition import crops_of_dataset
    from dlsr_torch.io import load_model

    cfg_file = PROJECT_ROOT / "configs" / "recognition" / "tiny.yaml"
    rc, out, _ = _run(["train", "--data", synthetic_root, "--config", cfg_file, "--out", tmp_path / "m", "--random-negatives", 5,
                       "--hard-negatives", 3, "--no-progress"], capsys)
    assert rc == 0
    info = json.loads(out)
    ds = CornellDataset(synthetic_root)
    with_grasps = sum(ds[i].positives.shape[0] > 0 for i in range(len(ds)))
    assert info["hard_negatives"]["per_image"] == 3 and 0 < info["hard_negatives"]["mined"] <= 3 * with_grasps
    assert info["hard_negatives"]["n_training_crops"] == info["n_training_crops"] + info["hard_negatives"]["mined"]
    assert info["seconds"]["total"] >= info["seconds"]["hard_negatives"] > 0
    model = load_model(tmp_path / "m")

    config = PipelineConfig.from_yaml(cfg_file).replace(random_negatives=5)
    every = list(range(len(ds)))
    data = crops_of_dataset(ds, size=config.crop_size, random_negatives=5, seed=config.seed)
    fold, _, mined = fit_detection_model(ds, config, data.subset(torch.tensor(every)), every, seed=config.seed, hard_negatives=3)
    assert mined["random"]["mined"] == [info["hard_negatives"]["mined"]]
    for (name, a), (_, b) in zip(model.state_dict().items(), fold.state_dict().items()):
        assert torch.equal(a, b), name
    # without the mining: the same dictionary, another SVM
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", cfg_file, "--out", tmp_path / "plain", "--random-negatives", 5,
                     "--no-progress"], capsys)
    plain = load_model(tmp_path / "plain")
    assert rc == 0 and torch.equal(plain.features.dictionary, model.features.dictionary)
    assert not torch.equal(plain.svm.coef_, model.svm.coef_)


def test_train_mines_a_lars_model_through_its_proposals_as_the_detection_cv(synthetic_root, tmp_path, capsys):
    """--mine-top R: the proposal model (fitted before the mining, stored beside the model)
    ranks each image's random candidates and the LARS model scores its best R, as the detection
    CV mines a cascade's fold (fit_detection_model with proposals and mine_top)."""
    from dlsr_torch.evaluation.detection import fit_detection_model
    from dlsr_torch.evaluation.recognition import crops_of_dataset
    from dlsr_torch.io import load_model

    text = (PROJECT_ROOT / "configs" / "recognition" / "tiny.yaml").read_text().replace("coder: n", "coder: lars")
    cfg_file = tmp_path / "tiny_lars.yaml"
    cfg_file.write_text(text)
    rc, out, _ = _run(["train", "--data", synthetic_root, "--config", cfg_file, "--out", tmp_path / "m", "--random-negatives", 5,
                       "--hard-negatives", 2, "--mine-top", 4, "--no-progress"], capsys)
    assert rc == 0
    info = json.loads(out)
    assert info["hard_negatives"]["mine_top"] == 4 and info["hard_negatives"]["mined"] > 0 and "proposals" in info
    model = load_model(tmp_path / "m")
    config = PipelineConfig.from_yaml(cfg_file).replace(random_negatives=5)
    assert config.coder == "lars"
    ds = CornellDataset(synthetic_root)
    every = list(range(len(ds)))
    data = crops_of_dataset(ds, size=config.crop_size, random_negatives=5, seed=config.seed)
    fold, kwargs, mined = fit_detection_model(ds, config, data.subset(torch.tensor(every)), every, seed=config.seed, hard_negatives=2,
                                              proposals=300, mine_top=4)
    assert mined["random"]["mined"] == [info["hard_negatives"]["mined"]]
    for (name, a), (_, b) in zip(model.state_dict().items(), fold.state_dict().items()):
        assert torch.equal(a, b), name
    stored = load_model(tmp_path / "m" / "proposals")
    for (name, a), (_, b) in zip(stored.state_dict().items(), kwargs["proposals"].state_dict().items()):
        assert torch.equal(a, b), name


def test_cv_random_negatives_replace_the_configs(synthetic_root, tmp_path, capsys, monkeypatch):
    """cv --random-negatives N trains both tasks' folds with N random non-grasps per image instead
    of the config's, and detection defaults to Table 2's protocol (the cross-validations
    themselves are stood in for: only what they are given matters)."""
    import dlsr_torch.evaluation.detection as detection
    import dlsr_torch.evaluation.recognition as recognition

    seen = []

    def fake(dataset, config, **kwargs):
        seen.append((config.random_negatives, kwargs.get("hard_negatives")))
        return {"folds": []}

    monkeypatch.setattr(detection, "detection_cross_validation", fake)
    monkeypatch.setattr(recognition, "nested_cross_validation", fake)
    cfg = PROJECT_ROOT / "configs" / "recognition" / "tiny.yaml"
    for task in ("detection", "recognition"):
        base = ["cv", "--task", task, "--data", synthetic_root, "--config", cfg, "--no-progress"]
        assert _run(base, capsys)[0] == 0 and _run(base + ["--random-negatives", 7], capsys)[0] == 0
    # detection: Table 2's 20 random and 20 mined non-grasps unless told otherwise; recognition:
    # the config's (none), as Table 1
    assert seen == [(20, 20), (7, 20), (0, None), (7, None)]
    assert _run(["cv", "--task", "detection", "--data", synthetic_root, "--config", cfg, "--random-negatives", 0, "--hard-negatives", 0,
                 "--no-progress"], capsys)[0] == 0 and seen[-1] == (0, 0)
    # a cascade's mining scores the proposals' best 60 of each image's random candidates unless told
    mines = []
    monkeypatch.setattr(detection, "detection_cross_validation", lambda dataset, config, **kw: mines.append(kw["mine_top"]) or {"folds": []})
    base = ["cv", "--task", "detection", "--data", synthetic_root, "--config", cfg, "--no-progress"]
    for extra in ([], ["--proposals", 300], ["--proposals", 300, "--mine-top", 0]):
        assert _run(base + extra, capsys)[0] == 0
    assert mines == [0, 60, 0]


def test_train_negatives_default_to_the_labelled_rectangles(synthetic_root, tmp_path, capsys, monkeypatch):
    """train learns from the labelled rectangles and the config's random_negatives unless told
    (issue 4's contract); --random-negatives 20 --hard-negatives 20 is Table 2's model, a
    cascade's mining then scoring the proposals' best 60 (train_recognizer is stood in for)."""
    import dlsr_torch.cli as cli

    seen = []

    def fake(data, config, **kwargs):
        seen.append((config.random_negatives, kwargs["hard_negatives"], kwargs["mine_top"]))
        raise SystemExit(0)

    monkeypatch.setattr(cli, "train_recognizer", fake)
    tiny = (PROJECT_ROOT / "configs" / "recognition" / "tiny.yaml").read_text()
    for name, text in (("kmt", tiny), ("lars", tiny.replace("coder: n", "coder: lars")),
                       ("own", tiny.replace("coder: n", "coder: n\n  random_negatives: 7"))):
        (tmp_path / f"{name}.yaml").write_text(text)
        for extra in ([], ["--random-negatives", 20, "--hard-negatives", 20], ["--hard-negatives", 5, "--mine-top", 9]):
            with pytest.raises(SystemExit):
                _run(["train", "--data", synthetic_root, "--config", tmp_path / f"{name}.yaml", "--out", tmp_path / "m", *extra], capsys)
    # (random negatives, hard negatives, mine top) per config and flags; an explicit --mine-top
    # on a KMT model is refused by train_recognizer itself (test_train_mining_flags_are_checked)
    assert seen == [(0, 0, 0), (20, 20, 0), (0, 5, 9),
                    (0, 0, 0), (20, 20, 60), (0, 5, 9),
                    (7, 0, 0), (20, 20, 0), (7, 5, 9)]


def test_detection_verbs_say_which_negatives_the_model_learned(synthetic_root, tmp_path, capsys):
    """detect and evaluate --task detection report the non-grasps a model folder learned from
    (``training_negatives``), and a note says when it learned the labelled rectangles only: the
    weaker detector, which the contract's JSON could not tell apart otherwise."""
    from dlsr_torch.io import load_model, save_model

    cfg_file = PROJECT_ROOT / "configs" / "recognition" / "tiny.yaml"
    d = synthetic_root / "01"
    grid = ["--sizes", "20", "--angles", "0,90", "--stride", 40]

    def detect(model_dir):
        rc, _, err = _run(["detect", "--model", model_dir, "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                           "--out", tmp_path / "o.png", "--json", tmp_path / "d.json", *grid], capsys)
        assert rc == 0, err
        return json.loads((tmp_path / "d.json").read_text())["training_negatives"], err

    note = "was trained on the labelled rectangles only"
    rotated = tmp_path / "rotated.yaml"  # tiny.yaml with turned copies of the positives as negatives
    rotated.write_text(cfg_file.read_text().replace("  seed: 0\n", "  seed: 0\n  rotated_negatives: 1\n", 1))
    for name, config, extra, expected in (
        ("plain", cfg_file, [], {"random": 0, "rotated": 0, "mined": 0}),
        ("turned", rotated, [], {"random": 0, "rotated": 1, "mined": 0}),
        ("mined", cfg_file, ["--random-negatives", 2, "--hard-negatives", 2], {"random": 2, "rotated": 0, "mined": 2}),
        ("random", cfg_file, ["--random-negatives", 3], {"random": 3, "rotated": 0, "mined": 0}),
    ):
        rc, _, err = _run(["train", "--data", synthetic_root, "--config", config, "--out", tmp_path / name, "--no-progress", *extra],
                          capsys)
        assert rc == 0, err
        negatives, err = detect(tmp_path / name)
        assert negatives == expected and ((note in err) == (name == "plain")), (name, err)
    rc, _, err = _run(["evaluate", "--task", "detection", "--model", tmp_path / "plain", "--data", synthetic_root, "--json",
                       tmp_path / "e.json", "--no-progress", *grid], capsys)
    assert rc == 0 and note in err and json.loads((tmp_path / "e.json").read_text())["training_negatives"] == {"random": 0, "rotated": 0, "mined": 0}
    # a folder saved by the library, not by train: whether it mined is unknown, so no note
    save_model(load_model(tmp_path / "plain"), tmp_path / "lib")
    negatives, err = detect(tmp_path / "lib")
    assert negatives == {"random": 0, "rotated": 0, "mined": None} and note not in err


def test_train_mining_flags_are_checked(synthetic_root, tmp_path, capsys):
    cfg = PROJECT_ROOT / "configs" / "recognition" / "tiny.yaml"
    base = ["train", "--data", synthetic_root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"]
    rc, _, err = _run(base + ["--mine-top", 50], capsys)
    assert rc == 2 and "--mine-top picks the candidates --hard-negatives mines from; --hard-negatives is 0" in err
    rc, _, err = _run(base + ["--hard-negatives", 2, "--mine-top", 50], capsys)  # tiny.yaml codes with KMT: no proposal model
    assert rc == 2 and "--mine-top ranks the random candidates by the proposal model" in err and "the kmt coder has none" in err
    assert not (tmp_path / "m").exists()  # refused before any work
    with pytest.raises(SystemExit):
        _run(base + ["--hard-negatives", -1], capsys)
    assert "must be an integer >= 0" in capsys.readouterr().err


def test_errors_are_reported(tmp_path, capsys):
    rc, _, err = _run(["data-info", "--data", tmp_path / "empty"], capsys)
    assert rc == 2 and "error:" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  learner: nkm\n  C: -1\n")
    rc, _, err = _run(["train", "--data", tmp_path, "--config", bad, "--out", tmp_path / "m"], capsys)
    assert rc == 2 and "C must be" in err


def test_output_paths_are_checked_before_any_work(tmp_path, capsys):
    """--json and --out that cannot be written are one-line errors before the verb reads anything
    (here the data and the model do not even exist), not a traceback after the work."""
    afile = tmp_path / "afile"
    afile.write_text("x")
    nowhere = tmp_path / "nowhere"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n")
    for argv, message in (
        (["data-info", "--data", nowhere, "--json", tmp_path], f"--json {tmp_path} is a folder; name the file to write"),
        (["evaluate", "--model", nowhere, "--data", nowhere, "--json", afile / "r.json"], f"{afile} is a file, not a folder"),
        (["train", "--data", nowhere, "--config", cfg, "--out", afile], f"--out {afile} is a file; name a folder to write into"),
        (["synth", "--out", afile / "s"], f"{afile} is a file, not a folder"),
        (["draw", "--data", nowhere, "--out", tmp_path / "noext"], "the file is written as PNG; name a file ending in .png"),
        (["draw", "--data", nowhere, "--out", tmp_path], "is a folder; name the file to write"),
        (["detect", "--model", nowhere, "--rgb", afile, "--depth", afile, "--out", afile / "o.png"], f"{afile} is a file, not a folder"),
        (["export", "--model", nowhere, "--format", "conv", "--out", afile / "c.pt"], f"{afile} is a file, not a folder"),
        (["cv", "--data", nowhere, "--config", cfg, "--checkpoint", tmp_path], f"--checkpoint {tmp_path} is a folder; name the file to write"),
        (["cv", "--data", nowhere, "--config", cfg, "--json", tmp_path / "cv.json", "--checkpoint", tmp_path / "cv.json"],
         "is the --json file; the result would overwrite the checkpoint"),
    ):
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and message in err and "Traceback" not in err, (argv, err)
    assert not nowhere.exists() and afile.read_text() == "x"
    # an OSError the checks cannot foresee (here: a file that cannot be read) is one line too
    rc, _, err = _run(["draw", "--rgb", tmp_path, "--out", tmp_path / "x.png"], capsys)
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err


def test_outputs_that_would_overwrite_an_input_or_each_other_are_refused(tmp_path, capsys):
    """An output file that is an input file, a dataset or model file, or another output is a
    one-line error before any work (the model does not even load), and the file is left as it
    was; new files, in the data root too, are written."""
    from dlsr_torch.data import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=1, height=240, width=320)
    d = root / "01"
    rgb, depth, cpos = d / "pcd0100r.png", d / "pcd0100d.tiff", d / "pcd0100cpos.txt"
    model = tmp_path / "m"
    model.mkdir()
    (model / "model.json").write_text("{}")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n")
    (tmp_path / "cv.ckpt.json").write_text("model:\n  learner: nkm\n")  # a config that cv's default checkpoint would replace
    inputs = [rgb, depth, cpos, root / "cgd_objects.txt", model / "model.json", cfg, tmp_path / "cv.ckpt.json"]
    before = {p: p.read_bytes() for p in inputs}
    src = ["--model", model, "--rgb", rgb, "--depth", depth]
    for argv, message in (
        (["detect", *src, "--out", rgb], f"--out {rgb} is the --rgb input: writing it would overwrite what detect reads"),
        (["detect", *src, "--out", tmp_path / "o.png", "--json", depth], f"--json {depth} is the --depth input"),
        (["detect", *src, "--out", tmp_path / "o.png", "--json", tmp_path / "o.png"],
         f"--json {tmp_path / 'o.png'} is also the --out file: one output would overwrite the other"),
        (["evaluate", "--model", model, "--data", root, "--json", cpos], f"--json {cpos} is a file of the --data root"),
        (["evaluate", "--model", model, "--data", root, "--json", model / "model.json"], "is a file of the --model folder"),
        (["cv", "--data", root, "--config", cfg, "--json", cfg], f"--json {cfg} is the --config input"),
        (["cv", "--data", root, "--config", cfg, "--json", root / "cgd_objects.txt"], "is a file of the --data root"),
        (["cv", "--data", root, "--config", cfg, "--json", tmp_path / "cv.json", "--checkpoint", cfg], "is the --config input"),
        (["draw", "--data", root, "--out", rgb], f"--out {rgb} is a file of the --data root"),
        (["draw", "--rgb", rgb, "--out", rgb], "is the --rgb input"),
        (["data-info", "--data", root, "--json", cpos], "is a file of the --data root"),
        (["export", "--model", model, "--format", "conv", "--out", model / "model.json"], "is a file of the --model folder"),
        # cv's default checkpoint (OUT.ckpt.json beside --json) is an output too
        (["cv", "--data", root, "--config", tmp_path / "cv.ckpt.json", "--json", tmp_path / "cv.json"],
         f"the default --checkpoint (beside --json {tmp_path / 'cv.json'}) {tmp_path / 'cv.ckpt.json'} is the --config input"),
        # a new file with a dataset file's name inside the root would join the dataset
        (["draw", "--data", root, "--out", d / "pcd0199r.png"], "has a dataset file's name inside the --data root"),
    ):
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert all(p.read_bytes() == b for p, b in before.items())
    assert not (tmp_path / "o.png").exists() and not (d / "pcd0199r.png").exists()
    # paths compared resolved: the same file named another way
    rc, _, err = _run(["detect", *src, "--out", d / ".." / "01" / "pcd0100r.png"], capsys)
    assert rc == 2 and "is the --rgb input" in err
    # new files in the data root, and a file there that the dataset does not read, are written
    rc, _, err = _run(["draw", "--data", root, "--out", d / "drawn.png"], capsys)
    assert rc == 0 and (d / "drawn.png").is_file(), err
    for _ in range(2):
        rc, _, err = _run(["data-info", "--data", root, "--json", root / "info.json"], capsys)
        assert rc == 0, err


def test_conflicting_flags_are_refused_not_ignored(tmp_path, capsys):
    """draw from a root and from files at once, and detection flags of evaluate and cv --task
    recognition, are one-line errors naming the flags (before the model or data are read)."""
    from dlsr_torch.data import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=1, height=240, width=320)
    d = root / "01"
    rgb, cpos, cneg = d / "pcd0100r.png", d / "pcd0100cpos.txt", d / "pcd0100cneg.txt"
    nowhere = tmp_path / "nowhere"
    ev = ["evaluate", "--model", nowhere, "--data", nowhere]
    cv = ["cv", "--data", nowhere, "--config", nowhere]
    for argv, message in (
        (["draw", "--data", root, "--rgb", rgb, "--out", tmp_path / "x.png"], "--rgb and --data both name what to draw"),
        (["draw", "--data", root, "--pos", cpos, "--neg", cneg, "--out", tmp_path / "x.png"], "--pos, --neg and --data both name"),
        (["draw", "--rgb", rgb, "--pos", cpos, "--id", "0101", "--out", tmp_path / "x.png"], "--id 0101 picks an image of a --data root"),
        ([*ev, "--detector", "exact"], "error: --detector applies to --task detection only"),
        ([*ev, "--task", "recognition", "--detector", "fast"], "error: --detector applies to --task detection only"),
        ([*ev, "--top-k", 3, "--consensus", 0, "--per-image"], "error: --top-k, --consensus, --per-image apply to --task detection only"),
        ([*ev, "--sizes", "20,40", "--angles", "0,90", "--exact-band", "--size-prior", 1], "--size-prior, --sizes, --angles, --exact-band apply"),
        # cv alike, a flag given with its default value included (it was compared with the default and let through)
        ([*cv, "--detector", "fast"], "error: --detector applies to --task detection only"),
        ([*cv, "--hard-negatives", 0, "--max-test-images", 2], "error: --max-test-images, --hard-negatives apply to --task detection"),
    ):
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert not (tmp_path / "x.png").exists()


def test_detection_verbs_keep_their_contract(tmp_path, capsys, monkeypatch):
    """evaluate --task detection, detect and cv --task detection, as the README documents them,
    on small synthetic scenes; consensus (the default) and --consensus 0 on the same model."""
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=4, seed=5, height=240, width=320)
    grid = ["--sizes", "20,40", "--angles", "0,45,90,135", "--stride", 20]
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n  random_negatives: 5\n")
    rc, _, _ = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0
    rc, _, _ = _run(["evaluate", "--task", "detection", "--model", tmp_path / "m", "--data", root, "--detector", "fast",
                     "--json", tmp_path / "e.json", "--no-progress", "--per-image", *grid], capsys)
    e = json.loads((tmp_path / "e.json").read_text())
    contract = {"task", "detector", "n_images", "accuracy", "seconds_per_image"}
    # with consensus (the default), also the accuracy of the same run's highest-score top-1s
    assert rc == 0 and set(e) == contract | {"per_image", "accuracy_score_top1", "training_negatives"}
    assert e["training_negatives"] == {"random": 5, "rotated": 0, "mined": 0}  # the config's random ones, none mined
    assert e["task"] == "detection" and e["detector"] == "fast" and e["n_images"] == 4 and 0 <= e["accuracy"] <= 1
    rc, _, _ = _run(["evaluate", "--task", "detection", "--model", tmp_path / "m", "--data", root, "--detector", "fast",
                     "--json", tmp_path / "e0.json", "--no-progress", "--per-image", "--consensus", 0, *grid], capsys)
    e0 = json.loads((tmp_path / "e0.json").read_text())
    # the consensus run's highest-score top-1 is what --consensus 0 returns
    assert [p["success_score_top1"] for p in e["per_image"]] == [p["success"] for p in e0["per_image"]]
    assert all("success_score_top1" not in p for p in e0["per_image"])
    assert set(e0) == contract | {"per_image", "training_negatives"} and e["accuracy_score_top1"] == e0["accuracy"]
    # a compiled detector's warm-up time is kept too (faked here: compiling takes minutes)
    from dlsr_torch.evaluation import detection

    real = detection.evaluate_detection
    monkeypatch.setattr(detection, "evaluate_detection", lambda *a, **k: {**real(*a, **k), "warmup_seconds": 1.5})
    rc, _, _ = _run(["evaluate", "--task", "detection", "--model", tmp_path / "m", "--data", root, "--json", tmp_path / "ew.json",
                     "--no-progress", *grid], capsys)
    ew = json.loads((tmp_path / "ew.json").read_text())
    assert rc == 0 and set(ew) == contract | {"accuracy_score_top1", "warmup_seconds", "training_negatives"} and ew["warmup_seconds"] == 1.5
    assert ew["detector"] == "fast" and ew["accuracy"] == e["accuracy"]  # the defaults of the flags not given
    monkeypatch.setattr(detection, "evaluate_detection", real)
    d = root / "01"
    rc, _, _ = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                     "--out", tmp_path / "o.png", "--json", tmp_path / "d.json", "--top-k", 3, *grid], capsys)
    det = json.loads((tmp_path / "d.json").read_text())
    assert rc == 0 and (tmp_path / "o.png").is_file() and len(det["top_k"]) == 3
    assert det["top_k"][0]["corners"] == e["per_image"][0]["top1"]  # the same top-1 as evaluate's
    assert len(det["consensus"]["utility"]) == 3 and det["exact_band"] is False
    rc, _, _ = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                     "--out", tmp_path / "ob.png", "--json", tmp_path / "db.json", "--top-k", 3, "--exact-band", *grid], capsys)
    band = json.loads((tmp_path / "db.json").read_text())
    assert rc == 0 and band["exact_band"] is True and band["n_positions"] > det["n_positions"]
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "ob.png", "--detector", "exact", "--exact-band", *grid], capsys)
    assert rc == 2 and err.startswith("error: --exact-band is an option of the fast detector")
    # 20 px sides: lattices of 0.83 px, so --min-spacing 2 codes every 2nd position along each axis
    rc, _, _ = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                     "--out", tmp_path / "om.png", "--json", tmp_path / "dm.json", "--top-k", 3, "--min-spacing", 2, *grid], capsys)
    coarse = json.loads((tmp_path / "dm.json").read_text())
    assert rc == 0 and coarse["min_spacing"] == 2.0 and det["min_spacing"] == 0.0
    assert coarse["n_positions"] < det["n_positions"] and coarse["n_candidates"] == det["n_candidates"]
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "om.png", "--detector", "exact", "--min-spacing", 2, *grid], capsys)
    assert rc == 2 and err.startswith("error: --min-spacing is an option of the fast detector")
    # --precision bf16: one bfloat16 matmul pass; the default is float32, or bf16x3 on AMX CPUs
    rc, _, _ = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                     "--out", tmp_path / "op.png", "--json", tmp_path / "dp.json", "--top-k", 3, "--precision", "bf16", *grid], capsys)
    b16 = json.loads((tmp_path / "dp.json").read_text())
    assert rc == 0 and b16["precision"] == "bf16" and det["precision"] in ("float32", "bf16x3")
    assert b16["n_positions"] == det["n_positions"]
    # --rescore-top K: the best K re-scored exactly, as the JSON says
    rc, _, _ = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                     "--out", tmp_path / "or.png", "--json", tmp_path / "dr.json", "--top-k", 3, "--rescore-top", 7, *grid], capsys)
    again = json.loads((tmp_path / "dr.json").read_text())
    assert rc == 0 and again["rescored"] == 7 and det["rescored"] == 0
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "op.png", "--detector", "exact", "--precision", "bf16", *grid], capsys)
    assert rc == 2 and err.startswith("error: --precision is an option of the fast detector")
    # the synthetic grasps' plate edges are nearer 20 than 40 px: --learned-sizes leaves out the w = 40 candidates
    assert det["learned_sizes"] is False and det["skipped_sizes"] == 0
    for detector in ("fast", "exact"):
        rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                           "--out", tmp_path / "ol.png", "--json", tmp_path / "dl.json", "--top-k", 3, "--learned-sizes",
                           "--detector", detector, *grid], capsys)
        learned = json.loads((tmp_path / "dl.json").read_text())
        assert rc == 0, err
        assert learned["learned_sizes"] is True and learned["skipped_sizes"] == learned["n_candidates"] == det["n_candidates"] // 2
        assert all(r["rect"][3] == 20 for r in learned["top_k"])
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "ol.png", "--learned-sizes", "--size-prior", 0, *grid], capsys)
    assert rc == 2 and "--learned-sizes scores the (w, h) pairs of the training grasps" in err
    rc, _, _ = _run(["cv", "--task", "detection", "--data", root, "--config", cfg, "--split", "image", "--folds", 2,
                     "--detector", "fast", "--max-test-images", 1, "--json", tmp_path / "cv.json", "--no-progress", "--top-k", 2, *grid],
                    capsys)
    cv = json.loads((tmp_path / "cv.json").read_text())
    assert rc == 0 and cv["task"] == "detection" and cv["complete"] and len(cv["folds"]) == 2
    assert cv["n_test_images"] == 2 and cv["n_images"] == len(CornellDataset(root))  # one test image per fold
    assert all("accuracy_score_top1" in f for f in cv["folds"])
    saved = json.loads((tmp_path / "cv.ckpt.json").read_text())
    assert saved["consensus"] == 300 and saved["detector_kwargs"] == {"top_k": 2, "stride": 20, "sizes": [20, 40], "angles_deg": [0, 45, 90, 135]}
    rc, _, _ = _run(["cv", "--task", "detection", "--data", root, "--config", cfg, "--split", "image", "--folds", 2,
                     "--detector", "fast", "--max-test-images", 1, "--json", tmp_path / "cvl.json", "--no-progress", "--top-k", 2,
                     "--learned-sizes", *grid], capsys)
    assert rc == 0 and json.loads((tmp_path / "cvl.ckpt.json").read_text())["detector_kwargs"]["learned_sizes"] is True
    rc, _, err = _run(["cv", "--task", "detection", "--data", root, "--config", cfg, "--folds", 2, "--no-progress",
                       "--learned-sizes", "--size-prior", 0, *grid], capsys)
    assert rc == 2 and "--learned-sizes scores the (w, h) pairs" in err
    rc, _, err = _run(["evaluate", "--task", "detection", "--model", tmp_path / "m", "--data", root, "--no-progress",
                       "--sizes", "0,20"], capsys)
    assert rc == 2 and "sizes must be" in err
    # bad values and paths: a one-line error before any work, no traceback
    src = ["--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff"]
    for argv, message in (
        (["detect", *src, "--out", tmp_path, *grid], "is a folder; name the file to write"),
        (["detect", *src, "--out", tmp_path / "o.jpeg", *grid], "the file is written as PNG; name a file ending in .png"),
        (["detect", *src, "--out", tmp_path / "o.png", "--sizes", "20", "--angles", "0", "--stride", 10000], "candidate grid is empty"),
        (["detect", *src, "--out", tmp_path / "o.png", "--detector", "exact", "--top-k", 0, *grid], "top_k must be"),
        (["cv", "--task", "detection", "--data", root, "--config", cfg, "--folds", 2, "--max-test-images", 0, "--no-progress", *grid],
         "max_test_images must be"),
        (["export", "--model", tmp_path / "m", "--format", "onnx", "--out", tmp_path], "is a folder"),
    ):
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and message in err, (argv, err)
    # a point cloud is read as one whatever the suffix's case
    from dlsr_torch.data import read_depth_tiff, write_pcd

    depth, mask = read_depth_tiff(d / "pcd0100d.tiff")
    write_pcd(tmp_path / "cloud.PCD", depth, mask)
    rc, _, err = _run(["detect", *src[:4], "--depth", tmp_path / "cloud.PCD", "--out", tmp_path / "p.png", "--json", tmp_path / "p.json",
                       "--top-k", 3, *grid], capsys)
    assert rc == 0, err
    assert len(json.loads((tmp_path / "p.json").read_text())["top_k"]) == 3
    # flag values argparse refuses, naming the flag (not the model file), and a flag of the other detector
    for flag, value in (("--size-prior", -1), ("--size-prior", "nan"), ("--rescore-top", -2)):
        with pytest.raises(SystemExit) as exit_info:
            _run(["detect", *src, "--out", tmp_path / "o.png", flag, value, *grid], capsys)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and f"argument {flag}: must be" in err and "model.json" not in err
    with pytest.raises(SystemExit) as exit_info:  # a count: refused by the parser, before the data is read
        _run(["cv", "--task", "detection", "--data", root, "--config", cfg, "--folds", 2, "--hard-negatives", -3, "--no-progress",
              "--json", tmp_path / "hn.json", *grid], capsys)
    assert exit_info.value.code == 2 and "argument --hard-negatives: must be an integer >= 0" in capsys.readouterr().err
    rc, _, err = _run(["detect", *src, "--out", tmp_path / "o.png", "--detector", "exact", "--rescore-top", 5, *grid], capsys)
    assert rc == 2 and err.startswith("error: --rescore-top is an option of the fast detector")
    from dlsr_torch.data import write_depth_tiff

    write_depth_tiff(tmp_path / "zero.tiff", torch.zeros(240, 320))
    rc, _, err = _run(["detect", *src[:4], "--depth", tmp_path / "zero.tiff", "--out", tmp_path / "z.png", *grid], capsys)
    assert rc == 2 and "zero.tiff: depth file has no valid pixel" in err
    write_depth_tiff(tmp_path / "small.tiff", torch.ones(120, 160))  # another image's size than the rgb
    rc, _, err = _run(["detect", *src[:4], "--depth", tmp_path / "small.tiff", "--out", tmp_path / "s.png", *grid], capsys)
    assert rc == 2 and "small.tiff: the depth is (120, 160) but rgb" in err and "(240, 320)" in err


def test_device_flag(tmp_path, capsys):
    """--device of train, evaluate and detect: cpu gives the default's numbers; a device that
    cannot be used here is a one-line error before any work (no model folder, no overlay)."""
    from dlsr_torch.data import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=3, seed=2, height=240, width=320)
    grid = ["--sizes", "20,40", "--angles", "0,90", "--stride", 20]
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 12\n  max_train_patches: 5000\n  random_negatives: 3\n")
    for name, extra in (("m", []), ("mc", ["--device", "cpu"])):
        rc, _, _ = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / name, "--no-progress",
                         "--json", tmp_path / f"{name}.json", *extra], capsys)
        assert rc == 0
    info = [json.loads((tmp_path / f"{n}.json").read_text()) for n in ("m", "mc")]
    assert info[1]["device"] == "cpu" and info[0]["train_accuracy"] == info[1]["train_accuracy"]
    rc, _, _ = _run(["evaluate", "--model", tmp_path / "mc", "--data", root, "--device", "cpu", "--json", tmp_path / "e.json",
                     "--no-progress"], capsys)
    assert rc == 0 and json.loads((tmp_path / "e.json").read_text())["accuracy"] == info[1]["train_accuracy"]
    d = root / "01"
    src = ["--model", tmp_path / "mc", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff", "--top-k", 2, *grid]
    for name, extra in (("d", []), ("dc", ["--device", "cpu"])):
        rc, _, _ = _run(["detect", *src, "--out", tmp_path / f"{name}.png", "--json", tmp_path / f"{name}.json", *extra], capsys)
        assert rc == 0
    tops = [json.loads((tmp_path / f"{n}.json").read_text())["top_k"] for n in ("d", "dc")]
    assert tops[0] == tops[1]
    bad = ["gpu"] + ([] if torch.cuda.is_available() else ["cuda"])
    for dev in bad:
        message = "is not a device torch knows" if dev == "gpu" else "cannot be used (torch.cuda.is_available() is False here)"
        for argv, made in (
            (["train", "--data", root, "--config", cfg, "--out", tmp_path / "never", "--no-progress"], tmp_path / "never"),
            (["evaluate", "--model", tmp_path / "mc", "--data", root, "--no-progress"], None),
            (["evaluate", "--task", "detection", "--model", tmp_path / "mc", "--data", root, "--no-progress", *grid], None),
            (["detect", *src, "--out", tmp_path / "never.png"], tmp_path / "never.png"),
        ):
            rc, _, err = _run([*argv, "--device", dev], capsys)
            assert rc == 2 and f"device {dev!r}" in err and message in err, (argv, err)
            assert made is None or not made.exists()


def test_train_and_evaluate_refuse_data_without_labels(tmp_path, capsys):
    from dlsr_torch.data import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=5, height=240, width=320)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n")
    rc, _, _ = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0
    for f in (root / "01").glob("*cpos.txt"):
        f.write_text("")
    rc, _, err = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m2", "--no-progress"], capsys)
    assert rc == 2 and "no grasp rectangle (pcdXXXXcpos.txt) to learn from" in err
    rc, _, err = _run(["evaluate", "--task", "detection", "--model", tmp_path / "m", "--data", root, "--no-progress"], capsys)
    assert rc == 2 and "no image has a grasp rectangle" in err
    for f in (root / "01").glob("*cneg.txt"):
        f.write_text("")
    rc, _, err = _run(["evaluate", "--model", tmp_path / "m", "--data", root, "--no-progress"], capsys)
    assert rc == 2 and "no labelled rectangle" in err  # not an accuracy of NaN


def test_train_and_evaluate_count_the_label_lines_they_drop(tmp_path, capsys):
    """A rectangle with NaN corners is dropped with a warning when the dataset is read, and train's
    and evaluate's JSON say how many were: the crops are of the other rectangles."""
    from dlsr_torch.data import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=2, seed=5, height=240, width=320)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n")
    argv = ["train", "--data", root, "--config", cfg, "--out", tmp_path / "m", "--no-progress", "--json", tmp_path / "t.json"]
    rc, _, _ = _run(argv, capsys)
    clean = json.loads((tmp_path / "t.json").read_text())
    assert rc == 0 and clean["n_dropped_rectangles"] == 0
    pos = root / "01" / "pcd0100cpos.txt"
    pos.write_text(pos.read_text() + "NaN NaN\nNaN NaN\nNaN NaN\nNaN NaN\n")  # one more rectangle, its corners NaN
    with pytest.warns(UserWarning, match="NaN"):
        rc, _, _ = _run(argv, capsys)
    t = json.loads((tmp_path / "t.json").read_text())
    assert rc == 0 and t["n_dropped_rectangles"] == 1 and t["n_rectangles"] == clean["n_rectangles"]
    with pytest.warns(UserWarning, match="NaN"):
        rc, _, _ = _run(["evaluate", "--model", tmp_path / "m", "--data", root, "--no-progress", "--json", tmp_path / "e.json"], capsys)
    e = json.loads((tmp_path / "e.json").read_text())
    assert rc == 0 and e["n_dropped_rectangles"] == 1 and e["n_rectangles"] == clean["n_rectangles"]


def test_long_verbs_check_depth_files_and_channels_before_reading(tmp_path, capsys, monkeypatch):
    """train, evaluate, cv, table1 and fig5 refuse a root with images that have no depth file, all
    of them named, before they read an image (it would stop the run at the first such image, minutes
    into the full dataset's point clouds); and a config for other than the 8 RGB-D channels."""
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "s", n_images=3, seed=5, height=240, width=320)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n")
    ids = CornellDataset(root).image_ids
    for i in ids[1:]:
        (root / "01" / f"pcd{i}d.tiff").unlink()

    def no_reading(self, i):
        raise AssertionError("an image was read before the check")

    monkeypatch.setattr(CornellDataset, "__getitem__", no_reading)
    model = tmp_path / "m"
    model.mkdir()
    for argv in (["train", "--config", cfg, "--out", tmp_path / "m2"], ["evaluate", "--model", model],
                 ["evaluate", "--task", "detection", "--model", model], ["cv", "--config", cfg],
                 ["table1", "--out", tmp_path / "t1"], ["fig5", "--config", cfg, "--sizes", "8", "--out", tmp_path / "f5"]):
        if argv[0] == "evaluate":
            monkeypatch.setattr("dlsr_torch.io.load_model", lambda *a, **k: None)
        rc, _, err = _run([*argv, "--data", root, "--no-progress"], capsys)
        assert rc == 2 and f"2 of 3 images have neither pcdXXXXd.tiff nor the point cloud pcdXXXX.txt (--depth-source auto): {ids[1]}, {ids[2]}" in err, (argv, err)
    rc, _, err = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m2", "--depth-source", "pcd"], capsys)
    assert rc == 2 and "3 of 3 images have no point cloud pcdXXXX.txt (--depth-source pcd)" in err
    cfg4 = tmp_path / "c4.yaml"
    cfg4.write_text("model:\n  learner: nkm\n  coder: n\n  n_channels: 4\n")
    for argv in (["train", "--out", tmp_path / "m3"], ["cv"]):
        rc, _, err = _run([*argv, "--data", root, "--config", cfg4], capsys)
        assert rc == 2 and "n_channels: 4 in the config, but crops of RGB-D images have the 8 channels R, G, B, K, D, Nx, Ny, Nz" in err


def test_a_lars_model_detects_through_its_stored_proposals(tmp_path, capsys):
    """train stores a LARS model's proposal model; detect then ranks with it and re-scores the
    consensus's candidates with the model: the JSON scores are the model's own (plus the prior)."""
    from dlsr_torch.cli import _model_size_prior
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset
    from dlsr_torch.io import load_model

    root = write_synthetic_dataset(tmp_path / "s", n_images=3, seed=6, height=240, width=320)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: lars\n  alpha: 0.5\n  n_components: 16\n  max_train_patches: 10000\n")
    rc, _, _ = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0
    proposals = load_model(tmp_path / "m" / "proposals")
    model = load_model(tmp_path / "m")
    assert model.features.coder.name == "lars" and proposals.features.coder.name == "st" and proposals.features.coder.tau == 0.5
    d = root / "01"
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "o.png", "--json", tmp_path / "d.json", "--top-k", 3, "--sizes", "20,40",
                       "--angles", "0,90", "--stride", 20, "--consensus", 50], capsys)
    det = json.loads((tmp_path / "d.json").read_text())
    assert rc == 0 and "proposal model" in err and det["proposals"] == "st" and det["rescored"] == 50
    corners = torch.tensor([t["corners"] for t in det["top_k"]], dtype=torch.float64)
    rects = torch.tensor([t["rect"] for t in det["top_k"]], dtype=torch.float64)
    want = model.score_rectangles(CornellDataset(root)[0], corners).double() + _model_size_prior(tmp_path / "m", 1.0)(rects).double()
    torch.testing.assert_close(torch.tensor([t["score"] for t in det["top_k"]], dtype=torch.float64), want, rtol=1e-5, atol=1e-5)
    # a proposal model beside another model (its checksum names the model it was trained for) is refused
    import shutil

    from dlsr_torch.io import save_model

    save_model(proposals, tmp_path / "other")
    shutil.copytree(tmp_path / "m" / "proposals", tmp_path / "other" / "proposals")
    rc, _, err = _run(["detect", "--model", tmp_path / "other", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "o2.png", "--sizes", "20,40", "--angles", "0,90", "--stride", 20], capsys)
    assert rc == 2 and "the proposal model was trained for another model" in err
    # a model without a cascade trained into the folder removes the old proposal model, which
    # the detectors would otherwise rank by
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 16\n  max_train_patches: 10000\n")
    rc, _, err = _run(["train", "--data", root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0 and "removed" in err and not (tmp_path / "m" / "proposals").exists()
    rc, _, err = _run(["detect", "--model", tmp_path / "m", "--rgb", d / "pcd0100r.png", "--depth", d / "pcd0100d.tiff",
                       "--out", tmp_path / "o3.png", "--json", tmp_path / "d3.json", "--sizes", "20,40", "--angles", "0,90",
                       "--stride", 20], capsys)
    assert rc == 0 and "proposal model" not in err and json.loads((tmp_path / "d3.json").read_text()).get("proposals") is None


def test_demo_runs_end_to_end_small(tmp_path, capsys):
    """The README's main job, with fewer and smaller parts: scenes, training, detection, overlay, JSON."""
    rc, out, _ = _run(["demo", "--out", tmp_path / "d", "--n", 4, "--test", 1, "--n-components", 16], capsys)
    assert rc == 0 and "4/4 fast detection on 1 unseen scenes" in out
    result = json.loads((tmp_path / "d" / "demo.json").read_text())
    assert result["n_train_images"] == 3 and result["n_test_images"] == 1
    assert 0 <= result["recognition_accuracy"] <= 1 and result["detection_accuracy"] in (0.0, 1.0)
    assert (tmp_path / "d" / "overlay.png").is_file() and (tmp_path / "d" / "model" / "model.safetensors").is_file()
    rc, _, err = _run(["demo", "--out", tmp_path / "e", "--n", 2, "--test", 1], capsys)
    assert rc == 2 and err.startswith("error: need --test >= 1 and at least 2 training scenes")


def test_augment_flag_of_train_and_cv(synthetic_root, tmp_path, capsys):
    """--augment replaces the config's symmetry copies; the model records them."""
    from dlsr_torch.cli import _with_augment
    from dlsr_torch.pipeline import PipelineConfig

    base = PipelineConfig(augment=["turn"])
    assert _with_augment(base, None).augment == ["turn"] and _with_augment(base, "none").augment == []
    assert _with_augment(base, "mirror,turn").augment == ["turn", "mirror"]
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 8\n  max_train_patches: 5000\n")
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", cfg, "--out", tmp_path / "m", "--no-progress", "--augment",
                     "turn,mirror", "--json", tmp_path / "t.json"], capsys)
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    t = json.loads((tmp_path / "t.json").read_text())
    assert rc == 0 and meta["config"]["augment"] == ["turn", "mirror"] and t["n_training_crops"] == 4 * t["n_rectangles"]
    rc, _, err = _run(["cv", "--task", "recognition", "--data", synthetic_root, "--config", cfg, "--folds", 2, "--inner-folds", 2,
                       "--augment", "flip", "--no-progress"], capsys)
    assert rc == 2 and "unknown augment ['flip']" in err


def test_cv_grid_flags_search_zca_eps_and_copies(synthetic_root, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 8\n  max_train_patches: 5000\n")
    rc, _, _ = _run(["cv", "--task", "recognition", "--data", synthetic_root, "--config", cfg, "--folds", 2, "--inner-folds", 2,
                     "--grid-zca-eps", 0.01, 0.1, "--grid-augment", "none", "--grid-augment", "turn", "--json", tmp_path / "cv.json",
                     "--no-progress"], capsys)
    cv = json.loads((tmp_path / "cv.json").read_text())
    assert rc == 0 and cv["grid"]["zca_eps"] == [0.01, 0.1] and cv["grid"]["augment"] == [[], ["turn"]]
    assert all(f["chosen"]["zca_eps"] in (0.01, 0.1) and f["chosen"]["augment"] in ([], ["turn"]) for f in cv["folds"])
    rc, _, err = _run(["cv", "--task", "recognition", "--data", synthetic_root, "--config", cfg, "--folds", 2,
                       "--grid-zca-eps", -1, "--no-progress"], capsys)
    assert rc == 2 and "zca_eps values must be finite numbers > 0" in err
    rc, _, err = _run(["cv", "--task", "detection", "--data", synthetic_root, "--config", cfg, "--grid-zca-eps", "0.01"], capsys)
    assert rc == 2 and "apply to --task recognition only" in err
    # and the reverse: detection's options are refused with --task recognition, not ignored
    rc, _, err = _run(["cv", "--task", "recognition", "--data", synthetic_root, "--config", cfg, "--detector", "exact",
                       "--hard-negatives", 5, "--angles", "0,90", "--consensus", 0], capsys)
    assert rc == 2 and "error: --detector, --hard-negatives, --angles, --consensus apply to --task detection only" in err
    # --mine-top reaches detection_cross_validation, which refuses it without a cascade to mine through
    rc, _, err = _run(["cv", "--task", "detection", "--data", synthetic_root, "--config", cfg, "--folds", 2, "--hard-negatives", 3,
                       "--mine-top", 6, "--no-progress"], capsys)
    assert rc == 2 and "mine_top = 6" in err and "needs proposals" in err


def test_table1_with_a_grid(synthetic_root, tmp_path, capsys):
    configs = tmp_path / "configs"
    configs.mkdir()
    (configs / "nkm_n.yaml").write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 8\n  max_train_patches: 5000\n")
    rc, out, _ = _run(["table1", "--data", synthetic_root, "--configs", configs, "--only", "nkm_n", "--folds", 2, "--inner-folds", 2,
                       "--grid-zca-eps", 0.01, 0.1, "--out", tmp_path / "t", "--no-progress"], capsys)
    table = json.loads((tmp_path / "t" / "table_image.json").read_text())
    assert rc == 0 and "| NKM |" in out and table["grid"]["zca_eps"] == [0.01, 0.1]
    assert all(f["chosen"]["zca_eps"] in (0.01, 0.1) for f in table["results"]["nkm_n"]["folds"])


def test_patch_norm_flag_of_train_cv_and_table1(synthetic_root, tmp_path, capsys):
    """--patch-norm replaces the config's patch_norm; the model, the CV result and the table record it."""
    from dlsr_torch.cli import _PATCH_NORMS
    from dlsr_torch.patches import PATCH_NORMS

    assert _PATCH_NORMS == PATCH_NORMS
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: n\n  n_components: 8\n  max_train_patches: 5000\n")
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", cfg, "--out", tmp_path / "m", "--no-progress", "--patch-norm",
                     "standardize"], capsys)
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert rc == 0 and meta["config"]["patch_norm"] == "standardize"
    normed = tmp_path / "normed.yaml"  # as configs/recognition/*.yaml: --patch-norm none gives the paper's setting
    normed.write_text(cfg.read_text() + "  patch_norm: standardize\n")
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", normed, "--out", tmp_path / "p", "--no-progress", "--patch-norm",
                     "none"], capsys)
    assert rc == 0 and json.loads((tmp_path / "p" / "model.json").read_text())["config"]["patch_norm"] == "none"
    rc, _, _ = _run(["cv", "--task", "recognition", "--data", synthetic_root, "--config", cfg, "--folds", 2, "--inner-folds", 2,
                     "--patch-norm", "center", "--json", tmp_path / "cv.json", "--no-progress"], capsys)
    assert rc == 0 and json.loads((tmp_path / "cv.json").read_text())["config"]["patch_norm"] == "center"
    configs = tmp_path / "configs"
    configs.mkdir()
    (configs / "nkm_n.yaml").write_text(cfg.read_text())
    rc, _, _ = _run(["table1", "--data", synthetic_root, "--configs", configs, "--only", "nkm_n", "--folds", 2, "--inner-folds", 2,
                     "--patch-norm", "standardize", "--out", tmp_path / "t", "--no-progress"], capsys)
    table = json.loads((tmp_path / "t" / "table_image.json").read_text())
    assert rc == 0 and table["results"]["nkm_n"]["config"]["patch_norm"] == "standardize"
    with pytest.raises(SystemExit):
        main(["train", "--data", str(synthetic_root), "--config", str(cfg), "--out", str(tmp_path / "x"), "--patch-norm", "local"])


def test_train_and_evaluate_over_many_images_compile_their_coders(synthetic_root, tmp_path, capsys, monkeypatch):
    """``train`` and ``evaluate --task recognition`` on 8 images or more (here 10) run their
    batched coders compiled (OMP here: a counting stand-in for its kernel), unless
    ``DLSR_COMPILE=0``; the accuracy is the same either way."""
    from dlsr_torch import _compile
    from dlsr_torch.coding.omp import _omp_codes

    calls = []

    def recording(*args):  # stands in for the compiled kernel: the same codes, counted
        calls.append(1)
        return _omp_codes(*args)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"omp_codes": recording})
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  learner: nkm\n  coder: omp\n  n_components: 16\n  n_nonzero_coefs: 2\n  max_train_patches: 10000\n")
    monkeypatch.setenv("DLSR_COMPILE", "0")
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", cfg, "--out", tmp_path / "m", "--no-progress"], capsys)
    assert rc == 0 and not calls
    rc, _, _ = _run(["evaluate", "--task", "recognition", "--model", tmp_path / "m", "--data", synthetic_root, "--no-progress",
                     "--json", tmp_path / "eager.json"], capsys)
    assert rc == 0 and not calls
    monkeypatch.delenv("DLSR_COMPILE")
    rc, _, _ = _run(["evaluate", "--task", "recognition", "--model", tmp_path / "m", "--data", synthetic_root, "--no-progress",
                     "--json", tmp_path / "compiled.json"], capsys)
    assert rc == 0 and calls
    eager, compiled = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("eager", "compiled"))
    assert compiled["accuracy"] == eager["accuracy"]
    n = len(calls)
    rc, _, _ = _run(["train", "--data", synthetic_root, "--config", cfg, "--out", tmp_path / "m2", "--no-progress"], capsys)
    assert rc == 0 and len(calls) > n
