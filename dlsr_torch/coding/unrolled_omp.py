"""OMP unrolled into a fixed-depth network layer, for a fully convolutional detector.

A conv of a whitened image with the dictionary gives correlation maps ``α⁰`` ``(B, K, H, W)``
(each pixel's patch against every atom); this layer runs ``n_steps`` Batch-OMP steps
(Rubinstein, Zibulevsky, Elad 2008; objective of Pati et al. 1993) at every pixel at once from
those maps and the Gram ``G = D Dᵀ``, and returns code maps ``(B, K, H, W)``: the same codes as
:func:`dlsr_torch.coding.omp` on the same patches.

It shares :func:`dlsr_torch.coding.omp._omp_kernel` with :func:`omp` in its export-friendly form:
no data-dependent control flow (a pixel that stops early is frozen by ``where`` masks), no
``torch.linalg`` (the Cholesky grows by gathers and elementwise ops; the final ``Lᵀ c = y`` is a
back substitution written elementwise), atom indices turned into codes by a one-hot comparison.
So it exports to ONNX with argmax/gather/elementwise ops only.
"""

from __future__ import annotations

import torch
from torch import nn

from dlsr_torch.coding._checks import check_maps_input
from dlsr_torch.coding.omp import _gram_rows, _omp_kernel
from dlsr_torch.errors import ConfigError, check_shape

__all__ = ["unrolled_omp", "UnrolledOMP"]


def _unrolled(maps: torch.Tensor, gram: torch.Tensor, n_steps: int) -> torch.Tensor:
    b, k_atoms, h, w = maps.shape
    alpha = maps.permute(0, 2, 3, 1).reshape(-1, k_atoms)
    index, coef, _, _ = _omp_kernel(alpha, _gram_rows(gram), n_steps, early_exit=False)
    atoms = torch.arange(k_atoms, device=maps.device)
    codes = (coef.unsqueeze(2) * (index.unsqueeze(2) == atoms).to(coef.dtype)).sum(dim=1)
    return codes.reshape(b, h, w, k_atoms).permute(0, 3, 1, 2)


def unrolled_omp(maps: torch.Tensor, gram: torch.Tensor, n_steps: int) -> torch.Tensor:
    """``n_steps`` Batch-OMP steps at every pixel of correlation maps (Rubinstein et al. 2008).

    Args:
        maps: ``(B, K, H, W)`` correlations of every pixel's patch with every atom (a conv of the
            whitened image with the dictionary as weight ``(K, C, p, p)``), float32 or float64.
        gram: ``(K, K)`` Gram matrix ``D Dᵀ`` of the flattened dictionary, same dtype and device.
        n_steps: γ, ``1 <= γ <= K``.

    Returns:
        ``(B, K, H, W)`` code maps, at most γ non-zeros per pixel, dtype of ``maps``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors.
        ConfigError: ``n_steps`` out of range.
    """
    check_maps_input(maps, gram)
    _check_steps(n_steps, gram.shape[0])
    return _unrolled(maps, gram, n_steps)


def _check_steps(n_steps: int, n_atoms: int | None = None) -> int:
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ConfigError(f"n_steps must be a positive int, got {n_steps!r}")
    if n_atoms is not None and n_steps > n_atoms:
        raise ConfigError(f"n_steps = {n_steps} exceeds the number of atoms K = {n_atoms}")
    return n_steps


class UnrolledOMP(nn.Module):
    """OMP as a network layer: code maps from correlation maps, see :func:`unrolled_omp`.

    Args:
        n_steps: γ, the number of OMP steps (non-zeros per pixel).
        gram: optional ``(K, K)`` Gram ``D Dᵀ`` kept as the buffer ``gram`` (so it travels with
            ``state_dict`` and into an ONNX export); otherwise pass it to ``forward``.
    """

    gram: torch.Tensor | None

    def __init__(self, n_steps: int, gram: torch.Tensor | None = None):
        super().__init__()
        self.n_steps = _check_steps(n_steps)
        if gram is not None:
            check_shape(gram, "gram", ("K", "K"))
        self.register_buffer("gram", gram)

    def forward(self, maps: torch.Tensor, gram: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, K, H, W)`` correlation maps (and optionally a ``(K, K)`` Gram) → ``(B, K, H, W)`` codes."""
        if gram is None:
            gram = self.gram
        if gram is None:
            raise ConfigError("UnrolledOMP has no gram buffer: pass gram=D @ D.T at construction or to forward")
        return unrolled_omp(maps, gram, self.n_steps)

    def extra_repr(self) -> str:
        k = None if self.gram is None else self.gram.shape[0]
        return f"n_steps={self.n_steps}, n_atoms={k}"
