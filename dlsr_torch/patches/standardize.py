"""Per-channel standardization of patches, fitted by streaming sums with masked entries excluded.

Each of the C channels (R, G, B, gray, depth, three normals) gets one mean and one standard
deviation over every valid pixel of every training patch, as Trottier et al. (WACV 2017) scale
the channels before ZCA whitening. Statistics are accumulated in float64 so ``partial_fit`` streams
over any number of batches.

Optionally (``patch_norm``) each standardized patch is then normalized on its own, per channel,
over its valid entries (:func:`normalize_patches`), as Coates, Lee, Ng (AISTATS 2011) normalize
every patch before whitening: ``"center"`` removes the patch's channel means (its brightness
and absolute depth), ``"standardize"`` also divides by ``sqrt(var + eps)`` (its contrast).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from dlsr_torch.errors import (ConfigError, DTypeError, NotFittedError, ShapeError, check_config_number, check_finite, check_float,
                               check_same_device, check_shape)

__all__ = ["ChannelStandardizer", "PATCH_NORMS", "standardize", "channel_sums", "normalize_patches", "standardized_crop_patches"]

#: per-patch normalizations of :func:`normalize_patches`
PATCH_NORMS = ("none", "center", "standardize")


class FittedModule(torch.nn.Module):
    """A Module whose learned buffers get their shape at ``fit`` time.

    Buffers start empty; ``load_state_dict`` resizes them to the incoming shapes, so a fitted
    state loads into a fresh instance (scikit-learn's learned attributes, as torch buffers).
    """

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        for name, buf in list(self._buffers.items()):
            key = prefix + name
            if key in state_dict and buf is not None and buf.shape != state_dict[key].shape:
                self._buffers[name] = torch.empty_like(state_dict[key], device=buf.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._dirty = False

    def _save_to_state_dict(self, destination: dict[str, Any], prefix: str, keep_vars: bool) -> None:
        # statistics are finalized lazily: a module streamed with partial_fit and saved before its
        # first transform would save stale ones, and its loaded copy (not dirty) would use them
        if getattr(self, "_dirty", False):
            try:
                self.finalize()
            except NotFittedError:  # nothing valid seen yet: saved as is, and not fitted when loaded
                pass
        super()._save_to_state_dict(destination, prefix, keep_vars)


def _check_patches(x: torch.Tensor, name: str, n_features: int | None) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() < 2:
        raise ShapeError(f"{name} must have shape (N, P) or (N, L, P), got {tuple(x.shape)}")
    if n_features is not None and x.shape[-1] != n_features:
        raise ShapeError(f"{name} must have P={n_features} features in its last axis, got {tuple(x.shape)}; check patch_size / n_channels")


def _check_mask(mask: torch.Tensor | None, x: torch.Tensor) -> None:
    if mask is None:
        return
    if not isinstance(mask, torch.Tensor) or mask.shape != x.shape:
        got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ShapeError(f"mask must have the shape of x {tuple(x.shape)}, got {got}")
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask must be bool (True = valid), got {mask.dtype}")
    check_same_device(("x", x), ("mask", mask))


def channel_sums(
    x: torch.Tensor, mask: torch.Tensor | None, n_channels: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-channel count, sum and sum of squares of the valid entries, in float64.

    Args:
        x: ``(N, P)`` patches in conv order, ``P = C * p * p``.
        mask: ``(N, P)`` bool validity or None.
        n_channels: C.

    Returns:
        count, sum, sumsq: ``(C,)`` float64 each.
    """
    v = x.reshape(-1, n_channels, x.shape[-1] // n_channels).double()
    if mask is None:
        w = torch.ones_like(v)
    else:
        w = mask.reshape(v.shape).double()
        v = torch.where(mask.reshape(v.shape), v, torch.zeros((), dtype=v.dtype, device=v.device))
    return w.sum((0, 2)), v.sum((0, 2)), (v * v).sum((0, 2))


def standardize(
    x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """``(x - mean) / std`` with masked entries set to 0.

    Zero is the standardized mean, so a masked entry contributes nothing to a linear response
    ``x @ dictionary.T`` (it neither adds nor removes evidence), and no NaN leaves the kernel.

    Args:
        x: ``(..., P)``.
        mean: ``(P,)``, same dtype as ``x``.
        std: ``(P,)``, positive.
        mask: ``(..., P)`` bool or None.

    Returns:
        ``(..., P)``, dtype of ``x``.
    """
    out = (x - mean) / std
    if mask is not None:
        out = torch.where(mask, out, torch.zeros((), dtype=out.dtype, device=out.device))
    return out


def check_patch_norm(mode: Any, eps: Any) -> None:
    """Raise a ConfigError naming a bad ``patch_norm`` or ``patch_norm_eps``."""
    if mode not in PATCH_NORMS:
        raise ConfigError(f"patch_norm must be one of {', '.join(PATCH_NORMS)}, got {mode!r}")
    check_config_number("patch_norm_eps", eps)


def normalize_patches(z: torch.Tensor, mask: torch.Tensor | None, n_channels: int, mode: str = "center", eps: float = 0.1) -> torch.Tensor:
    """Normalize each patch per channel over its valid entries; masked entries stay 0.

    With ``ν_c`` and ``v_c`` the mean and (population) variance of channel ``c``'s valid entries
    of the patch: ``"center"`` gives ``z - ν_c``, ``"standardize"`` gives
    ``(z - ν_c) / sqrt(v_c + eps)`` (Coates, Lee, Ng 2011; ``eps`` keeps flat patches from being
    blown up to unit contrast), ``"none"`` returns ``z``. Channels share the pixel mask, so
    every channel of a patch averages over the same pixels; a patch with no valid entry stays
    all 0. On fully valid patches ``"center"`` is the linear map ``z (I - J / p²)`` per channel
    block, which :func:`dlsr_torch.detection.folding.folded_affine` folds into the whitening.

    Args:
        z: ``(..., P)`` standardized patches in conv order (channel slowest), masked entries 0.
        mask: ``(..., P)`` bool or None (all valid).
        n_channels: C; ``P = C p²``.
        mode: one of :data:`PATCH_NORMS`.
        eps: the variance regularizer of ``"standardize"``, in standardized units.

    Returns:
        ``(..., P)``, dtype of ``z``.
    """
    check_patch_norm(mode, eps)
    if mode == "none":
        return z
    v = z.reshape(*z.shape[:-1], n_channels, z.shape[-1] // n_channels)
    zero = torch.zeros((), dtype=z.dtype, device=z.device)
    if mask is None:
        n = torch.tensor(float(v.shape[-1]), dtype=z.dtype, device=z.device)
        d = v - v.mean(dim=-1, keepdim=True)
    else:
        m = mask.reshape(v.shape)
        n = m.sum(dim=-1, keepdim=True).clamp_min(1).to(z.dtype)
        d = torch.where(m, v - torch.where(m, v, zero).sum(dim=-1, keepdim=True) / n, zero)
    if mode == "standardize":
        d = d / (d.square().sum(dim=-1, keepdim=True) / n + eps).sqrt()
    return d.reshape(z.shape)


def standardized_crop_patches(
    crops: torch.Tensor,
    crop_mask: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    patch_size: int,
    mode: str = "none",
    eps: float = 0.1,
    *,
    stride: int = 1,
    with_mask: bool = False,
    positions: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """All patches of crops, standardized per channel and normalized per patch, in one pass.

    The values of ``normalize_patches(standardize(x, mean_p, std_p, m), m, C, mode, eps)`` for
    ``x, m = extract_patches(crops, crop_mask, patch_size, stride)`` (``mean_p``, ``std_p`` the
    ``(C,)`` statistics broadcast to ``(P,)``), without the ``(N, L, P)`` intermediates of that
    chain:

    * the per-channel standardization runs on the crops, before the patches are cut
      (elementwise, so the same values);
    * each patch's valid count and per-channel sum and sum of squares come from box sums over
      the crops, in float64 (``var = Σz²/n − ν²``, which float64 keeps exact to ~1e-15 for
      standardized values; :func:`normalize_patches` takes the two-pass ``Σ(z − ν)²/n``);
    * the patch tensor is then written once and normalized in place: ``(z − ν m) / sqrt(var + eps)``,
      which is 0 at masked entries because ``z`` is.

    So the result equals the chain's to float roundoff (the divisor and mean differ in the last
    bits), and a patch with no valid entry is all 0, as there.

    Args:
        crops: ``(N, C, S, S)`` float32/float64.
        crop_mask: ``(N, S, S)`` bool, True where valid.
        mean, std: ``(C,)`` per-channel statistics (:class:`ChannelStandardizer`).
        patch_size: p.
        mode: one of :data:`PATCH_NORMS`.
        eps: the variance regularizer of ``"standardize"``.
        stride: step between patches.
        with_mask: also return the ``(N, L, P)`` entry mask (for coders that take one).
        positions: ``(L',)`` int64 row-major patch indices: only those patches are cut, and
            every return has ``L'`` in place of ``L`` (the same values as indexing the full
            returns).

    Returns:
        patches ``(N, L, P)`` in the dtype of ``crops``; counts ``(N, L)`` float64, the valid
        pixels of each patch; the entry mask ``(N, L, P)`` bool, or None.
    """
    from dlsr_torch.patches.extract import _unfold, _unfold_pixels

    check_patch_norm(mode, eps)
    n, c = crops.shape[:2]
    p2 = patch_size * patch_size
    m = crop_mask[:, None]
    z = torch.where(m, (crops - mean.to(crops.dtype)[:, None, None]) / std.to(crops.dtype)[:, None, None],
                    torch.zeros((), dtype=crops.dtype, device=crops.device))

    def box(t: torch.Tensor) -> torch.Tensor:
        """Window sums ``(N, C', S, S) -> (N, L, C')``, the patches' order."""
        sums = F.avg_pool2d(t, patch_size, stride, divisor_override=1).flatten(2).transpose(1, 2)
        return sums if positions is None else sums[:, positions]

    counts = box(m.double())[..., 0]  # (N, L)
    x = _unfold(z, patch_size, stride, positions)  # (N, L, P)
    pixels = _unfold_pixels(crop_mask, patch_size, stride, positions)[:, :, None]  # (N, L, 1, p²): each patch's pixel mask
    entry_mask = pixels.expand(-1, -1, c, -1).reshape(n, -1, c * p2) if with_mask else None
    if mode == "none":
        return x, counts, entry_mask
    z64 = z.double()
    cnt = counts.clamp_min(1.0)[..., None]  # (N, L, 1)
    nu = box(z64) / cnt  # (N, L, C)
    # both window sums before x changes in place: with one patch per crop (p = S) x is a view of
    # z, and for float64 crops z64 is z itself
    sq = box(z64 * z64) if mode == "standardize" else None
    v = x.view(n, -1, c, p2)
    v.addcmul_(nu.to(crops.dtype)[..., None], pixels.to(crops.dtype), value=-1.0)
    if mode == "standardize":
        var = (sq / cnt - nu * nu).clamp_min(0.0)
        v.mul_((var + eps).rsqrt().to(crops.dtype)[..., None])
    return x, counts, entry_mask


class ChannelStandardizer(FittedModule):
    """Per-channel mean / std over valid entries; ``transform`` standardizes and zeroes masked entries.

    Statistics are population ones (``ddof = 0``, numpy's default) over every valid entry of
    the channel in every patch. A channel with zero variance keeps ``std_ = 1`` (it is then only
    centred), so the transform never divides by zero.

    Args:
        n_channels: C (8 in the paper).
        patch_size: p (6 in the paper); ``P = C * p * p``.
        patch_norm: after standardizing, normalize each patch per channel over its valid
            entries (:func:`normalize_patches`): ``"none"``, ``"center"`` or ``"standardize"``.
            The fitted statistics are the same either way.
        patch_eps: the variance regularizer of ``"standardize"``.

    Attributes (buffers):
        mean_, std_: ``(C,)``; :meth:`mean_features` / :meth:`std_features` broadcast them to
            ``(P,)`` in conv order.
        count_, sum_, sumsq_: ``(C,)`` float64 streaming accumulators.
    """

    def __init__(self, n_channels: int = 8, patch_size: int = 6, patch_norm: str = "none", patch_eps: float = 0.1):
        super().__init__()
        check_patch_norm(patch_norm, patch_eps)
        if not isinstance(n_channels, int) or n_channels <= 0:
            raise ConfigError(f"n_channels must be a positive int, got {n_channels!r}")
        if not isinstance(patch_size, int) or patch_size <= 0:
            raise ConfigError(f"patch_size must be a positive int, got {patch_size!r}")
        self.n_channels = n_channels
        self.patch_size = patch_size
        self.n_features = n_channels * patch_size * patch_size
        self.patch_norm, self.patch_eps = patch_norm, float(patch_eps)
        for name in ("count_", "sum_", "sumsq_"):
            self.register_buffer(name, torch.zeros(n_channels, dtype=torch.float64))
        self.register_buffer("mean_", torch.zeros(n_channels, dtype=torch.float64))
        self.register_buffer("std_", torch.ones(n_channels, dtype=torch.float64))
        self._dirty = False

    def reset(self) -> "ChannelStandardizer":
        for name in ("count_", "sum_", "sumsq_", "mean_"):
            getattr(self, name).zero_()
        self.std_.fill_(1.0)
        self._dirty = False
        return self

    def fit(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> "ChannelStandardizer":
        """Fit on ``x`` ``(N, P)`` (or ``(N, L, P)``) with optional bool ``mask`` of its shape."""
        self.reset()
        return self.partial_fit(x, mask).finalize()

    def partial_fit(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> "ChannelStandardizer":
        """Add a batch to the running sums; statistics are finalized lazily."""
        _check_patches(x, "x", self.n_features)
        check_float(("x", x))
        _check_mask(mask, x)
        count, s, ss = channel_sums(x, mask, self.n_channels)
        if not bool(torch.isfinite(ss).all()):  # a NaN / inf valid entry (invalid ones may hold anything)
            check_finite(x if mask is None else x[mask], "x (its valid entries)", "mark missing values False in mask")
            raise ValueError("x's valid entries are too large: their squares overflow the channel sums")
        dev = self.count_.device
        self.count_ += count.to(dev)
        self.sum_ += s.to(dev)
        self.sumsq_ += ss.to(dev)
        self._dirty = True
        return self

    def finalize(self) -> "ChannelStandardizer":
        """Turn the running sums into ``mean_`` / ``std_``."""
        if not bool((self.count_ > 0).any()):
            raise NotFittedError("ChannelStandardizer has seen no valid entry; call fit / partial_fit with data first")
        n = self.count_.clamp_min(1.0)
        mean = self.sum_ / n
        var = (self.sumsq_ / n - mean * mean).clamp_min(0.0)
        std = var.sqrt()
        # A constant (or never-valid) channel keeps std 1: centring only, no division by ~0.
        std = torch.where(std > 1e-12 * (1.0 + mean.abs()), std, torch.ones_like(std))
        self.mean_.copy_(mean)
        self.std_.copy_(std)
        self._dirty = False
        return self

    def _ready(self) -> None:
        if self._dirty:
            self.finalize()
        if not bool((self.count_ > 0).any()):
            raise NotFittedError("ChannelStandardizer is not fitted; call fit(x, mask) on training patches first")

    def mean_features(self) -> torch.Tensor:
        """``mean_`` broadcast to ``(P,)`` in conv order (channel slowest)."""
        self._ready()
        return self.mean_.repeat_interleave(self.patch_size * self.patch_size)

    def std_features(self) -> torch.Tensor:
        """``std_`` broadcast to ``(P,)`` in conv order."""
        self._ready()
        return self.std_.repeat_interleave(self.patch_size * self.patch_size)

    def transform(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Standardize ``x`` ``(..., P)`` (then normalize each patch, with ``patch_norm``);
        masked entries become 0. Output dtype = input dtype."""
        _check_patches(x, "x", self.n_features)
        dtype = check_float(("x", x))
        _check_mask(mask, x)
        self._ready()
        mean = self.mean_features().to(device=x.device, dtype=dtype)
        std = self.std_features().to(device=x.device, dtype=dtype)
        z = standardize(x, mean, std, mask)
        return normalize_patches(z, mask, self.n_channels, self.patch_norm, self.patch_eps)

    def transform_crops(
        self, crops: torch.Tensor, crop_mask: torch.Tensor, *, stride: int = 1, with_mask: bool = False,
        positions: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The patches of crops ``(N, C, S, S)`` with masks ``(N, S, S)``, transformed: equal to
        ``transform(*extract_patches(crops, crop_mask, patch_size, stride))`` to float roundoff,
        in one pass (:func:`standardized_crop_patches`, which gives the returns; ``positions``:
        only those patches)."""
        check_shape(crops, "crops", ("N", self.n_channels, "S", "S"))
        dtype = check_float(("crops", crops))
        check_shape(crop_mask, "crop_mask", (crops.shape[0], crops.shape[2], crops.shape[3]))
        if crop_mask.dtype != torch.bool:
            raise DTypeError(f"crop_mask must be bool (True = valid), got {crop_mask.dtype}")
        check_same_device(("crops", crops), ("crop_mask", crop_mask))
        self._ready()
        return standardized_crop_patches(crops, crop_mask, self.mean_.to(crops.device, dtype), self.std_.to(crops.device, dtype),
                                         self.patch_size, self.patch_norm, self.patch_eps, stride=stride, with_mask=with_mask,
                                         positions=positions)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.transform(x, mask)

    def extra_repr(self) -> str:
        return f"n_channels={self.n_channels}, patch_size={self.patch_size}" + (f", patch_norm={self.patch_norm}, patch_eps={self.patch_eps:g}" if self.patch_norm != "none" else "")
