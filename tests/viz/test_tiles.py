"""Tiles, mosaics and titled pictures (numpy only)."""

from __future__ import annotations

import numpy as np
import pytest

from dlsr_torch.errors import ConfigError, ShapeError
from dlsr_torch.viz import contrast_normalize, encode_png, grid_columns, side_by_side, tile_grid, titled


def test_contrast_normalize_minmax_per_tile():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 6, 6, 3)) * np.array([1, 10, 100, 0.1, 3])[:, None, None, None]
    y = contrast_normalize(x)
    assert y.shape == x.shape and y.dtype == np.float64
    flat = y.reshape(5, -1)
    np.testing.assert_allclose(flat.min(1), 0.0, atol=1e-12)
    np.testing.assert_allclose(flat.max(1), 1.0, atol=1e-12)
    # an affine map per tile: the order of the entries and their ratios of differences stay
    for i in range(5):
        a, b = x[i].ravel(), y[i].ravel()
        np.testing.assert_allclose((b - b.min()) * (a.max() - a.min()), a - a.min(), rtol=1e-10, atol=1e-10)


def test_contrast_normalize_symmetric_keeps_zero_at_half():
    x = np.array([[[-2.0, 0.0], [1.0, 0.5]]])
    y = contrast_normalize(x, mode="symmetric")
    np.testing.assert_allclose(y, [[[0.0, 0.5], [0.75, 0.625]]])


def test_contrast_normalize_constant_tile_and_errors():
    y = contrast_normalize(np.ones((2, 3, 3)) * np.array([0.0, 7.0])[:, None, None])
    np.testing.assert_array_equal(y, 0.5)
    with pytest.raises(ConfigError, match="mode"):
        contrast_normalize(np.ones((1, 2, 2)), mode="gamma")
    with pytest.raises(ValueError, match="non-finite"):
        contrast_normalize(np.array([[[np.nan, 1.0]]]))
    with pytest.raises(ShapeError, match="one tile per row"):
        contrast_normalize(np.ones(4))


def test_tile_grid_places_tiles_row_by_row():
    tiles = np.stack([np.full((2, 3), v) for v in (0.1, 0.2, 0.3, 0.4, 0.5)])
    g = tile_grid(tiles, n_cols=2, pad=1, pad_value=1.0)
    assert g.shape == (3 * 3 + 1, 2 * 4 + 1)
    assert g[1, 1] == 0.1 and g[1, 5] == 0.2 and g[4, 1] == 0.3 and g[7, 5] == 1.0  # last row: one tile, one empty cell
    assert (g[0] == 1.0).all() and (g[:, 0] == 1.0).all()
    np.testing.assert_array_equal(g[7:9, 1:4], 0.5)
    big = tile_grid(tiles, n_cols=2, pad=1, scale=3)
    assert big.shape == (30, 27)
    np.testing.assert_array_equal(big[::3, ::3], g)


def test_tile_grid_colour_and_default_columns():
    tiles = np.random.default_rng(1).uniform(size=(300, 6, 6, 3))
    g = tile_grid(tiles, n_cols=20, pad=0)
    assert g.shape == (15 * 6, 20 * 6, 3)
    np.testing.assert_array_equal(g[6:12, 0:6], tiles[20])
    assert grid_columns(300, aspect=4 / 3) == 20 and grid_columns(16) == 4 and grid_columns(1) == 1
    assert tile_grid(tiles[:16], pad=0).shape == (24, 24, 3)


@pytest.mark.parametrize("bad, match", [(np.ones((0, 2, 2)), "N >= 1"), (np.ones((2, 2)), r"\(N, h, w\)"), (np.ones((2, 2, 2, 4)), r"\(N, h, w, 3\)")])
def test_tile_grid_shape_errors(bad, match):
    with pytest.raises(ShapeError, match=match):
        tile_grid(bad)


def test_tile_grid_argument_errors():
    with pytest.raises(ConfigError, match="n_cols"):
        tile_grid(np.ones((2, 2, 2)), n_cols=0)
    with pytest.raises(ConfigError, match="scale"):
        tile_grid(np.ones((2, 2, 2)), scale=0)


def test_titled_and_side_by_side():
    a = np.zeros((10, 20, 3), dtype=np.uint8)
    b = np.full((30, 15), 1.0)  # gray float picture
    t = titled(a, "x", band=12)
    assert t.shape == (22, 20, 3) and t.dtype == np.uint8 and (t[12:] == 0).all()
    assert (t[:12] < 255).any()  # the title was written
    s = side_by_side([a, b], ["a", "b"], gap=4)
    assert s.shape == (30 + 22, 20 + 4 + 15, 3)  # the row as high as b, each column as wide as its picture
    assert (s[22:52, 24:39] == 255).all()  # b (1.0 -> 255) in the second cell, below its title
    assert (s[22:32, 0:20] == 0).all()
    grid = side_by_side([a, a, a], n_cols=2, gap=2)
    assert grid.shape == (2 * 10 + 2, 2 * 20 + 2, 3)
    mixed = side_by_side([a, a, b, b], n_cols=2, gap=2)  # row 0 as high as a, row 1 as high as b
    assert mixed.shape == (10 + 2 + 30, 20 + 2 + 20, 3)
    assert (mixed[0:10, 0:20] == 0).all() and (mixed[12:42, 0:15] == 255).all() and (mixed[12:42, 22:37] == 255).all()
    with pytest.raises(ShapeError, match="titles has 1 entries but there are 2"):
        side_by_side([a, a], ["one"])
    with pytest.raises(ShapeError, match="empty"):
        side_by_side([])


def test_encode_png_round_trip():
    cv2 = pytest.importorskip("cv2")
    pic = np.random.default_rng(0).integers(0, 256, size=(7, 9, 3), dtype=np.uint8)
    data = encode_png(pic)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, pic)
    with pytest.raises(ShapeError, match="uint8"):
        encode_png(pic.astype(np.float32))


def test_numpy_integer_columns_are_accepted():
    tiles = np.random.default_rng(0).random((5, 3, 3))
    np.testing.assert_array_equal(tile_grid(tiles, n_cols=np.int64(2)), tile_grid(tiles, n_cols=2))
    with pytest.raises(ConfigError, match="n_cols must be a positive integer"):
        tile_grid(tiles, n_cols=np.bool_(True))
