r"""Dictionary atoms as pictures, one grid of tiles per modality (Fig. 6 of Trottier, Giguère,
Chaib-draa, WACV 2017).

An atom is a row of the dictionary ``(K, P)``, ``P = C p p`` in conv order (channel-major: the
row reshapes to ``(C, p, p)``, channels in :data:`dlsr_torch.channels.CHANNEL_NAMES` order R, G,
B, K (gray), D (depth), Nx, Ny, Nz). Per modality each atom becomes one ``p x p`` tile:

* ``gray``, ``depth``: a gray tile of channel K, resp. D;
* ``rgb``: a colour tile of (R, G, B);
* ``normals``: a colour tile of (Nx, Ny, Nz) read as (red, green, blue).

Each tile is contrast-normalized on its own (all its channels share one scale, so colours keep
their balance), as in the paper's figure: the atoms are unit-norm directions, only their pattern
matters. The atoms are shown where they are learned, in the ZCA-whitened space; for the
standardized-patch pattern behind each atom see :func:`atoms_before_whitening`.

Symbols: K atoms, P = C p p, C channels, p patch side.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from dlsr_torch.errors import ConfigError, NotFittedError, ShapeError
from dlsr_torch.viz.tiles import contrast_normalize, grid_columns, tile_grid

__all__ = ["MODALITIES", "atom_tiles", "atom_mosaics", "crop_mosaics", "atoms_before_whitening", "plot_atoms"]

#: modality -> the channels (names of :data:`dlsr_torch.channels.CHANNEL_NAMES`) of its tiles
MODALITIES: dict[str, tuple[str, ...]] = {
    "gray": ("K",),
    "rgb": ("R", "G", "B"),
    "depth": ("D",),
    "normals": ("Nx", "Ny", "Nz"),
}
_TITLES = {"gray": "gray", "rgb": "RGB", "depth": "depth", "normals": "normals (Nx, Ny, Nz)"}


def _atoms_array(dictionary: torch.Tensor | np.ndarray, n_channels: int, patch_size: int) -> np.ndarray:
    d = dictionary.detach().cpu().double().numpy() if isinstance(dictionary, torch.Tensor) else np.asarray(dictionary, dtype=np.float64)
    p = n_channels * patch_size * patch_size
    if d.ndim != 2 or d.shape[1] != p or d.shape[0] == 0:
        raise ShapeError(
            f"dictionary must be (K, P) with K >= 1 and P = n_channels * patch_size^2 = {n_channels} * {patch_size}^2 = {p}, "
            f"got shape {tuple(d.shape)}; pass the n_channels and patch_size it was learned with"
        )
    return d.reshape(d.shape[0], n_channels, patch_size, patch_size)


def _modality_channels(modality: str, n_channels: int, channel_names: Sequence[str] | None, whose: str) -> list[int]:
    """The channel indices of ``modality`` among ``channel_names`` (default
    :data:`dlsr_torch.channels.CHANNEL_NAMES`); ConfigErrors for an unknown modality, a name
    count other than ``n_channels``, or missing channels (``whose`` names the owner in them)."""
    from dlsr_torch.channels import CHANNEL_NAMES

    if modality not in MODALITIES:
        raise ConfigError(f"modality must be one of {', '.join(MODALITIES)}, got {modality!r}")
    names = tuple(CHANNEL_NAMES if channel_names is None else channel_names)
    if len(names) != n_channels:
        raise ConfigError(f"channel_names has {len(names)} names but n_channels is {n_channels}")
    missing = [ch for ch in MODALITIES[modality] if ch not in names]
    if missing:
        raise ConfigError(f"modality {modality!r} needs channels {MODALITIES[modality]}, {whose} channels {names} lack {missing}")
    return [names.index(ch) for ch in MODALITIES[modality]]


def atom_tiles(
    dictionary: torch.Tensor | np.ndarray,
    modality: str,
    *,
    n_channels: int = 8,
    patch_size: int = 6,
    channel_names: Sequence[str] | None = None,
    mode: str = "minmax",
) -> np.ndarray:
    """One contrast-normalized tile per atom for one modality.

    Args:
        dictionary: ``(K, P)`` atoms, ``P = n_channels * patch_size**2`` in conv order.
        modality: ``"gray"``, ``"rgb"``, ``"depth"`` or ``"normals"`` (:data:`MODALITIES`).
        n_channels, patch_size: C and p of the dictionary.
        channel_names: the name of each of the C channels (default
            :data:`dlsr_torch.channels.CHANNEL_NAMES`).
        mode: contrast normalization, see :func:`dlsr_torch.viz.tiles.contrast_normalize`.

    Returns:
        ``(K, p, p)`` for gray and depth, ``(K, p, p, 3)`` for RGB and normals; float64 in [0, 1].
    """
    index = _modality_channels(modality, n_channels, channel_names, "the dictionary's")
    atoms = _atoms_array(dictionary, n_channels, patch_size)
    picked = atoms[:, index]  # (K, c, p, p)
    tiles = picked[:, 0] if picked.shape[1] == 1 else picked.transpose(0, 2, 3, 1)
    return contrast_normalize(tiles, mode=mode)


def atom_mosaics(
    dictionary: torch.Tensor | np.ndarray,
    modalities: Sequence[str] = tuple(MODALITIES),
    *,
    n_cols: int | None = None,
    scale: int = 1,
    pad: int = 1,
    **tile_kwargs,
) -> dict[str, np.ndarray]:
    """``{modality: mosaic}``: the tiles of :func:`atom_tiles` laid out by
    :func:`dlsr_torch.viz.tiles.tile_grid` (white padding, the same grid for every modality).

    Args:
        dictionary: ``(K, P)``.
        modalities: which modalities, in order.
        n_cols: tiles per row (default: 20 for K = 300, a square-ish grid otherwise).
        scale, pad: see :func:`tile_grid`.
        **tile_kwargs: ``n_channels``, ``patch_size``, ``channel_names``, ``mode`` of
            :func:`atom_tiles`.
    """
    out = {}
    for m in modalities:
        tiles = atom_tiles(dictionary, m, **tile_kwargs)
        cols = n_cols if n_cols is not None else grid_columns(tiles.shape[0], aspect=4 / 3)
        out[m] = tile_grid(tiles, cols, pad=pad, scale=scale)
    return out


def crop_mosaics(
    crops: torch.Tensor | np.ndarray,
    crop_mask: torch.Tensor | np.ndarray,
    modalities: Sequence[str] = ("rgb", "depth"),
    *,
    n_channels: int = 8,
    channel_names: Sequence[str] | None = None,
    n_cols: int | None = None,
    scale: int = 1,
    pad: int = 1,
) -> dict[str, np.ndarray]:
    """``{modality: mosaic}`` of rectangle crops, as :func:`atom_mosaics` lays out atoms, with
    the crops' mask: each tile is stretched (min-max) over its valid pixels only, and the
    invalid ones (the padding, missing depth) are painted
    :data:`dlsr_torch.viz.draw.MISSING_DEPTH_COLOUR`, so a crop's depths are not squeezed
    against the zeros the model never reads.

    Args:
        crops: ``(N, C, S, S)`` (:func:`dlsr_torch.crops.crop_rectangles`,
            :func:`dlsr_torch.pipeline.labelled_crops`).
        crop_mask: ``(N, S, S)`` bool, True where valid.
        modalities, n_channels, channel_names: as :func:`atom_tiles`.
        n_cols, scale, pad: see :func:`tile_grid` (default columns: a square-ish grid).

    Returns:
        ``{modality: (H, W, 3) float64 in [0, 1]}``.
    """
    from dlsr_torch.viz.draw import MISSING_DEPTH_COLOUR

    c = crops.detach().cpu().double().numpy() if isinstance(crops, torch.Tensor) else np.asarray(crops, dtype=np.float64)
    m = crop_mask.detach().cpu().numpy() if isinstance(crop_mask, torch.Tensor) else np.asarray(crop_mask)
    if c.ndim != 4 or c.shape[1] != n_channels or c.shape[2] != c.shape[3] or c.shape[0] == 0:
        raise ShapeError(f"crops must be (N, {n_channels}, S, S) with N >= 1, got shape {c.shape}")
    if m.dtype != np.bool_ or m.shape != (c.shape[0], c.shape[2], c.shape[3]):
        raise ShapeError(f"crop_mask must be bool {(c.shape[0], c.shape[2], c.shape[3])}, got {m.dtype} {m.shape}")
    out = {}
    for mod in modalities:
        picked = c[:, _modality_channels(mod, n_channels, channel_names, "the crops'")].transpose(0, 2, 3, 1)  # (N, S, S, c)
        tiles = contrast_normalize(picked, valid=m)
        tiles = np.repeat(tiles, 3, axis=3) if tiles.shape[3] == 1 else tiles
        tiles[~m] = np.asarray(MISSING_DEPTH_COLOUR, dtype=np.float64) / 255.0
        cols = n_cols if n_cols is not None else grid_columns(tiles.shape[0], aspect=4 / 3)
        out[mod] = tile_grid(tiles, cols, pad=pad, scale=scale)
    return out


def atoms_before_whitening(features) -> torch.Tensor:
    """The atoms of a fitted :class:`dlsr_torch.pipeline.DLSRFeatures` taken back through the
    ZCA: ``d W^{-1}`` per atom ``d`` (``W^{-1}`` = ``whitening.dewhitening_``, symmetric), the
    standardized-patch pattern whose whitened image is the atom; rows re-normalized to unit norm.

    Returns:
        ``(K, P)`` float64.
    """
    if not getattr(features, "is_fitted", False):
        raise NotFittedError("features is not fitted; fit the DLSRFeatures (or GraspRecognizer.fit) first")
    dewhiten = features.whitening.dewhitening_
    if dewhiten.numel() == 0:
        raise NotFittedError("the ZCA whitening of features is not fitted")
    d = features.dictionary.double() @ dewhiten.double()
    return d / d.norm(dim=1, keepdim=True).clamp_min(torch.finfo(torch.float64).tiny)


def plot_atoms(
    dictionary: torch.Tensor | np.ndarray,
    modalities: Sequence[str] = tuple(MODALITIES),
    *,
    n_cols: int | None = None,
    title: str | None = None,
    panel_width: float = 4.0,
    **tile_kwargs,
):
    """A matplotlib figure with one panel per modality, each a grid of the K atom tiles.

    Args:
        dictionary: ``(K, P)`` atoms.
        modalities: which panels, left to right.
        n_cols: tiles per row of each grid.
        title: figure title.
        panel_width: inches per panel.
        **tile_kwargs: see :func:`atom_tiles`.

    Returns:
        ``matplotlib.figure.Figure`` (needs the ``plot`` extra).
    """
    from dlsr_torch.viz._mpl import new_figure

    mosaics = atom_mosaics(dictionary, modalities, n_cols=n_cols, **tile_kwargs)
    h, w = next(iter(mosaics.values())).shape[:2]
    fig = new_figure(panel_width * len(mosaics), panel_width * h / w + (0.6 if title else 0.35))
    axes = fig.subplots(1, len(mosaics), squeeze=False)[0]
    for ax, (m, mosaic) in zip(axes, mosaics.items()):
        ax.imshow(mosaic, cmap="gray" if mosaic.ndim == 2 else None, vmin=0.0, vmax=1.0, interpolation="nearest")
        ax.set_title(_TITLES[m])
        ax.set_axis_off()
    if title:
        fig.suptitle(title)
    return fig
