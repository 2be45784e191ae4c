"""Tiles and mosaics: small images laid out in a grid, and pictures set side by side with titles.

Everything here works on numpy arrays (float in [0, 1] for tiles, uint8 RGB for pictures) and
needs neither matplotlib nor a display, so the same mosaics go into PNG files and notebooks.

Symbols: N tiles, h, w tile size, H, W picture size.
"""

from __future__ import annotations

import math
import numbers
from typing import Sequence

import cv2
import numpy as np

from dlsr_torch.errors import ConfigError, ShapeError

__all__ = ["contrast_normalize", "tile_grid", "grid_columns", "titled", "side_by_side"]


def contrast_normalize(x: np.ndarray, *, mode: str = "minmax", valid: np.ndarray | None = None) -> np.ndarray:
    """Stretch every tile of ``x`` ``(N, ...)`` to [0, 1] on its own.

    Args:
        x: ``(N, ...)`` float array, one tile per leading index (all its trailing entries, colour
            included, share one scale, so a colour tile keeps its hue).
        mode: ``"minmax"`` maps each tile's minimum to 0 and maximum to 1; ``"symmetric"`` maps 0
            to 0.5 and the largest absolute value to 0 or 1 (the sign of an atom stays readable).
        valid: optional bool array of ``x``'s leading shape (e.g. ``(N, H, W)`` for colour
            tiles ``(N, H, W, 3)``): only these entries set a tile's scale (a crop's padding and
            missing depth do not squeeze its depths into a sliver); the others come out 0.5.

    Returns:
        ``(N, ...)`` float64 in [0, 1]. A constant tile, or one with no valid entry, becomes 0.5
        (nothing to stretch).
    """
    if mode not in ("minmax", "symmetric"):
        raise ConfigError(f"mode must be 'minmax' or 'symmetric', got {mode!r}")
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2:
        raise ShapeError(f"x must be (N, ...) with one tile per row, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"x has {int((~np.isfinite(x)).sum())} non-finite entries; a tile must be finite to be shown")
    if valid is None:
        keep = np.ones(x.shape, dtype=bool)
    else:
        valid = np.asarray(valid)
        if valid.dtype != np.bool_ or valid.shape != x.shape[: valid.ndim] or valid.ndim < 1:
            raise ShapeError(f"valid must be a bool array of x's leading shape {x.shape[:valid.ndim]}, got {valid.dtype} {valid.shape}")
        keep = np.broadcast_to(valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim)), x.shape)
    flat, keep = x.reshape(x.shape[0], -1), keep.reshape(x.shape[0], -1)
    any_valid = keep.any(axis=1, keepdims=True)
    if mode == "minmax":
        lo = np.where(keep, flat, np.inf).min(axis=1, keepdims=True)
        hi = np.where(keep, flat, -np.inf).max(axis=1, keepdims=True)
        lo, span = np.where(any_valid, lo, 0.0), np.where(any_valid, hi - lo, 0.0)
        out = np.where(span > 0, (flat - lo) / np.where(span > 0, span, 1.0), 0.5)
    else:
        peak = np.where(keep, np.abs(flat), 0.0).max(axis=1, keepdims=True)
        out = np.where(peak > 0, 0.5 + 0.5 * flat / np.where(peak > 0, peak, 1.0), 0.5)
    return np.where(keep, out, 0.5).reshape(x.shape)


def grid_columns(n: int, aspect: float = 1.0) -> int:
    """Columns of a grid of ``n`` square tiles that is about ``aspect`` times wider than high."""
    if n < 1:
        raise ConfigError(f"n must be >= 1, got {n}")
    return max(1, min(n, math.ceil(math.sqrt(n * aspect))))


def _check_columns(n_cols) -> int:
    """``n_cols`` as an int, or a ConfigError unless it is a positive integer (NumPy's included)."""
    if isinstance(n_cols, (bool, np.bool_)) or not isinstance(n_cols, numbers.Integral) or n_cols < 1:
        raise ConfigError(f"n_cols must be a positive integer, got {n_cols!r}")
    return int(n_cols)


def tile_grid(
    tiles: np.ndarray,
    n_cols: int | None = None,
    *,
    pad: int = 1,
    pad_value: float = 1.0,
    scale: int = 1,
) -> np.ndarray:
    """Lay ``tiles`` out row by row in a grid.

    Args:
        tiles: ``(N, h, w)`` gray or ``(N, h, w, 3)`` colour tiles, float in [0, 1].
        n_cols: tiles per row (default: a square-ish grid, :func:`grid_columns`).
        pad: pixels between tiles and around the grid (before scaling).
        pad_value: the value of the padding and of the empty cells of the last row.
        scale: every pixel becomes ``scale x scale`` pixels (nearest neighbour: a 6x6 atom stays
            6x6 visible squares).

    Returns:
        ``(rows (h + pad) + pad, n_cols (w + pad) + pad)`` times ``scale``, with the colour axis
        of ``tiles`` if it has one.
    """
    tiles = np.asarray(tiles, dtype=np.float64)
    if tiles.ndim not in (3, 4) or (tiles.ndim == 4 and tiles.shape[-1] != 3) or tiles.shape[0] == 0:
        raise ShapeError(f"tiles must be (N, h, w) or (N, h, w, 3) with N >= 1, got shape {tiles.shape}")
    for name, v, lo in (("pad", pad, 0), ("scale", scale, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(f"{name} must be an integer >= {lo}, got {v!r}")
    n, h, w = tiles.shape[:3]
    n_cols = grid_columns(n) if n_cols is None else n_cols
    n_cols = _check_columns(n_cols)
    n_rows = math.ceil(n / n_cols)
    colour = tiles.shape[3:]
    out = np.full((n_rows * (h + pad) + pad, n_cols * (w + pad) + pad, *colour), pad_value, dtype=np.float64)
    for i in range(n):
        r, c = divmod(i, n_cols)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        out[y : y + h, x : x + w] = tiles[i]
    if scale > 1:
        out = out.repeat(scale, axis=0).repeat(scale, axis=1)
    return out


def _as_uint8_rgb(picture: np.ndarray) -> np.ndarray:
    from dlsr_torch.viz.draw import to_uint8

    p = np.asarray(picture)
    if p.ndim == 2:
        p = np.repeat(p[..., None], 3, axis=2)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ShapeError(f"a picture must be (H, W) or (H, W, 3), got shape {p.shape}")
    return to_uint8(p)


def titled(picture: np.ndarray, title: str, *, band: int = 22, font_scale: float = 0.5) -> np.ndarray:
    """``picture`` (uint8 RGB, or float in [0, 1]) with ``title`` written in a white band above it.

    Returns:
        ``(H + band, W, 3)`` uint8.
    """
    p = _as_uint8_rgb(picture)
    head = np.full((band, p.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(head, title, (4, band - 7), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, p], axis=0)


def side_by_side(
    pictures: Sequence[np.ndarray],
    titles: Sequence[str] | None = None,
    *,
    n_cols: int | None = None,
    gap: int = 6,
) -> np.ndarray:
    """Pictures in a grid (row by row), each with its title, on white.

    Args:
        pictures: ``(H_i, W_i, 3)`` uint8 RGB (or ``(H_i, W_i)`` / float in [0, 1]); sizes may
            differ: a row is as high as its highest picture, a column as wide as its widest, and
            each picture sits top-left in its cell.
        titles: one per picture, or None for no titles.
        n_cols: pictures per row (default: all in one row).
        gap: white pixels between cells.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    if len(pictures) == 0:
        raise ShapeError("pictures is empty: give at least one picture")
    if titles is not None and len(titles) != len(pictures):
        raise ShapeError(f"titles has {len(titles)} entries but there are {len(pictures)} pictures")
    cells = [titled(p, t) if titles is not None else _as_uint8_rgb(p) for p, t in zip(pictures, titles or [None] * len(pictures))]
    n_cols = len(cells) if n_cols is None else n_cols
    n_cols = _check_columns(n_cols)
    n_rows = math.ceil(len(cells) / n_cols)
    heights = [max(c.shape[0] for c in cells[r * n_cols : (r + 1) * n_cols]) for r in range(n_rows)]
    widths = [max(c.shape[1] for c in cells[k::n_cols]) for k in range(min(n_cols, len(cells)))]
    ys = np.cumsum([0] + [h + gap for h in heights])
    xs = np.cumsum([0] + [w + gap for w in widths])
    out = np.full((int(ys[-1]) - gap, int(xs[-1]) - gap, 3), 255, dtype=np.uint8)
    for i, c in enumerate(cells):
        r, k = divmod(i, n_cols)
        out[ys[r] : ys[r] + c.shape[0], xs[k] : xs[k] + c.shape[1]] = c
    return out
