"""Nested cross-validation: folds, hyper-parameter choice on inner folds, resuming."""

import json

import pytest

from dlsr_torch.data import CornellDataset
from dlsr_torch.errors import ConfigError
from dlsr_torch.evaluation.recognition import CVGrid, crops_of_dataset, nested_cross_validation
from dlsr_torch.pipeline import PipelineConfig

CFG = PipelineConfig(learner="nkm", coder="st", n_components=16, max_train_patches=10_000)
GRID = CVGrid(C=(0.01, 1.0), tau=(0.0, 0.5))


@pytest.fixture(scope="module")
def ds_and_crops(synthetic_root):
    ds = CornellDataset(synthetic_root)
    return ds, crops_of_dataset(ds)


def test_nested_cv_chooses_on_inner_folds(ds_and_crops):
    ds, crops = ds_and_crops
    res = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False)
    assert res["complete"] and len(res["folds"]) == 2
    assert 0.0 <= res["accuracy_mean"] <= 1.0
    for f in res["folds"]:
        assert f["chosen"]["C"] in GRID.C and f["chosen"]["tau"] in GRID.tau
        assert len(f["trials"]) == len(GRID.C) * len(GRID.tau)
        best = max(t["inner_accuracy"] for t in f["trials"])
        assert f["inner_accuracy"] == best
    assert sum(f["n_test_images"] for f in res["folds"]) == len(ds)


def test_resume_gives_the_uninterrupted_result(ds_and_crops, tmp_path):
    ds, crops = ds_and_crops
    full = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False)
    ckpt = tmp_path / "cv.ckpt.json"
    part = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False,
                                   checkpoint=ckpt, stop_after=1)
    assert not part["complete"] and len(json.loads(ckpt.read_text())["folds"]) == 1
    resumed = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False, checkpoint=ckpt)
    assert resumed["complete"]
    assert [f["accuracy"] for f in resumed["folds"]] == [f["accuracy"] for f in full["folds"]]
    assert [f["chosen"] for f in resumed["folds"]] == [f["chosen"] for f in full["folds"]]
    # a checkpoint of another run is refused
    with pytest.raises(ConfigError, match="belongs to another run"):
        nested_cross_validation(ds, CFG.replace(n_components=8), n_folds=2, n_inner_folds=2, grid=GRID, crops=crops,
                                progress=False, checkpoint=ckpt)


def test_object_wise_and_bad_split(ds_and_crops):
    ds, crops = ds_and_crops
    res = nested_cross_validation(ds, CFG.replace(coder="n"), split="object", n_folds=2, n_inner_folds=2,
                                  grid=CVGrid(C=(0.1,)), crops=crops, progress=False)
    assert res["complete"]
    with pytest.raises(ConfigError, match="split must be"):
        nested_cross_validation(ds, CFG, split="pixel", n_folds=2, crops=crops, progress=False)
