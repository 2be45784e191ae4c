"""ZCA whitening of standardized patches (Coates, Lee, Ng, AISTATS 2011, Section 3.1.2).

With the patch covariance ``Sigma = U diag(lambda) U^T``, ZCA maps ``x -> W (x - mean)`` with
``W = U diag(1 / sqrt(lambda + eps)) U^T``: the whitening closest to the identity, so whitened
patches still look like patches and the atoms learned on them stay interpretable.

Choice of ``eps``: Coates, Lee, Ng (2011) use ``eps = 0.1`` on patches normalized to unit
variance (brightness/contrast normalization of 0-255 pixels). Our patches are standardized per
channel (:class:`~dlsr_torch.patches.standardize.ChannelStandardizer`), so every coordinate has
unit variance too and the same ``eps = 0.1`` plays the same role: directions with variance well
below 0.1 (sensor noise, quantization of 8-bit colour) are damped instead of amplified. The
whitened covariance is ``U diag(lambda / (lambda + eps)) U^T``, the identity only as ``eps -> 0``.

Masked entries: the covariance is fitted on fully-valid patches only (every entry valid). A
pairwise-available covariance need not be positive semi-definite, which would break the
eigendecomposition; with the paper's inpainted depth, almost every patch is fully valid.
"""

from __future__ import annotations

import torch

from dlsr_torch._linalg import linear
from dlsr_torch._threads import single_threaded

from dlsr_torch.errors import ConfigError, NotFittedError, check_finite, check_float
from dlsr_torch.patches.standardize import FittedModule, _check_mask, _check_patches

__all__ = ["ZCAWhitening", "zca_whiten", "zca_matrices"]


_SINGULAR = 1e-12  # lambda_min + eps below this share of lambda_max: a singular whitening


def zca_matrices(
    mean_sum: torch.Tensor, outer_sum: torch.Tensor, count: float, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean, whitening and de-whitening matrices from streaming sums.

    Args:
        mean_sum: ``(P,)`` float64 sum of the patches.
        outer_sum: ``(P, P)`` float64 sum of ``x x^T``.
        count: number of patches summed.
        eps: regulariser added to the eigenvalues.

    Returns:
        mean ``(P,)``, whitening ``(P, P)`` = ``U diag(1/sqrt(lambda+eps)) U^T`` and
        dewhitening ``(P, P)`` = ``U diag(sqrt(lambda+eps)) U^T``; covariance with ``ddof = 0``.

    Raises:
        NumericalError: ``lambda + eps`` is 0, or below 1e-12 of the largest eigenvalue, in
            some direction (``eps = 0`` on rank-deficient patches, e.g. ``patch_norm="center"``,
            whose channel blocks sum to 0): the whitening would be infinite or amplify noise.
    """
    mean = mean_sum / count
    cov = outer_sum / count - torch.outer(mean, mean)
    cov = 0.5 * (cov + cov.T)
    with single_threaded():  # see dlsr_torch._threads: multi-threaded eigh is slow here
        lam, u = torch.linalg.eigh(cov)
    lam = lam.clamp_min(0.0)  # round-off can make null directions slightly negative
    top = float(lam.max()) if lam.numel() else 0.0
    if float((lam + eps).min()) <= _SINGULAR * max(top, 1e-300):
        from dlsr_torch.errors import NumericalError

        raise NumericalError(
            f"the patch covariance is singular (smallest eigenvalue {float(lam.min()):.3g}, largest {top:.3g}) and eps = {eps}: "
            "its inverse square root is infinite or noise; set eps > 0 (zca_eps; 0.1 is the default)"
        )
    w = (u * (lam + eps).rsqrt()) @ u.T
    winv = (u * (lam + eps).sqrt()) @ u.T
    return mean, w, winv


def zca_whiten(x: torch.Tensor, mean: torch.Tensor, whitening: torch.Tensor) -> torch.Tensor:
    """``(x - mean) @ whitening`` (``whitening`` is symmetric).

    Args:
        x: ``(..., P)``.
        mean: ``(P,)``.
        whitening: ``(P, P)`` symmetric.

    Returns:
        ``(..., P)``, dtype of ``x``.

    Computed as ``x @ whitening - mean @ whitening``, one ``addmm`` with the second term as its
    bias, so the centred copy of ``x`` is never written (a pass over the patches, about 7 % of
    the recognition features' time). The inputs are standardized patches, whose mean is near 0,
    so the two forms agree to float roundoff.
    """
    p = x.shape[-1]
    flat = x.reshape(-1, p)
    bias = -(mean @ whitening)
    return linear(flat, whitening.T, bias).reshape(x.shape)  # addmm, or oneDNN where faster (dlsr_torch._linalg)


class ZCAWhitening(FittedModule):
    """ZCA whitening fitted by streaming sums (float64), applied in the input's dtype.

    Args:
        eps: eigenvalue regulariser (default 0.1, Coates, Lee, Ng 2011; see the module docstring).

    Attributes (buffers):
        mean_: ``(P,)``; whitening_: ``(P, P)``; dewhitening_: ``(P, P)``;
        count_: ``()`` float64, sum_ ``(P,)`` and outer_ ``(P, P)`` float64 accumulators.
    """

    def __init__(self, eps: float = 0.1):
        super().__init__()
        if not isinstance(eps, (int, float)) or not eps >= 0:
            raise ConfigError(f"eps must be a float >= 0, got {eps!r}")
        self.eps = float(eps)
        for name in ("mean_", "whitening_", "dewhitening_", "sum_", "outer_"):
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))
        self.register_buffer("count_", torch.zeros((), dtype=torch.float64))
        self._dirty = False

    def reset(self) -> "ZCAWhitening":
        for name in ("mean_", "whitening_", "dewhitening_", "sum_", "outer_"):
            self._buffers[name] = torch.empty(0, dtype=torch.float64, device=self.count_.device)
        self.count_.zero_()
        self._dirty = False
        return self

    @property
    def n_features(self) -> int | None:
        return self.sum_.shape[0] if self.sum_.numel() else (self.mean_.shape[0] if self.mean_.numel() else None)

    def fit(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> "ZCAWhitening":
        """Fit on standardized patches ``x`` ``(N, P)``; rows with any masked entry are skipped."""
        self.reset()
        return self.partial_fit(x, mask).finalize()

    def partial_fit(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> "ZCAWhitening":
        """Add a batch ``(N, P)`` (with optional bool mask) to the sums; finalized lazily."""
        _check_patches(x, "x", self.n_features)
        check_float(("x", x))
        _check_mask(mask, x)
        v = x.reshape(-1, x.shape[-1])
        if mask is not None:
            v = v[mask.reshape(v.shape).all(dim=1)]
        check_finite(v, "x (its fully valid patches)", "mark missing values False in mask")
        v = v.double().to(self.count_.device)
        p = x.shape[-1]
        if self.sum_.numel() == 0:
            dev = self.count_.device
            self._buffers["sum_"] = torch.zeros(p, dtype=torch.float64, device=dev)
            self._buffers["outer_"] = torch.zeros(p, p, dtype=torch.float64, device=dev)
        self.sum_ += v.sum(0)
        self.outer_ += v.T @ v
        self.count_ += v.shape[0]
        self._dirty = True
        return self

    def finalize(self) -> "ZCAWhitening":
        """Eigendecompose the accumulated covariance into ``whitening_`` / ``dewhitening_``."""
        if float(self.count_) < 2:
            raise NotFittedError(
                f"ZCAWhitening needs at least 2 fully-valid patches, has {int(self.count_)}; "
                "call fit / partial_fit on standardized training patches"
            )
        mean, w, winv = zca_matrices(self.sum_, self.outer_, float(self.count_), self.eps)
        self._buffers["mean_"], self._buffers["whitening_"], self._buffers["dewhitening_"] = mean, w, winv
        self._dirty = False
        return self

    def _ready(self, x: torch.Tensor) -> torch.dtype:
        if self._dirty:
            self.finalize()
        if self.whitening_.numel() == 0:
            raise NotFittedError("ZCAWhitening is not fitted; call fit(x) on standardized training patches first")
        _check_patches(x, "x", self.mean_.shape[0])
        return check_float(("x", x))

    def transform(self, x: torch.Tensor) -> torch.Tensor:
        """Whiten ``x`` ``(..., P)``; output dtype = input dtype."""
        dtype = self._ready(x)
        return zca_whiten(x, self.mean_.to(x.device, dtype), self.whitening_.to(x.device, dtype))

    def inverse_transform(self, x: torch.Tensor) -> torch.Tensor:
        """Undo :meth:`transform`: ``x @ dewhitening_ + mean_``."""
        dtype = self._ready(x)
        return x @ self.dewhitening_.to(x.device, dtype) + self.mean_.to(x.device, dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.transform(x)

    def extra_repr(self) -> str:
        return f"eps={self.eps}"
