"""Float32 products ``x Wᵀ + b`` on the CPU through oneDNN where it beats torch's BLAS call.

torch's CPU ``mm``/``addmm``/``F.linear`` in float32 call MKL's sgemm. On AMD CPUs MKL does not
take its AVX-512 kernels, while oneDNN's JIT inner product (the kernel behind
``torch.ops.mkldnn._linear_pointwise``, which torch's inductor calls for frozen CPU linears)
does: on an AMD EPYC with AVX-512 (2026-12-24, 1 thread, ``(8192, 252) @ (252, 552)``, the fast
detector's KMT product) ``addmm`` ran at 80-86 GFLOP/s and oneDNN at 190-208, with the same
values to float32 roundoff (6.9e-5 on entries of size 85). On Intel CPUs both are AVX-512 and
close. So :func:`linear` times both once per process and thread count (``"auto"``), and takes
oneDNN only where it is clearly faster; ``DLSR_FLOAT32_MATMUL`` (``aten`` or ``onednn``) or
:func:`set_float32_matmul` fixes the choice.

Only 2-D float32 CPU tensors without autograd take the oneDNN path; everything else (float64,
CUDA, gradients) is ``F.linear``.
"""

from __future__ import annotations

import contextlib
import os
import time

import torch
import torch.nn.functional as F

from dlsr_torch.errors import ConfigError

__all__ = ["FLOAT32_MATMULS", "float32_matmul", "linear", "onednn_available", "set_float32_matmul", "using_float32_matmul"]

#: the float32 CPU product's backends: ``"auto"`` times the other two once (per thread count)
FLOAT32_MATMULS = ("auto", "aten", "onednn")

#: oneDNN is taken by ``"auto"`` only when at least this much faster (timing noise aside)
_MIN_SPEEDUP = 1.15

_STATE: dict = {"setting": None, "resolved": {}}


def onednn_available() -> bool:
    """Whether this torch build has oneDNN's CPU inner product (``mkldnn._linear_pointwise``)."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def set_float32_matmul(backend: str | None) -> None:
    """Fix the float32 CPU product's backend for this process: ``"auto"``, ``"aten"`` (torch's
    BLAS call), ``"onednn"``; ``None`` goes back to ``$DLSR_FLOAT32_MATMUL`` or ``"auto"``.

    Raises:
        ConfigError: another name, or ``"onednn"`` on a torch build without it.
    """
    if backend is not None:
        _check(backend, "set_float32_matmul")
    _STATE["setting"] = backend


@contextlib.contextmanager
def using_float32_matmul(backend: str):
    """Context in which float32 CPU products take ``backend`` (as :func:`set_float32_matmul`);
    the previous setting (a name, or None: ``$DLSR_FLOAT32_MATMUL`` / ``"auto"``) comes back after."""
    previous = _STATE["setting"]
    set_float32_matmul(backend)
    try:
        yield
    finally:
        _STATE["setting"] = previous


def _check(backend: str, where: str) -> str:
    if backend not in FLOAT32_MATMULS:
        raise ConfigError(f"{where}: the float32 matmul backend must be one of {FLOAT32_MATMULS}, got {backend!r}")
    if backend == "onednn" and not onednn_available():
        raise ConfigError(f"{where}: float32 matmul backend 'onednn' asked for, but this torch build has no oneDNN "
                          "inner product (torch.backends.mkldnn); use 'aten' or 'auto'")
    return backend


def float32_matmul() -> str:
    """The backend float32 CPU products take now: ``"aten"`` or ``"onednn"`` (``"auto"`` is
    resolved, by timing both, once per thread count)."""
    setting = _STATE["setting"] or _check(os.environ.get("DLSR_FLOAT32_MATMUL", "auto"), "$DLSR_FLOAT32_MATMUL")
    if setting != "auto":
        return setting
    if not onednn_available():
        return "aten"
    threads = torch.get_num_threads()
    if threads not in _STATE["resolved"]:
        _STATE["resolved"][threads] = "onednn" if _speedup() >= _MIN_SPEEDUP else "aten"
    return _STATE["resolved"][threads]


def _speedup(n: int = 4096, p: int = 256, k: int = 512, repeats: int = 3) -> float:
    """oneDNN's speed over ``F.linear`` on an ``(n, p) @ (p, k)`` float32 product (best of
    ``repeats`` after one warm-up each; about 0.1 s)."""
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(n, p, generator=g), torch.randn(k, p, generator=g), torch.randn(k, generator=g)

    def best(fn) -> float:
        fn()
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return min(times)

    try:
        onednn = best(lambda: _onednn_linear(x, w, b))
    except RuntimeError:  # a build whose op exists but does not run here
        return 0.0
    return best(lambda: F.linear(x, w, b)) / onednn


def _onednn_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [None], "")


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``x @ weight.T + bias``, as ``F.linear``: through oneDNN for 2-D float32 CPU tensors
    without gradients when :func:`float32_matmul` says so, else ``F.linear``.

    Args:
        x: ``(n, p)`` (any strides).
        weight: ``(k, p)``; the oneDNN path reads it contiguous (a copy if it is not).
        bias: ``(k,)`` or None.

    Returns:
        ``(n, k)``, a new tensor.
    """
    if (
        x.dim() == 2 and x.dtype == torch.float32 and weight.dtype == torch.float32 and x.device.type == "cpu"
        and weight.device.type == "cpu" and (bias is None or (bias.dtype == torch.float32 and bias.device.type == "cpu"))
        and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or (bias is not None and bias.requires_grad)))
        and x.shape[0] > 0 and float32_matmul() == "onednn"
    ):
        return _onednn_linear(x, weight.contiguous(), bias)
    return F.linear(x, weight, bias)
