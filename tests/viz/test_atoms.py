"""Dictionary atoms as tiles per modality (Fig. 6)."""

from __future__ import annotations

import io
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dlsr_torch.channels import CHANNEL_NAMES
from dlsr_torch.errors import ConfigError, NotFittedError, ShapeError
from dlsr_torch.patches import ZCAWhitening
from dlsr_torch.viz import MODALITIES, atom_mosaics, atom_tiles, atoms_before_whitening, contrast_normalize, plot_atoms


def _dictionary(k=5, c=8, p=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(k, c * p * p, generator=g, dtype=torch.float64)
    return d / d.norm(dim=1, keepdim=True)


def _stretch(a):
    a = np.asarray(a, dtype=np.float64)
    return (a - a.min()) / (a.max() - a.min())


@pytest.mark.parametrize("modality", ["gray", "depth"])
def test_single_channel_tiles_are_the_channel_stretched(modality):
    d = _dictionary()
    tiles = atom_tiles(d, modality)
    assert tiles.shape == (5, 6, 6)
    c = CHANNEL_NAMES.index(MODALITIES[modality][0])
    atoms = d.reshape(5, 8, 6, 6).numpy()  # conv order: channel-major
    for k in range(5):
        np.testing.assert_allclose(tiles[k], _stretch(atoms[k, c]), atol=1e-12)


@pytest.mark.parametrize("modality, channels", [("rgb", (0, 1, 2)), ("normals", (5, 6, 7))])
def test_colour_tiles_share_one_scale(modality, channels):
    d = _dictionary()
    tiles = atom_tiles(d, modality)
    assert tiles.shape == (5, 6, 6, 3)
    atoms = d.reshape(5, 8, 6, 6).numpy()
    for k in range(5):
        want = _stretch(atoms[k, list(channels)]).transpose(1, 2, 0)  # one min and max over the 3 channels
        np.testing.assert_allclose(tiles[k], want, atol=1e-12)


def test_channel_major_layout_is_read_as_a_conv_weight():
    # atom 0 is 1 at pixel (row 2, col 4) of channel D only: its depth tile lights that pixel
    d = torch.zeros(2, 288)
    d[0] = torch.zeros(8, 6, 6).index_put_((torch.tensor(4), torch.tensor(2), torch.tensor(4)), torch.tensor(1.0)).reshape(-1)
    d[1] = torch.arange(288, dtype=torch.float32)
    depth = atom_tiles(d, "depth")
    assert depth[0, 2, 4] == 1.0 and depth[0].sum() == 1.0
    gray = atom_tiles(d, "gray")
    np.testing.assert_array_equal(gray[0], 0.5)  # channel K of atom 0 is constant
    np.testing.assert_allclose(gray[1], np.arange(36).reshape(6, 6) / 35)  # row-major inside a channel


def test_custom_channels_and_patch_size():
    d = torch.randn(3, 4 * 3 * 3)
    tiles = atom_tiles(d, "depth", n_channels=4, patch_size=3, channel_names=("K", "D", "R", "G"))
    np.testing.assert_allclose(tiles[1], _stretch(d[1].reshape(4, 3, 3)[1].numpy()), atol=1e-6)
    with pytest.raises(ConfigError, match=r"lack \['B'\]"):
        atom_tiles(d, "rgb", n_channels=4, patch_size=3, channel_names=("K", "D", "R", "G"))


def test_atom_tile_errors():
    with pytest.raises(ShapeError, match="P = n_channels"):
        atom_tiles(torch.randn(4, 100), "gray")
    with pytest.raises(ConfigError, match="modality"):
        atom_tiles(_dictionary(), "infrared")
    with pytest.raises(ConfigError, match="channel_names has 2 names"):
        atom_tiles(_dictionary(), "gray", channel_names=("K", "D"))


def test_mosaics_of_300_atoms_are_20_by_15():
    mos = atom_mosaics(_dictionary(300), scale=2)
    assert list(mos) == ["gray", "rgb", "depth", "normals"]
    assert mos["gray"].shape == (2 * (15 * 7 + 1), 2 * (20 * 7 + 1))
    assert mos["rgb"].shape == mos["gray"].shape + (3,)
    assert all(0.0 <= m.min() and m.max() <= 1.0 for m in mos.values())


def test_atoms_before_whitening_whiten_back_to_the_atoms():
    g = torch.Generator().manual_seed(0)
    mix = torch.randn(12, 12, generator=g, dtype=torch.float64)
    zca = ZCAWhitening(eps=0.1).fit(torch.randn(2000, 12, generator=g, dtype=torch.float64) @ mix)
    d = torch.randn(4, 12, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    features = SimpleNamespace(is_fitted=True, whitening=zca, dictionary=d)
    raw = atoms_before_whitening(features)
    np.testing.assert_allclose(raw.norm(dim=1), 1.0, atol=1e-12)
    back = raw @ zca.whitening_
    np.testing.assert_allclose(back / back.norm(dim=1, keepdim=True), d, atol=1e-10)
    with pytest.raises(NotFittedError, match="not fitted"):
        atoms_before_whitening(SimpleNamespace(is_fitted=False))


def test_plot_atoms_one_panel_per_modality():
    pytest.importorskip("matplotlib")
    fig = plot_atoms(_dictionary(16), title="NKM, d = 16")
    axes = fig.get_axes()
    assert [a.get_title() for a in axes] == ["gray", "RGB", "depth", "normals (Nx, Ny, Nz)"]
    shown = axes[1].get_images()[0].get_array()
    np.testing.assert_allclose(shown, atom_mosaics(_dictionary(16), ["rgb"])["rgb"])
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    assert buf.getvalue()[:4] == b"\x89PNG"


def test_plotting_without_matplotlib_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    with pytest.raises(ImportError, match=r"plot extra"):
        plot_atoms(_dictionary(4))
    assert atom_mosaics(_dictionary(4))["gray"].ndim == 2  # the numpy pictures need no matplotlib


def test_crop_mosaics_stretch_over_valid_pixels_and_paint_the_masked_ones():
    from dlsr_torch.viz import crop_mosaics
    from dlsr_torch.viz.draw import MISSING_DEPTH_COLOUR

    crops = torch.zeros(2, 8, 4, 4)
    crops[:, 4] = torch.linspace(0.97, 1.0, 16).reshape(4, 4)  # depth: a narrow range of metres
    mask = torch.ones(2, 4, 4, dtype=torch.bool)
    mask[0, 0, :] = False  # padding / missing depth, stored as 0 in the crop
    crops[0, 4, 0, :] = 0.0
    mosaic = crop_mosaics(crops, mask, ["depth"], n_cols=2, pad=0)["depth"]
    assert mosaic.shape == (4, 8, 3)
    first = mosaic[:, :4]
    np.testing.assert_allclose(first[0], np.tile(np.asarray(MISSING_DEPTH_COLOUR) / 255.0, (4, 1)))
    valid_gray = first[1:, :, 0]
    assert valid_gray.min() == 0.0 and valid_gray.max() == 1.0  # the valid depths span the whole scale
    np.testing.assert_allclose(mosaic[:, 4:, 0], np.linspace(0.0, 1.0, 16).reshape(4, 4), atol=1e-5)  # fully valid crop
    # without the mask the zeros would take the bottom of the scale and the depths a sliver
    squeezed = contrast_normalize(crops[:1, 4].numpy())
    assert squeezed[0, 1:].min() > 0.95
    with pytest.raises(ShapeError, match="crop_mask must be bool"):
        crop_mosaics(crops, mask[:1], ["depth"])
    with pytest.raises(ConfigError, match="modality must be one of"):
        crop_mosaics(crops, mask, ["heat"])


def test_contrast_normalize_valid_entries_set_the_scale():
    x = np.array([[0.0, 5.0, 6.0, 7.0]])
    out = contrast_normalize(x, valid=np.array([[False, True, True, True]]))
    np.testing.assert_allclose(out, [[0.5, 0.0, 0.5, 1.0]])
    np.testing.assert_allclose(contrast_normalize(x, valid=np.zeros((1, 4), bool)), [[0.5] * 4])  # nothing valid
    sym = contrast_normalize(np.array([[-9.0, 1.0, -2.0]]), mode="symmetric", valid=np.array([[False, True, True]]))
    np.testing.assert_allclose(sym, [[0.5, 0.75, 0.0]])
    with pytest.raises(ShapeError, match="valid must be a bool array"):
        contrast_normalize(x, valid=np.ones((1, 3), bool))
