"""Greedy stacking: a one-layer stack is the recognition pipeline; deeper stacks chain and learn."""

import pytest
import torch

from dlsr_torch.errors import ConfigError, NotFittedError, ShapeError
from dlsr_torch.pipeline import DLSRFeatures, PipelineConfig, labelled_crops
from dlsr_torch.stacking import DictionaryLayer, LayerConfig, StackedDLSR, StackedRecognizer

BASE = PipelineConfig(learner="nkm", coder="st", tau=0.25, n_components=16, max_train_patches=3000, learner_kwargs={"max_iter": 10})


@pytest.fixture(scope="module")
def crops(synthetic_root):
    from dlsr_torch.data import CornellDataset

    ds = CornellDataset(synthetic_root)
    c, m, y, _ = labelled_crops(ds[i] for i in range(3))
    return c, m, y


def two_layers(k1=16, k2=12, coder2="st"):
    first = LayerConfig.from_pipeline(BASE, pool_size=3, pool_stride=2)
    second = LayerConfig(n_channels=2 * k1, patch_size=3, n_components=k2, learner="nkm", coder=coder2, tau=0.1,
                         max_train_patches=3000, learner_kwargs={"max_iter": 10}, seed=1)
    return [first, second]


@pytest.mark.parametrize("coder, patch_norm", [("st", "none"), ("n", "none"), ("momp", "none"), ("n", "standardize"), ("st", "center")])
def test_one_layer_stack_is_the_pipeline(crops, coder, patch_norm):
    c, m, _ = crops
    cfg = BASE.replace(coder=coder, patch_norm=patch_norm)  # every configs/recognition file standardizes each patch
    ref = DLSRFeatures(cfg).fit(c, m)
    stack = StackedDLSR([LayerConfig.from_pipeline(cfg)]).fit(c, m)
    assert torch.equal(stack.layers[0].dictionary, ref.dictionary)
    assert torch.allclose(stack(c, m), ref(c, m), rtol=1e-5, atol=1e-5)
    assert stack.n_output_features == ref.n_output_features
    assert stack.layers[0].standardizer.patch_norm == patch_norm


def test_two_layers_shapes_masks_and_greedy_order(crops):
    c, m, _ = crops
    stack = StackedDLSR(two_layers())
    assert stack.sides == [19, 7]  # 24 - 6 + 1; pooled (19 - 3) // 2 + 1 = 9; 9 - 3 + 1
    stack.fit(c, m, n_layers=1)
    assert stack.layers[0].is_fitted and not stack.layers[1].is_fitted
    d1 = stack.layers[0].dictionary.clone()
    stack.fit(c, m, keep_fitted=True)  # grows the fitted first layer: it is kept, not relearned
    assert torch.equal(stack.layers[0].dictionary, d1)
    # a refit on other crops learns every layer anew (it kept the old data's layers)
    other = StackedDLSR(two_layers())
    other.load_state_dict(stack.state_dict())
    other.fit(c[: c.shape[0] // 2], m[: c.shape[0] // 2])
    assert not torch.equal(other.layers[0].dictionary, d1)
    assert not torch.equal(other.layers[1].dictionary, stack.layers[1].dictionary)
    with pytest.raises(ConfigError, match="keep_fitted"):
        other.fit(c, m, keep_fitted=1)
    assert stack.layers[1].dictionary.shape == (12, 32 * 9)
    assert torch.allclose(stack.layers[1].dictionary.norm(dim=1), torch.ones(12), atol=1e-5)
    per_layer = stack.layer_codes(c, m)
    assert per_layer[0][0].shape == (c.shape[0], 16, 19, 19) and per_layer[1][0].shape == (c.shape[0], 12, 7, 7)
    f = stack(c, m)
    assert f.shape == (c.shape[0], 8 * 16 + 8 * 12) and torch.isfinite(f).all()
    # invalid positions (patches in the padding of a w != h crop) code to zero
    codes, valid = per_layer[0]
    assert (~valid).any() and codes.permute(0, 2, 3, 1)[~valid].abs().max() == 0
    # features of the top layer only
    top = StackedDLSR(two_layers(), feature_layers=[-1])
    top.load_state_dict(stack.state_dict())
    assert torch.allclose(top(c, m), f[:, 8 * 16 :])


def test_second_layer_learns_on_pooled_codes(crops):
    """Layer 2's standardizer saw the pooled, polarity-split layer-1 maps (not the crops)."""
    c, m, _ = crops
    stack = StackedDLSR(two_layers()).fit(c, m)
    maps, valid = stack.layers[0](c, m)
    assert maps.shape[1] == 32 and (maps >= 0).all()
    ref = DictionaryLayer(stack.layers[1].config).fit(maps, valid)
    assert torch.equal(ref.dictionary, stack.layers[1].dictionary)


def test_recognizer_learns_and_round_trips(crops):
    c, m, y = crops
    rec = StackedRecognizer(StackedDLSR(two_layers()), C=0.1).fit(c, m, y)
    acc = (rec.predict(c, m) == y).double().mean().item()
    assert acc > 0.8  # training accuracy of a linear SVM on 224 features
    again = StackedRecognizer(StackedDLSR(two_layers()), C=0.1)
    again.load_state_dict(rec.state_dict())
    assert torch.equal(again.decision_function(c, m), rec.decision_function(c, m))


def test_bad_stacks(crops):
    c, m, _ = crops
    with pytest.raises(ConfigError, match="layer 1 takes 8 channels but layer 0 outputs 32"):
        StackedDLSR([LayerConfig.from_pipeline(BASE), LayerConfig(n_channels=8, patch_size=3, n_components=4)])
    with pytest.raises(ConfigError, match="at least one layer"):
        StackedDLSR([])
    with pytest.raises(ConfigError, match="smaller than"):
        StackedDLSR([LayerConfig.from_pipeline(BASE, pool_size=19), LayerConfig(n_channels=32, patch_size=3, n_components=4)])
    with pytest.raises(ConfigError, match="feature_layers"):
        StackedDLSR(two_layers(), feature_layers=[5])
    with pytest.raises(ConfigError, match="pool_size"):
        LayerConfig(pool_size=0)
    with pytest.raises(ConfigError, match="unknown learner"):
        LayerConfig(learner="pca")
    with pytest.raises(NotFittedError):
        StackedDLSR(two_layers())(c, m)
    stack = StackedDLSR(two_layers()).fit(c, m)
    with pytest.raises(ShapeError):
        stack(c[:, :3], m)
    with pytest.raises(ShapeError, match="square"):
        stack.layers[1].encode(torch.zeros(2, 32, 9, 8))


def test_a_stacked_layer_exports_as_a_conv_and_safetensors(crops, tmp_path):
    """Layer 2 of a stack (on pooled code maps) folds into a Conv2d like the first layer does."""
    import torch.nn.functional as F

    from dlsr_torch.export import load_safetensors, save_safetensors, to_conv2d

    c, m, _ = crops
    stack = StackedDLSR(two_layers()).fit(c, m)
    maps, valid = stack.layers[0](c, m)
    layer = stack.layers[1]
    full = valid.all(dim=(1, 2))
    x = maps[full][:4].double()
    codes, _ = layer.encode(x)
    conv = to_conv2d(layer, torch.float64)
    assert conv.weight.shape == (12, 32, 3, 3)
    assert torch.allclose(F.softshrink(conv(x), layer.coder.tau), codes, atol=1e-8)
    loaded = load_safetensors(save_safetensors(layer, tmp_path / "layer2.safetensors"))
    assert loaded.metadata["n_channels"] == 32 and loaded.metadata["patch_size"] == 3


def test_upper_layers_are_named_by_the_codes_they_read(crops):
    """A second layer over 4 atoms reads 8 channels, the polarity-split codes; its exports named
    them R, G, B, gray, depth, normals, and channels='rgb' picked code channels 0-2."""
    from dlsr_torch.export import torchvision_model
    from dlsr_torch.export._layer import channel_names

    import dataclasses

    c, m, _ = crops
    first, second = two_layers(k1=4, k2=6)
    stack = StackedDLSR([dataclasses.replace(first, n_components=4), second]).fit(c, m)
    assert channel_names(stack.layers[0]) == ["R", "G", "B", "K", "D", "Nx", "Ny", "Nz"]
    assert channel_names(stack.layers[1]) == ["code0+", "code1+", "code2+", "code3+", "code0-", "code1-", "code2-", "code3-"]
    with pytest.raises(ConfigError, match="R, G, B"):
        torchvision_model(stack.layers[1], "resnet18", channels="rgb")

