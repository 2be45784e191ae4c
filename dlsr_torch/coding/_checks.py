"""Boundary checks shared by the coders of :mod:`dlsr_torch.coding`.

Each public coder calls these once; the kernels behind them do not re-check.
"""

from __future__ import annotations

import math

import torch

from dlsr_torch.errors import ConfigError, DTypeError, ShapeError, check_finite, check_float, check_same_device, check_shape

__all__ = ["check_codes_input", "check_n_nonzero_coefs", "check_gram_input", "check_maps_input"]


def check_codes_input(x: torch.Tensor, dictionary: torch.Tensor, mask: torch.Tensor | None = None) -> torch.dtype:
    """Check the patches, dictionary (and mask) a coder receives; return their common dtype.

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms as rows, same dtype and device as ``x``.
        mask: optional ``(N, P)`` bool, ``True`` where an entry of ``x`` is observed.

    Raises:
        TypeError: an argument is not a tensor.
        ShapeError: wrong number of dimensions, or ``P`` differs between ``x`` and ``dictionary``.
        DTypeError: not float32/float64, or the two dtypes differ, or ``mask`` is not bool.
        DeviceError: the tensors are on different devices.
        ValueError: NaN or inf in ``dictionary`` or in ``x`` (where ``mask`` is ``True``).
    """
    check_shape(x, "x", ("N", "P"))
    check_shape(dictionary, "dictionary", ("K", "P"))
    if x.shape[1] != dictionary.shape[1]:
        raise ShapeError(
            f"x is (N, P) = {tuple(x.shape)} but dictionary is (K, P) = {tuple(dictionary.shape)}: "
            f"P differs ({x.shape[1]} vs {dictionary.shape[1]}); atoms are the ROWS of dictionary "
            "(pass dictionary.T if yours has atoms as columns)"
        )
    dtype = check_float(("x", x), ("dictionary", dictionary))
    named = [("x", x), ("dictionary", dictionary)]
    if mask is not None:
        check_shape(mask, "mask", ("N", "P"))
        if tuple(mask.shape) != tuple(x.shape):
            raise ShapeError(f"mask must have the shape of x {tuple(x.shape)}, got {tuple(mask.shape)}")
        if mask.dtype != torch.bool:
            raise DTypeError(f"mask must be a bool tensor (True = observed), got {mask.dtype}; use mask.bool()")
        named.append(("mask", mask))
    check_same_device(*named)
    _check_finite("dictionary", dictionary)
    _check_finite("x", x if mask is None else torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device)))
    return dtype


def _check_finite(name: str, t: torch.Tensor) -> None:
    # One reduction: NaN and inf propagate into the largest magnitude; only when it is not
    # finite are the bad entries counted. Finite entries so large that a squared norm of a row
    # overflows (about 1e17 in float32 for P = 288, 1e152 in float64) are refused as well: every
    # coder forms x·d and ‖x‖², which would turn them into inf and NaN codes.
    if t.numel() == 0:
        return
    top = float(t.abs().amax())
    if not math.isfinite(top):
        check_finite(t, name, "missing values must come as a mask (use masked_omp with mask=False there), never as NaN")
    limit = math.sqrt(torch.finfo(t.dtype).max / (16.0 * max(t.shape[-1], 1)))
    if top > limit:
        raise ValueError(
            f"{name} has entries as large as {top:.3g}, beyond {limit:.3g}, where its squared row norms overflow "
            f"{t.dtype}; standardize the patches first (the pipeline's patches are whitened, of order 1)"
        )


def check_gram_input(correlations: torch.Tensor, gram: torch.Tensor, norms_sq: torch.Tensor | None = None) -> torch.dtype:
    """Check Gram-form coder inputs (``x Dᵀ`` and ``D Dᵀ``); return their common dtype.

    Args:
        correlations: ``(N, K)`` correlations ``x Dᵀ``.
        gram: ``(K, K)`` Gram matrix ``D Dᵀ``.
        norms_sq: optional ``(N,)`` squared norms ``‖x‖²``.

    Raises:
        ShapeError, DTypeError, DeviceError: as :func:`check_codes_input`.
    """
    check_shape(correlations, "correlations", ("N", "K"))
    check_shape(gram, "gram", ("K", "K"))
    if gram.shape[0] != correlations.shape[1]:
        raise ShapeError(
            f"correlations is (N, K) = {tuple(correlations.shape)} but gram is {tuple(gram.shape)}: "
            "gram must be (K, K) with the K of correlations"
        )
    named = [("correlations", correlations), ("gram", gram)]
    if norms_sq is not None:
        check_shape(norms_sq, "norms_sq", (correlations.shape[0],))
        named.append(("norms_sq", norms_sq))
    dtype = check_float(*named)
    check_same_device(*named)
    return dtype


def check_maps_input(maps: torch.Tensor, gram: torch.Tensor) -> torch.dtype:
    """Check correlation maps ``(B, K, H, W)`` against a Gram ``(K, K)``; return the dtype.

    Raises:
        ShapeError, DTypeError, DeviceError: as :func:`check_codes_input`.
    """
    check_shape(maps, "maps", ("B", "K", "H", "W"))
    check_shape(gram, "gram", ("K", "K"))
    if gram.shape[0] != maps.shape[1]:
        raise ShapeError(f"maps is (B, K, H, W) = {tuple(maps.shape)} but gram is {tuple(gram.shape)}: K differs")
    dtype = check_float(("maps", maps), ("gram", gram))
    check_same_device(("maps", maps), ("gram", gram))
    return dtype


def check_n_nonzero_coefs(n_nonzero_coefs: int, n_atoms: int, n_features: int | None = None) -> int:
    """Check the sparsity level γ of OMP: an int with ``1 <= γ <= min(K, P)``; return it.

    Args:
        n_nonzero_coefs: γ.
        n_atoms: K.
        n_features: P, or ``None`` when unknown (Gram-form coders).

    Raises:
        ConfigError: γ is not a positive int or exceeds K or P.
    """
    if isinstance(n_nonzero_coefs, bool) or not isinstance(n_nonzero_coefs, int):
        raise ConfigError(f"n_nonzero_coefs must be an int, got {type(n_nonzero_coefs).__name__}")
    if n_nonzero_coefs < 1:
        raise ConfigError(f"n_nonzero_coefs must be >= 1, got {n_nonzero_coefs}")
    if n_nonzero_coefs > n_atoms:
        raise ConfigError(f"n_nonzero_coefs = {n_nonzero_coefs} exceeds the number of atoms K = {n_atoms}; pick at most K")
    if n_features is not None and n_nonzero_coefs > n_features:
        raise ConfigError(
            f"n_nonzero_coefs = {n_nonzero_coefs} exceeds the patch length P = {n_features}: more than P atoms "
            "are always linearly dependent; pick at most P"
        )
    return n_nonzero_coefs
