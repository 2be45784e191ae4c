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
    # a checkpoint from before a pipeline option existed reads as that option's default ...
    state = json.loads(ckpt.read_text())
    del state["config"]["patch_norm_eps"]
    ckpt.write_text(json.dumps(state))
    again = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False,
                                    checkpoint=ckpt, stop_after=0)
    assert [f["accuracy"] for f in again["folds"]] == [f["accuracy"] for f in full["folds"]]
    # ... and does not match a run that sets it otherwise
    with pytest.raises(ConfigError, match="config differ"):
        nested_cross_validation(ds, CFG.replace(patch_norm_eps=0.5), n_folds=2, n_inner_folds=2, grid=GRID, crops=crops,
                                progress=False, checkpoint=ckpt)


@pytest.mark.parametrize("extra", [{"random_negatives": 3}, {"rotated_negatives": 1}])
def test_negatives_for_detection_are_refused_not_dropped(ds_and_crops, extra):
    """The crops are the labelled rectangles (Table 1): extra negatives were silently unused
    while the result recorded them."""
    ds, crops = ds_and_crops
    key, value = next(iter(extra.items()))
    with pytest.raises(ConfigError, match=f"{key}={value} would not be used"):
        nested_cross_validation(ds, CFG.replace(**extra), n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False)


def test_object_wise_and_bad_split(ds_and_crops):
    ds, crops = ds_and_crops
    res = nested_cross_validation(ds, CFG.replace(coder="n"), split="object", n_folds=2, n_inner_folds=2,
                                  grid=CVGrid(C=(0.1,)), crops=crops, progress=False)
    assert res["complete"]
    with pytest.raises(ConfigError, match="split must be"):
        nested_cross_validation(ds, CFG, split="pixel", n_folds=2, crops=crops, progress=False)
    # the inner folds are named as such, not as the outer n_folds
    with pytest.raises(ConfigError, match="n_inner_folds must be an integer >= 2"):
        nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=1, crops=crops, progress=False)
    with pytest.raises(ConfigError, match=r"n_inner_folds=9 does not fit an outer fold's training part \(5 images\)"):
        nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=9, grid=CVGrid(C=(0.1,)), crops=crops, progress=False)


def test_dictionary_cache_reuses_and_matches(ds_and_crops):
    ds, crops = ds_and_crops
    cache = {}
    a = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False, dictionary_cache=cache)
    assert len(cache) == 2 and not any(f["dictionary_reused"] for f in a["folds"])
    # another coder of the same learner reuses the fold dictionaries ...
    b = nested_cross_validation(ds, CFG.replace(coder="n"), n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False,
                                dictionary_cache=cache)
    assert all(f["dictionary_reused"] for f in b["folds"]) and len(cache) == 2
    # ... and gets exactly what it gets without the cache
    c = nested_cross_validation(ds, CFG.replace(coder="n"), n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False)
    assert [f["accuracy"] for f in b["folds"]] == [f["accuracy"] for f in c["folds"]]


def test_table_and_sweep_write_json_and_markdown(ds_and_crops, tmp_path):
    from dlsr_torch.evaluation.tables import run_dictionary_size_sweep, run_recognition_table

    ds, _ = ds_and_crops
    configs = {"nkm_n": CFG.replace(coder="n"), "nkm_st": CFG, "rp_n": CFG.replace(learner="rp", coder="n")}
    table = run_recognition_table(ds, configs, tmp_path / "t", n_folds=2, n_inner_folds=2, grid=GRID, progress=False)
    assert set(table["results"]) == set(configs)
    md = (tmp_path / "t" / "table_image.md").read_text()
    assert "| NKM |" in md and "| RP |" in md and "ODL-0" not in md
    assert json.loads((tmp_path / "t" / "table_image.json").read_text())["results"]["nkm_n"]["complete"]
    # the second NKM combination reused the first one's dictionaries
    reused = [f["dictionary_reused"] for n in ("nkm_n", "nkm_st") for f in table["results"][n]["folds"]]
    assert reused.count(True) == 2
    # stop_after=0 reports the checkpoints and computes nothing: a new combination stays empty
    again = run_recognition_table(ds, {"nkm_n": configs["nkm_n"], "r_n": CFG.replace(learner="r", coder="n")}, tmp_path / "t",
                                  n_folds=2, n_inner_folds=2, grid=GRID, progress=False, stop_after=0)
    assert again["results"]["nkm_n"]["accuracy_mean"] == table["results"]["nkm_n"]["accuracy_mean"]
    assert again["results"]["nkm_n"]["complete"] and again["results"]["r_n"]["folds"] == []
    assert "| R |" not in (tmp_path / "t" / "table_image.md").read_text()  # a cell with no fold is "–"
    sweep = run_dictionary_size_sweep(ds, CFG.replace(coder="n"), [8, 16], tmp_path / "f", n_folds=2, n_inner_folds=2,
                                      grid=CVGrid(C=(0.1,)), progress=False)
    assert [p["n_components"] for p in sweep["points"]] == [8, 16]
    assert "| 16 |" in (tmp_path / "f" / "fig5_image.md").read_text()


def test_table_cuts_crops_for_each_crop_size(ds_and_crops, tmp_path):
    """A table of configs with other crop sizes runs each on its own crops (it cut them once, at
    the first config's size, and failed in the next config, after the first had run)."""
    from dlsr_torch.evaluation.tables import run_recognition_table

    ds, _ = ds_and_crops
    configs = {"nkm_n": CFG.replace(coder="n"), "nkm_n_small": CFG.replace(coder="n", crop_size=12, patch_size=4)}
    table = run_recognition_table(ds, configs, tmp_path / "t", n_folds=2, n_inner_folds=2, grid=CVGrid(C=(0.1,)), progress=False)
    a, b = table["results"]["nkm_n"], table["results"]["nkm_n_small"]
    assert a["complete"] and b["complete"] and a["config"]["crop_size"] == 24 and b["config"]["crop_size"] == 12
    assert a["n_rectangles"] == b["n_rectangles"]


def test_nested_cv_copies_the_training_part_only(ds_and_crops, monkeypatch):
    """With ``augment`` every fold's dictionary, inner folds and final SVM see the training
    crops and their symmetry copies; the test rectangles are scored as labelled."""
    from dlsr_torch.pipeline import GraspRecognizer

    ds, crops = ds_and_crops
    seen = []
    fit_head = GraspRecognizer.fit_head

    def spy(self, features, labels, C=None):
        seen.append(int(labels.numel()))
        return fit_head(self, features, labels, C=C)

    monkeypatch.setattr(GraspRecognizer, "fit_head", spy)
    grid = CVGrid(C=(0.01,), tau=(0.0,))
    plain = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=grid, crops=crops, progress=False)
    n_plain = list(seen)
    seen.clear()
    copied = nested_cross_validation(ds, CFG.replace(augment=["turn", "mirror"]), n_folds=2, n_inner_folds=2, grid=grid,
                                     crops=crops, progress=False)
    assert seen == [4 * n for n in n_plain]
    assert [f["n_test_rectangles"] for f in copied["folds"]] == [f["n_test_rectangles"] for f in plain["folds"]]
    assert copied["n_rectangles"] == plain["n_rectangles"] == crops.labels.numel()


def test_augmented_crops_mark_their_copies(ds_and_crops):
    _, crops = ds_and_crops
    part = crops.subset([0, 1])
    copied = part.augmented(["turn", "mirror"])
    n = part.labels.numel()
    assert part.is_original().all() and copied.labels.numel() == 4 * n
    assert copied.is_original()[:n].all() and not copied.is_original()[n:].any()
    again = copied.subset([1])  # the marks follow the rows
    assert int(again.is_original().sum()) == int((part.image_index == 1).sum())
    assert again.labels.numel() == 4 * int((part.image_index == 1).sum())


def test_inner_folds_score_the_labelled_crops_only(ds_and_crops, monkeypatch):
    """Inner-fold accuracy, like the outer test accuracy, is measured on the labelled
    rectangles: every labelled crop is scored once per C (in its inner validation fold) and once
    as a test crop, whatever the training copies."""
    from dlsr_torch.heads import LinearSVM

    ds, crops = ds_and_crops
    scored = []
    decision = LinearSVM.decision_function

    def spy(self, x):
        scored.append(int(x.shape[0]))
        return decision(self, x)

    monkeypatch.setattr(LinearSVM, "decision_function", spy)
    grid = CVGrid(C=(0.01,), tau=(0.0,))
    for augment in ([], ["turn", "mirror"]):
        scored.clear()
        nested_cross_validation(ds, CFG.replace(augment=augment), n_folds=2, n_inner_folds=2, grid=grid, crops=crops, progress=False)
        assert sum(scored) == 2 * crops.labels.numel(), augment


def test_grid_chooses_zca_eps_and_copies_on_the_inner_folds(ds_and_crops):
    """Each searched (zca_eps, augment) setting learns its own dictionary per outer fold; the
    fold keeps the setting with the best inner accuracy, and its test accuracy is then that of
    a plain run with the chosen setting in the config (same seeds, same dictionary)."""
    ds, crops = ds_and_crops
    eps, copies = (0.01, 0.1), ((), ("turn",))
    grid = CVGrid(C=GRID.C, tau=GRID.tau, zca_eps=eps, augment=copies)
    res = nested_cross_validation(ds, CFG, n_folds=2, n_inner_folds=2, grid=grid, crops=crops, progress=False)
    assert res["grid"]["zca_eps"] == [0.01, 0.1] and res["grid"]["augment"] == [[], ["turn"]]
    plain = {}
    for f in res["folds"]:
        assert len(f["trials"]) == len(eps) * len(copies) * len(GRID.C) * len(GRID.tau)
        assert {(t["zca_eps"], tuple(t["augment"])) for t in f["trials"]} == {(e, a) for e in eps for a in copies}
        best = max(f["trials"], key=lambda t: t["inner_accuracy"])
        assert f["inner_accuracy"] == best["inner_accuracy"]
        chosen = f["chosen"]
        assert chosen["zca_eps"] in eps and tuple(chosen["augment"]) in copies
        setting = (chosen["zca_eps"], tuple(chosen["augment"]))
        if setting not in plain:
            cfg = CFG.replace(zca_eps=chosen["zca_eps"], augment=list(chosen["augment"]))
            plain[setting] = nested_cross_validation(ds, cfg, n_folds=2, n_inner_folds=2, grid=GRID, crops=crops, progress=False)
        same = plain[setting]["folds"][f["fold"]]
        assert f["accuracy"] == same["accuracy"] and f["inner_accuracy"] == same["inner_accuracy"]
        assert {k: v for k, v in chosen.items() if k not in ("zca_eps", "augment")} == same["chosen"]


def test_grid_without_learning_settings_keeps_the_old_checkpoint_key():
    assert set(CVGrid().to_dict()) == {"C", "alpha", "n_nonzero_coefs", "tau"}
    assert CVGrid().learning_values() == [{}]
    assert CVGrid(zca_eps=(0.1,)).learning_values() == [{"zca_eps": 0.1}]


@pytest.mark.parametrize("kwargs, match", [
    ({"zca_eps": (0.0,)}, "zca_eps values must be finite numbers > 0"),
    ({"zca_eps": (0.1, 0.1)}, "lists a value twice"),
    ({"C": ()}, "at least one value"),
    ({"C": (-1.0,)}, "C values must be"),
    ({"augment": (["flip"],)}, "unknown augment"),
    ({"augment": "turn"}, "must be a sequence of values"),
])
def test_bad_grid(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        CVGrid(**kwargs)


def test_nested_cv_over_many_images_runs_its_coders_compiled(ds_and_crops, monkeypatch):
    """A run over 8 images or more (here 10) runs its folds in ``_compile.compiling(True)``, so
    the batched coders that leave compiling to the library (OMP here) run their compiled
    kernels, unless ``DLSR_COMPILE=0`` or ``compile=False``; the result says which."""
    from dlsr_torch import _compile
    from dlsr_torch.coding.omp import _omp_codes

    ds, crops = ds_and_crops
    assert len(ds) >= _compile.COMPILE_MIN_IMAGES
    calls = []

    def recording(*args):  # stands in for the compiled kernel: the same codes, counted
        calls.append(1)
        return _omp_codes(*args)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"omp_codes": recording})
    cfg, grid = CFG.replace(coder="omp"), CVGrid(C=(1.0,), n_nonzero_coefs=(2,))
    kw = dict(n_folds=2, n_inner_folds=2, grid=grid, crops=crops, progress=False)
    monkeypatch.delenv("DLSR_COMPILE", raising=False)
    compiled = nested_cross_validation(ds, cfg, **kw)
    assert compiled["compile"] is True and calls
    n = len(calls)
    eager = nested_cross_validation(ds, cfg, compile=False, **kw)
    assert eager["compile"] is False and len(calls) == n
    assert [f["accuracy"] for f in eager["folds"]] == [f["accuracy"] for f in compiled["folds"]]
    monkeypatch.setenv("DLSR_COMPILE", "0")
    assert nested_cross_validation(ds, cfg, **kw)["compile"] is False and len(calls) == n
    assert not _compile.default_compile(crops.crops.device)  # the run's choice does not outlive it
