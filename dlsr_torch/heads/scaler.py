"""Per-feature standardization of pooled features before the L2-SVM head.

Trottier et al. (WACV 2017) feed the pooled sparse codes of each grasp rectangle to a linear
L2-SVM; as in Coates & Ng (2011) the features are standardized first so that one ``C`` serves
every dictionary size and coder. The statistics follow scikit-learn's ``StandardScaler``
(population standard deviation, ``ddof=0``).
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch.errors import NotFittedError, ShapeError, check_float, check_shape

__all__ = ["FeatureScaler", "feature_stats", "standardize"]


def feature_stats(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and scale of ``x``; the scale of a (near-)constant feature is 1.

    A feature whose population standard deviation is at most ``10 * eps * max(1, |mean|)``
    (``eps`` of the dtype) is treated as constant and gets scale 1, so that ``transform`` maps it
    to (about) zero instead of dividing by zero; this is scikit-learn's rule in
    ``_handle_zeros_in_scale``, with the bound made relative to the mean so that rounding noise in a
    large constant does not count as variance.

    Args:
        x: ``(N, F)`` float32/float64 features, finite, ``N >= 1``. Not checked here.

    Returns:
        ``(mean, scale)``, each ``(F,)`` in the dtype of ``x``.
    """
    mean = x.mean(dim=0)
    std = x.std(dim=0, correction=0)
    # 10 * eps: the same slack scikit-learn allows for a constant column (StandardScaler).
    tiny = 10 * torch.finfo(x.dtype).eps * mean.abs().clamp(min=1)
    scale = torch.where(std <= tiny, torch.ones_like(std), std)
    return mean, scale


class FeatureScaler(nn.Module):
    """Standardize each feature to zero mean and unit variance: ``(x - mean_) / scale_``.

    Learned state (registered buffers, so it lands in ``state_dict``):
        mean_: ``(F,)`` per-feature mean of the training features.
        scale_: ``(F,)`` per-feature population standard deviation; 1 for constant features
            (see :func:`feature_stats`).

    Before ``fit`` both buffers are empty ``(0,)`` tensors; loading a fitted ``state_dict`` into an
    unfitted scaler resizes them.

    Example:
        >>> scaler = FeatureScaler().fit(torch.randn(100, 5))
        >>> scaler(torch.randn(3, 5)).shape
        torch.Size([3, 5])
    """

    mean_: torch.Tensor
    scale_: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean_", torch.empty(0))
        self.register_buffer("scale_", torch.empty(0))

    @property
    def is_fitted(self) -> bool:
        return self.mean_.numel() > 0

    @property
    def n_features_in_(self) -> int:
        self._check_fitted()
        return self.mean_.shape[0]

    def fit(self, x: torch.Tensor) -> "FeatureScaler":
        """Learn ``mean_`` and ``scale_`` from ``x``.

        Args:
            x: ``(N, F)`` float32/float64 features, finite, ``N >= 1``, ``F >= 1``.

        Returns:
            self, with buffers of the dtype and device of ``x``.

        Raises:
            ShapeError: ``x`` is not 2-D or has no rows or no columns.
            DTypeError: ``x`` is not float32/float64.
            ValueError: ``x`` holds NaN or inf.
        """
        _check_features(x, "x")
        mean, scale = feature_stats(x)
        self.mean_ = mean
        self.scale_ = scale
        return self

    def transform(self, x: torch.Tensor) -> torch.Tensor:
        """Standardize ``x`` with the learned statistics.

        Args:
            x: ``(N, F)`` float32/float64 features on the device of the buffers.

        Returns:
            ``(N, F)`` standardized features in the dtype of ``x``.

        Raises:
            NotFittedError: before ``fit``.
            ShapeError: ``x`` is not ``(N, F)`` with the fitted ``F``.
            DTypeError: ``x`` is not float32/float64.
        """
        self._check_fitted()
        check_shape(x, "x", (None, self.mean_.shape[0]))
        check_float(("x", x))
        return standardize(x, self.mean_, self.scale_)

    def fit_transform(self, x: torch.Tensor) -> torch.Tensor:
        """``fit(x)`` then ``transform(x)``; shapes as in :meth:`fit`."""
        return self.fit(x).transform(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`transform`: ``(N, F) -> (N, F)``."""
        return self.transform(x)

    def extra_repr(self) -> str:
        return f"n_features={self.mean_.shape[0]}" if self.is_fitted else "unfitted"

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError("FeatureScaler is not fitted; call fit(x) with (N, F) training features first")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The buffers' size is only known after fit: take it from the incoming state.
        _resize_buffers_like(self, ("mean_", "scale_"), state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def standardize(x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``(x - mean) / scale`` in the dtype of ``x``.

    Args:
        x: ``(N, F)`` features.
        mean: ``(F,)`` per-feature mean.
        scale: ``(F,)`` per-feature scale, no zeros.

    Returns:
        ``(N, F)`` standardized features.
    """
    return (x - mean.to(x.dtype)) / scale.to(x.dtype)


def _check_features(x: torch.Tensor, name: str) -> None:
    """Boundary check of a training feature matrix: ``(N, F)``, float, non-empty, finite."""
    check_shape(x, name, ("N", "F"))
    check_float((name, x))
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ShapeError(f"{name} must have shape (N, F) with N >= 1 and F >= 1, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).any(dim=1).sum())
        raise ValueError(f"{name} holds NaN or inf in {bad} of {x.shape[0]} rows; drop or impute those samples before fitting")


def _resize_buffers_like(module: nn.Module, names: tuple[str, ...], state_dict: dict, prefix: str) -> None:
    """Give ``module``'s learned buffers the shape and dtype of the incoming ``state_dict`` entries.

    Learned buffers start as empty ``(0,)`` tensors and take their size in ``fit``; without this an
    unfitted module could not load a fitted state. The device stays the module's.
    """
    for name in names:
        incoming = state_dict.get(prefix + name)
        if isinstance(incoming, torch.Tensor):
            current = module._buffers[name]
            module._buffers[name] = torch.empty(incoming.shape, dtype=incoming.dtype, device=current.device)
