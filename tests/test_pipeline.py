"""End-to-end recognition pipeline: config validation, fit, features, save/load."""

import json

import pytest
import torch

from dlsr_torch.errors import ConfigError, DataFormatError, NotFittedError, ShapeError
from dlsr_torch.io import load_model, save_model
from dlsr_torch.pipeline import DLSRFeatures, GraspRecognizer, PipelineConfig, labelled_crops

SMALL = dict(n_components=24, max_train_patches=20_000, C=0.1)


@pytest.fixture(scope="module")
def crops(synthetic_root):
    from dlsr_torch.data import CornellDataset

    ds = CornellDataset(synthetic_root)
    return labelled_crops(ds[i] for i in range(len(ds)))


@pytest.fixture(scope="module")
def trained(crops):
    c, m, y, _ = crops
    return GraspRecognizer(PipelineConfig(learner="nkm", coder="n", **SMALL)).fit(c, m, y)


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(learner="pca"), "unknown learner 'pca'"),
        (dict(coder="fista"), "unknown coder 'fista'"),
        (dict(C=-1.0), "C must be a finite number > 0"),
        (dict(n_components=0), "n_components must be a positive integer"),
        (dict(patch_size=30), "patch_size"),
        (dict(tau=-0.1), "tau"),
        # YAML's true is a bool, and a bool is an int to Python: refused as a number
        (dict(C=True), "C must be a finite number > 0, got True"),
        (dict(tau=True), "tau must be a finite number >= 0, got True"),
        (dict(seed="banana"), "seed must be an integer >= 0, got 'banana'"),
        (dict(seed=-1), "seed must be an integer >= 0"),
        # learner_kwargs are checked against the learner when the config is made, not after cropping
        (dict(learner_kwargs={"max_itr": 3}), r"learner_kwargs \['max_itr'\] are not options of the nkm learner \(NormalizedKMeans: .*max_iter"),
        (dict(learner="odl1", learner_kwargs={"max_iters": 3}), r"not options of the odl1 learner \(ODL1: .*max_iter"),
        (dict(learner_kwargs={"seed": 3}), r"learner_kwargs must not set \['seed'\]"),
        (dict(learner_kwargs=[3]), "learner_kwargs must be a mapping"),
        # ODL fixes its sparsity itself (a TypeError when the learner was built)
        (dict(learner="odl0", coder="omp", learner_kwargs={"sparsity": "l1"}), r"\['sparsity'\] are not options of the odl0"),
        # the natural coder codes with the learner's own lambda / gamma: one value, the config's
        (dict(learner="odl1", coder="n", learner_kwargs={"alpha": 0.2}), "must not set 'alpha' with coder 'n'"),
        (dict(learner="odl0", coder="n", learner_kwargs={"n_nonzero_coefs": 2}), "must not set 'n_nonzero_coefs' with coder 'n'"),
    ],
)
def test_bad_configs(bad, match):
    with pytest.raises(ConfigError, match=match):
        PipelineConfig(**bad)


def test_learner_kwargs_that_are_allowed():
    from dlsr_torch.dictionaries import check_learner_kwargs

    # another coder may learn with one lambda and code with another
    assert PipelineConfig(learner="odl1", coder="lars", learner_kwargs={"alpha": 0.2}).coder_spec().alpha == 0.1
    check_learner_kwargs("ODL1", {"alpha": 0.2})  # names as make_learner takes them
    with pytest.raises(ConfigError, match="unknown dictionary learner 'pca'"):
        check_learner_kwargs("pca", {})


def test_unknown_option_and_yaml(tmp_path):
    with pytest.raises(ConfigError, match="unknown pipeline option"):
        PipelineConfig.from_dict({"learnr": "nkm"})
    p = tmp_path / "c.yaml"
    p.write_text("model:\n  learner: gsvq\n  coder: st\n  tau: 0.5\ntrainer:\n  max_epochs: 3\n")
    cfg = PipelineConfig.from_yaml(p)
    assert (cfg.learner, cfg.coder, cfg.tau) == ("gsvq", "st", 0.5)
    p.write_text("model: [1, 2\n")
    with pytest.raises(DataFormatError, match="not valid YAML"):
        PipelineConfig.from_yaml(p)
    with pytest.raises(DataFormatError, match="not found"):
        PipelineConfig.from_yaml(tmp_path / "missing.yaml")
    with pytest.raises(DataFormatError, match="is a folder; --config names a YAML file"):
        PipelineConfig.from_yaml(tmp_path)
    # a file that is not text (a PNG renamed) is named, not a UnicodeDecodeError
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(DataFormatError, match="c.yaml: cannot read the config as text"):
        PipelineConfig.from_yaml(p)
    # options indented out of model: would be ignored: refused, named
    p.write_text("model:\n  learner: nkm\n  coder: n\nn_components: 16\nC: 5\ntrainr:\n  max_epochs: 3\n")
    with pytest.raises(DataFormatError, match=r"top-level key\(s\) \['C', 'n_components', 'trainr'\] are not sections"):
        PipelineConfig.from_yaml(p)
    # the configs' own sections are all accepted
    p.write_text("seed_everything: 1\nmodel:\n  learner: nkm\ndata:\n  fold: 0\ntrainer:\n  max_epochs: 3\nckpt_path: null\n")
    assert PipelineConfig.from_yaml(p).learner == "nkm"
    from pathlib import Path

    for f in sorted((Path(__file__).parents[1] / "configs").rglob("*.yaml")):
        if "graspnet" not in f.parts:
            PipelineConfig.from_yaml(f)


def test_crops_and_labels(crops):
    c, m, y, idx = crops
    assert c.shape[1:] == (8, 24, 24) and m.shape == (c.shape[0], 24, 24)
    assert y.dtype == torch.bool and 0 < int(y.sum()) < y.numel()
    assert idx.max() == 9


def test_fit_features_and_accuracy(trained, crops):
    c, m, y, _ = crops
    f = trained.features(c, m)
    assert f.shape == (c.shape[0], 8 * 24)
    assert (f >= 0).all(), "polarity-split, sum-pooled codes are non-negative"
    d = trained.features.dictionary
    torch.testing.assert_close(d.norm(dim=1), torch.ones(24), atol=1e-5, rtol=0)
    # the synthetic grasps are separable: training accuracy well above chance
    assert float((trained.predict(c, m) == y).double().mean()) > 0.85


def test_unfitted_and_bad_shapes(crops):
    c, m, y, _ = crops
    model = GraspRecognizer(PipelineConfig(**SMALL))
    with pytest.raises(NotFittedError, match="not fitted"):
        model.predict(c[:2], m[:2])
    with pytest.raises(ShapeError, match="crops"):
        model.features.fit(c[:, :3], m)


@pytest.mark.parametrize("coder", ["lars", "mlars", "omp", "momp", "st", "kmt"])
def test_every_coder_runs(coder, crops):
    c, m, y, _ = crops
    cfg = PipelineConfig(learner="rp", coder=coder, alpha=0.5, n_nonzero_coefs=3, tau=0.25, **SMALL)
    feats = DLSRFeatures(cfg).fit(c[:40], m[:40])
    f = feats(c[:8], m[:8])
    assert f.shape == (8, 8 * 24) and torch.isfinite(f).all()


@pytest.mark.parametrize("coder", ["lars", "mlars"])
def test_forward_alphas_equals_forward_at_each_alpha(coder, crops):
    from dlsr_torch.coding.natural import Coder

    c, m, y, _ = crops
    cfg = PipelineConfig(learner="rp", coder=coder, alpha=0.5, **SMALL)
    feats = DLSRFeatures(cfg).fit(c[:40], m[:40])
    alphas = [1.0, 0.25]
    path = feats.forward_alphas(c[:12], m[:12], alphas)
    assert path.shape == (2, 12, 8 * 24)
    for a, f in zip(alphas, path):
        feats.coder = Coder(coder, alpha=a)
        torch.testing.assert_close(f, feats(c[:12], m[:12]), atol=1e-3, rtol=1e-4)
    assert not torch.allclose(path[0], path[1])
    with pytest.raises(ConfigError, match="needs a LARS coder"):
        DLSRFeatures(PipelineConfig(learner="rp", coder="omp", **SMALL)).fit(c[:40], m[:40]).forward_alphas(c[:2], m[:2], alphas)


def test_save_load_round_trip(trained, crops, tmp_path):
    c, m, _, _ = crops
    save_model(trained, tmp_path / "model")
    loaded = load_model(tmp_path / "model")
    a, b = trained.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(trained.decision_function(c, m), loaded.decision_function(c, m))
    assert loaded.config == trained.config


def test_load_errors(trained, tmp_path):
    folder = save_model(trained, tmp_path / "m")
    weights = folder / "model.safetensors"
    data = weights.read_bytes()
    with pytest.raises(DataFormatError, match="model folder does not exist"):
        load_model(tmp_path / "nowhere")
    with pytest.raises(DataFormatError, match="model.safetensors: is a file; a model is a folder"):
        load_model(weights)
    from dlsr_torch.errors import DeviceError

    # the device is checked first, with its own error (not torch's deep in .to)
    with pytest.raises(DeviceError, match="map_location 'gpu' is not a device torch knows"):
        load_model(tmp_path / "nowhere", map_location="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match=r"map_location 'cuda' cannot be used \(torch.cuda.is_available\(\) is False here\)"):
            load_model(folder, map_location="cuda")
    assert load_model(folder, map_location=torch.device("cpu")).features.dictionary.device.type == "cpu"
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError, match="checksum"):
        load_model(folder)
    weights.write_bytes(data)
    original = json.loads((folder / "model.json").read_text())
    # an edited config (another coder or crop size than the weights were learned with) is refused
    for key, value in (("coder", "st" if original["config"]["coder"] != "st" else "omp"), ("crop_size", 30), ("n_components", 25)):
        meta = json.loads(json.dumps(original))
        meta["config"][key] = value
        (folder / "model.json").write_text(json.dumps(meta))
        with pytest.raises(DataFormatError, match="model.json: the config does not match its checksum"):
            load_model(folder)
    # a folder saved before the config checksum existed is still checked against the weights
    meta = json.loads(json.dumps(original))
    del meta["config_sha256"]
    (folder / "model.json").write_text(json.dumps(meta))
    load_model(folder)
    meta["config"]["n_components"] = 25
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(DataFormatError, match="do not fit the model"):
        load_model(folder)
    meta = json.loads(json.dumps(original))
    meta["tensors"][next(iter(meta["tensors"]))] = "garbage"
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(DataFormatError, match="tensor manifest entry"):
        load_model(folder)
    # a manifest or extra of the wrong kind is named, not an AttributeError
    for key, value, message in (("tensors", [1], "'tensors' is list, not a mapping"), ("tensors", None, "'tensors' is NoneType"),
                                ("extra", [1], "'extra' is list, not a mapping")):
        meta = json.loads(json.dumps(original))
        meta[key] = value
        (folder / "model.json").write_text(json.dumps(meta))
        with pytest.raises(DataFormatError, match=message):
            load_model(folder)
    from dlsr_torch.io import model_extra

    with pytest.raises(DataFormatError, match="model.json: 'extra' is list"):
        model_extra(folder)
    (folder / "model.json").write_text("{not json")
    with pytest.raises(DataFormatError, match="not valid JSON"):
        load_model(folder)
    (folder / "model.json").unlink()
    with pytest.raises(DataFormatError, match="missing model.json"):
        load_model(folder)


def test_random_negatives_are_not_grasps_and_seeded(synthetic_root):
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.geometry import rectangle_metric_batch
    from dlsr_torch.pipeline import random_negative_rectangles

    s = CornellDataset(synthetic_root)[0]
    a = random_negative_rectangles(s.positives, 30, image_size=(480, 640), generator=torch.Generator().manual_seed(1))
    b = random_negative_rectangles(s.positives, 30, image_size=(480, 640), generator=torch.Generator().manual_seed(1))
    assert a.shape == (30, 4, 2) and torch.equal(a, b)
    assert not rectangle_metric_batch(a, s.positives).any()
    # the centres stay near the objects
    from dlsr_torch.geometry import corners_to_centre

    d = torch.cdist(corners_to_centre(a)[:, :2], corners_to_centre(s.positives)[:, :2]).amin(dim=1)
    assert float(d.max()) <= 40 * 2**0.5 + 1e-6
    c, m, y, _ = labelled_crops([s], random_negatives=30, seed=0)
    assert int(y.sum()) == s.positives.shape[0] and y.numel() == s.positives.shape[0] + s.negatives.shape[0] + 30
    with pytest.raises(ConfigError, match="random_negatives"):
        PipelineConfig(random_negatives=-1)


def test_rotated_negatives_turn_each_positive_and_drop_grasps():
    from dlsr_torch.geometry import centre_to_corners, corners_to_centre, rectangle_metric_batch
    from dlsr_torch.pipeline import rotated_negative_rectangles

    # two grasps on one spot, 90 degrees apart (a round object), and one elsewhere
    pos = centre_to_corners(torch.tensor([[100.0, 100.0, 0.0, 40.0, 20.0], [100.0, 100.0, torch.pi / 2, 40.0, 20.0],
                                          [300.0, 200.0, 0.3, 50.0, 25.0]], dtype=torch.float64))
    got = rotated_negative_rectangles(pos, 3)
    assert not rectangle_metric_batch(got, pos).any()
    # the 90-degree turns of the first two land on each other and are dropped: 9 - 2 remain
    assert got.shape == (7, 4, 2) and got.dtype == torch.float64
    c = corners_to_centre(got)
    # the third grasp's turns keep its centre and sides, at +90, +45, +135 degrees
    third = c[-3:]
    assert torch.allclose(third[:, :2], torch.tensor([[300.0, 200.0]] * 3, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(third[:, 3:].sort(dim=1).values, torch.tensor([[25.0, 50.0]] * 3, dtype=torch.float64), atol=1e-9)
    turn = torch.rad2deg(third[:, 2] - 0.3).remainder(180.0)
    assert torch.allclose(turn.sort().values, torch.tensor([45.0, 90.0, 135.0], dtype=torch.float64), atol=1e-6)
    assert rotated_negative_rectangles(pos, 1).shape == (1, 4, 2)  # only the third grasp's 90-degree turn survives
    assert rotated_negative_rectangles(pos, 0).shape == (0, 4, 2)
    with pytest.raises(ValueError, match="n must be in 0..3"):
        rotated_negative_rectangles(pos, 4)


def test_labelled_crops_add_rotated_negatives(synthetic_root):
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.pipeline import rotated_negative_rectangles

    s = CornellDataset(synthetic_root)[0]
    n_turned = rotated_negative_rectangles(s.positives, 2).shape[0]
    assert n_turned > 0
    _, _, y, _ = labelled_crops([s], rotated_negatives=2)
    assert int(y.sum()) == s.positives.shape[0] and y.numel() == s.positives.shape[0] + s.negatives.shape[0] + n_turned
    for bad in (-1, 4, True, 1.0):
        with pytest.raises(ConfigError, match="rotated_negatives must be an integer in 0..3"):
            PipelineConfig(rotated_negatives=bad)


def test_labelled_crops_with_symmetry_copies(synthetic_root):
    from dlsr_torch.crops import mirror_crops, turn_crops
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.geometry import corners_to_centre

    ds = CornellDataset(synthetic_root)
    samples = [ds[0], ds[1]]
    c, m, y, i, th = labelled_crops(samples, return_angles=True)
    rects = torch.cat([torch.cat([s.positives, s.negatives]).double() for s in samples])
    torch.testing.assert_close(th, corners_to_centre(rects)[:, 2])
    ac, am, ay, ai, ath = labelled_crops(samples, augment=["turn", "mirror"], return_angles=True)
    n = y.numel()
    assert ac.shape[0] == 4 * n and torch.equal(ay, y.repeat(4)) and torch.equal(ai, i.repeat(4)) and torch.equal(ath, th.repeat(4))
    assert torch.equal(ac[:n], c) and torch.equal(ac[n:2 * n], turn_crops(c, m)[0])
    assert torch.equal(ac[2 * n:3 * n], mirror_crops(c, m, th)[0]) and torch.equal(am[2 * n:3 * n], m.flip(-1))
    assert len(labelled_crops(samples, augment=["turn"])) == 4  # the default return has no angles


def test_config_augment_is_checked_canonical_and_saved(tmp_path, synthetic_root):
    from dlsr_torch.io import load_model, save_model

    cfg = PipelineConfig(augment=["mirror", "turn"])
    assert cfg.augment == ["turn", "mirror"] and PipelineConfig().augment == []
    assert PipelineConfig.from_dict(cfg.to_dict()) == cfg
    for bad, match in (("turn", "augment must be a list"), (["flip"], "unknown augment"), (["turn", "turn"], "twice")):
        with pytest.raises(ConfigError, match=match):
            PipelineConfig(augment=bad)
    path = tmp_path / "cfg.yaml"
    path.write_text("learner: nkm\ncoder: n\naugment: [mirror]\n")
    assert PipelineConfig.from_yaml(path).augment == ["mirror"]
    from dlsr_torch.data import CornellDataset

    ds = CornellDataset(synthetic_root)
    small = PipelineConfig(learner="nkm", coder="n", n_components=8, max_train_patches=5000, augment=["turn", "mirror"])
    crops, mask, labels, _ = labelled_crops([ds[0], ds[1]], augment=small.augment)
    model = GraspRecognizer(small).fit(crops, mask, labels)
    save_model(model, tmp_path / "m")
    back = load_model(tmp_path / "m")
    assert back.config.augment == ["turn", "mirror"]
    torch.testing.assert_close(back.decision_function(crops[:5], mask[:5]), model.decision_function(crops[:5], mask[:5]), atol=0, rtol=0)


@pytest.mark.parametrize("coder,patch_norm", [("kmt", "standardize"), ("kmt", "none"), ("momp", "center"), ("st", "standardize")])
def test_features_equal_the_step_by_step_chain(coder, patch_norm, crops):
    """The features cut standardized patches in one pass and pool the split codes without the
    split tensor (transform_crops, forward_split); they equal the paper's chain step by step."""
    from dlsr_torch.patches import extract_patches
    from dlsr_torch.pooling import quadrant_sum_pool

    c, m, y, _ = crops
    cfg = PipelineConfig(learner="rp", coder=coder, n_nonzero_coefs=3, tau=0.1, patch_norm=patch_norm, **SMALL)
    feats = DLSRFeatures(cfg).fit(c[:40], m[:40])
    c, m = c[:16].clone(), m[:16].clone()
    m[0, :, :12] = False  # half a crop without depth, so some patches are empty and some partial
    x, pm = extract_patches(c, m, cfg.patch_size)
    n, l, p = x.shape
    w = feats.whitening.transform(feats.standardizer.transform(x, pm).reshape(n * l, p))
    codes = feats.coder(w, feats.dictionary, pm.reshape(n * l, p) if feats.coder.uses_mask else None).reshape(n, l, -1)
    split = torch.cat([codes.clamp_min(0), (-codes).clamp_min(0)], dim=2)
    want = quadrant_sum_pool(split, feats.pool.weights.float(), pm.any(dim=2))
    got = feats(c, m)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
    assert torch.equal(feats.patches(c, m)[1], pm)
    if coder == "kmt":
        assert feats.coder.nonnegative and (codes >= 0).all()
    else:
        assert not feats.coder.nonnegative and (codes < 0).any()


@pytest.mark.parametrize("coder,patch_norm", [("kmt", "standardize"), ("st", "none"), ("momp", "center"), ("lars", "none")])
def test_patch_scores_sum_to_the_linear_score(coder, patch_norm, crops):
    """A linear score of the pooled features is the sum of the patches' shares (patch_scores),
    and a share depends only on its own patch: positions= gives the same columns."""
    c, m, y, _ = crops
    cfg = PipelineConfig(learner="rp", coder=coder, n_nonzero_coefs=3, tau=0.1, alpha=0.5, patch_norm=patch_norm, **SMALL)
    feats = DLSRFeatures(cfg).fit(c[:40], m[:40])
    c, m = c[:12].clone(), m[:12].clone()
    m[0, :, :12] = False  # empty and partial patches
    g = torch.Generator().manual_seed(3)
    weights = torch.randn(4, 2 * cfg.n_components, generator=g, dtype=torch.float64)
    shares = feats.patch_scores(c, m, weights)
    assert shares.shape == (12, 19 * 19) and shares.dtype == torch.float64
    want = feats(c, m).double() @ weights.reshape(-1)
    torch.testing.assert_close(shares.sum(dim=1), want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
    empty = ~m[0].unfold(0, 6, 1).unfold(1, 6, 1).reshape(-1, 36).any(dim=1)
    assert empty.any() and bool((shares[0, empty] == 0).all())  # a patch without a valid pixel adds nothing
    pos = torch.tensor([0, 7, 180, 200, 360])
    torch.testing.assert_close(feats.patch_scores(c, m, weights, positions=pos), shares[:, pos], rtol=1e-5, atol=1e-6)
    with pytest.raises(ShapeError, match="weights"):
        feats.patch_scores(c, m, weights[:, :-1])
    with pytest.raises(NotFittedError):
        DLSRFeatures(cfg).patch_scores(c, m, weights)


def test_strict_json_writes_non_finite_floats_as_null():
    from dlsr_torch.io import strict_json

    payload = {"accuracy": float("nan"), "folds": [0.5, float("inf"), (float("-inf"), 1)], "n": 3, "name": "NaN"}
    text = strict_json(payload)
    assert "NaN" not in text.replace('"NaN"', "") and "Infinity" not in text
    assert json.loads(text) == {"accuracy": None, "folds": [0.5, None, [None, 1]], "n": 3, "name": "NaN"}
    # what json.dumps alone writes, and a strict reader refuses
    with pytest.raises(ValueError):
        json.loads(json.dumps(payload), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def test_strict_json_writes_numpy_and_tensor_scalars_as_numbers():
    import numpy as np

    from dlsr_torch.io import strict_json

    payload = {"a": np.float32("nan"), "b": np.float64(0.25), "c": np.int64(3), "d": torch.tensor(0.5), "e": np.bool_(True)}
    assert json.loads(strict_json(payload)) == {"a": None, "b": 0.25, "c": 3, "d": 0.5, "e": True}
    with pytest.raises(TypeError):
        strict_json({"t": torch.ones(2)})  # a tensor that is not a scalar is still refused


def test_save_model_writes_strict_json_and_a_failed_save_keeps_the_old_model(trained, crops, tmp_path):
    import numpy as np

    from dlsr_torch.io import model_extra, weights_checksum

    c, m, _, _ = crops
    folder = save_model(trained, tmp_path / "m", extra={"accuracy": float("nan"), "seconds": np.float32(1.5)})
    text = (folder / "model.json").read_text()
    json.loads(text, parse_constant=lambda const: (_ for _ in ()).throw(ValueError(const)))  # no bare NaN
    assert model_extra(folder) == {"accuracy": None, "seconds": 1.5}
    before = {name: (folder / name).read_bytes() for name in ("model.safetensors", "model.json")}
    other = GraspRecognizer(trained.config.replace(seed=1)).fit(c, m, crops[2])
    with pytest.raises(TypeError, match="extra is not JSON-serialisable"):
        save_model(other, folder, extra={"bad": object()})
    assert {name: (folder / name).read_bytes() for name in before} == before  # nothing written
    assert sorted(p.name for p in folder.iterdir()) == ["model.json", "model.safetensors"]  # no temporary left
    assert torch.equal(load_model(folder).decision_function(c, m), trained.decision_function(c, m))
    # model.json must be an object; a missing one is named
    (folder / "model.json").write_text("[1, 2]")
    with pytest.raises(DataFormatError, match="holds a JSON list, not an object"):
        model_extra(folder)
    with pytest.raises(DataFormatError, match="missing model.json"):
        weights_checksum(tmp_path / "nowhere")


def test_fit_head_with_a_new_C_keeps_the_head_options():
    from dlsr_torch.heads import LinearSVM

    m = GraspRecognizer(PipelineConfig(C=1.0))
    m.svm = LinearSVM(C=1.0, penalize_intercept=True, max_iter=5000, tol=1e-8, standardize=False)
    g = torch.Generator().manual_seed(0)
    m.fit_head(torch.randn(40, 6, generator=g, dtype=torch.float64), torch.arange(40) % 2 == 0, C=0.5)
    assert (m.svm.C, m.svm.penalize_intercept, m.svm.max_iter, m.svm.tol, m.svm.standardize) == (0.5, True, 5000, 1e-8, False)
    assert m.config.C == 0.5


def test_too_few_valid_patches_is_a_config_error_naming_the_remedies(crops):
    c, m, y, _ = crops
    holes = m.clone()
    holes[:, ::3, :] = False  # a masked row every third: no 6 x 6 patch is fully valid
    with pytest.raises(ConfigError, match=r"only 0 fully valid training patches .* --depth-source tiff"):
        GraspRecognizer(PipelineConfig(learner="nkm", coder="n", **SMALL)).fit(c, holes, y)
