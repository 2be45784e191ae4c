"""``torch.compile`` of the library's elementwise kernels, with one switch and one fallback.

Used by the fast detector's coders (:mod:`dlsr_torch.detection.scorer`), batched OMP
(:func:`dlsr_torch.coding.omp`) and LARS's join search (:func:`dlsr_torch.coding.lasso_lars`):
each kernel is compiled on first use (inductor), the coding kernels with every size a symbol,
the detector's with only its row count one and its column counts (K, P, the row layout)
constants (:func:`compiled`). A compile that fails (no C++ compiler, say) warns once and every
later call in the process runs eagerly, with the same results.

``DLSR_COMPILE`` decides the default: ``1`` on, ``0`` off; unset (or ``auto``) on for runs over
at least :data:`COMPILE_MIN_IMAGES` images (:func:`compile_enabled`). Such runs (the detectors'
evaluation, recognition cross-validation, detection cross-validation's training, ``dlsr-grasp
train``) pass their choice to the coders they call through :func:`compiling`; a single coding
call outside them stays eager unless ``DLSR_COMPILE=1``.
"""

from __future__ import annotations

import contextlib
import os
import types
import warnings
from typing import Any, Callable

import torch

__all__ = ["COMPILE_MIN_IMAGES", "MIN_ROWS", "compile_enabled", "compiled", "compiling", "default_compile", "failed", "resolve"]

#: the compiled kernels by key, and ``"failed"`` (the error) once torch.compile failed here
_COMPILE_STATE: dict[str, Any] = {}

#: inside :func:`compiling`: the choice for the calls that leave it to the library
_RUN_CHOICE: list[bool | None] = [None]

#: runs over at least this many images compile by default
COMPILE_MIN_IMAGES = 8

#: the fewest rows a compiled kernel is called with (smaller calls are padded): torch.compile
#: specializes sizes 0 and 1, so a call with one row would compile a kernel of its own
MIN_ROWS = 2


def compile_enabled(n_images: int | None = None) -> bool:
    """Whether a kernel is compiled by default (``FastDetector(compile=None)``, ``omp(compile=None)``;
    :func:`default_compile`).

    The environment variable ``DLSR_COMPILE`` decides: ``1`` on, ``0`` off; unset (or ``auto``)
    on for a run over ``n_images >= COMPILE_MIN_IMAGES`` images (``evaluate_detection``,
    ``detection_cross_validation`` and the hard-negative mining say how many they will detect
    on), off otherwise (``n_images`` None: a single detection, a coding call). Always off once
    compiling has failed in this process. The first call of a process compiles (seconds: about
    8 s for a detection's kernels with a cold cache, 1-2 s from inductor's disk cache), and a
    compiled Cornell detection then takes about 0.7x the eager time (2026-12-17, 6 images, 1
    thread beside two other jobs: 3.28 against 4.70 s)."""
    if "failed" in _COMPILE_STATE:
        return False
    mode = os.environ.get("DLSR_COMPILE", "").strip().lower() or "auto"
    if mode == "auto":
        return n_images is not None and n_images >= COMPILE_MIN_IMAGES
    return mode == "1"


def default_compile(device: torch.device, n_images: int | None = None) -> bool:
    """:func:`compile_enabled` for tensors on ``device``: CPU only (inductor's CPU kernels are
    what was measured). Without ``n_images``, inside :func:`compiling`, that context's choice."""
    if torch.device(device).type != "cpu":
        return False
    if n_images is None and _RUN_CHOICE[0] is not None:
        return _RUN_CHOICE[0] and "failed" not in _COMPILE_STATE
    return compile_enabled(n_images)


def resolve(compile: bool | None, device: torch.device) -> bool:
    """A ``compile`` argument as the library's callers take it: True or False as given, None
    as :func:`default_compile` decides for ``device``.

    Raises:
        ConfigError: anything else.
    """
    if compile is None:
        return default_compile(device)
    if not isinstance(compile, bool):
        from dlsr_torch.errors import ConfigError

        raise ConfigError(f"compile must be True, False or None, got {compile!r}")
    return compile


@contextlib.contextmanager
def compiling(on: bool):
    """Within: the calls that leave compiling to the library (``omp(compile=None)``, a detector
    built with ``compile=None``) compile when ``on`` (CPU tensors, and unless compiling has
    failed), whatever ``DLSR_COMPILE`` says. This is how a detector that compiles (a run over
    many images, or ``compile=True``) passes its choice to the batched coders the recognition
    model calls: :class:`~dlsr_torch.detection.exact.ExactDetector` runs each detection in it."""
    previous = _RUN_CHOICE[0]
    _RUN_CHOICE[0] = bool(on)
    try:
        yield
    finally:
        _RUN_CHOICE[0] = previous


def compiled(key: str, fn: Callable, rows: tuple[int, ...] | None = None) -> Callable | None:
    """``fn`` through ``torch.compile`` (inductor), built on first use and kept in
    ``_COMPILE_STATE[key]``; None once compiling has failed in this process.

    ``rows`` None: every size is a symbol (``dynamic=True``), one build for every size. Batched
    OMP and LARS take this: a process codes with every dictionary size of a sweep (Fig. 5), and
    with ``K`` a constant each size would be a build of its own, 38-55 s for the OMP kernel
    (K = 50 ... 300, 2026-12-25, AMD EPYC, 2 threads), for 0.87-0.95x the coding time.

    ``rows`` a tuple: only the row count is a symbol, the first dimension of those positional
    arguments (the tensors among them), marked on every call
    (``torch._dynamo.maybe_mark_dynamic``); every other size is a constant of the generated loops
    (``dynamic=False``), and a call with other column counts (another coder layout, another
    model) builds a kernel of its own. The fast detector's kernels take this: with ``K`` and
    ``P`` symbolic inductor did not vectorize their loops (the KMT coder 1.7 against 0.66 ms per
    8192 rows, the patch standardization 2.1 against 0.85 ms per 4096; 2 threads, AMD EPYC), and
    its detections use one model of fixed size. dynamo's automatic dynamic shapes
    (``dynamic=None``) would instead make whatever size differs between two calls a symbol, the
    KMT coder's column count among them (full and partly valid patches bring two).

    Each key compiles a copy of ``fn`` with a code object of its own: dynamo keeps its kernels,
    and its limit of ``torch._dynamo.config.recompile_limit`` (8) builds, per code object, and
    past the limit it runs the function eagerly. Keys that share a function (two row layouts of
    :func:`~dlsr_torch.detection.scorer.normalized_rows`, the coders of
    :func:`~dlsr_torch.detection.scorer.compiled_coder_scores`) would otherwise share that
    budget: a process that detected with a KMT and an ST model, each in float32 and bf16, with
    and without ``exact_band``, had used all 8 of the coder's by its third model (2026-12-25)."""
    if "failed" in _COMPILE_STATE:
        return None
    if key not in _COMPILE_STATE:
        own = types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
        own.__kwdefaults__ = fn.__kwdefaults__
        built = torch.compile(own, dynamic=rows is None)

        def marked(*args):
            for i in rows or ():
                if i < len(args) and isinstance(args[i], torch.Tensor):
                    torch._dynamo.maybe_mark_dynamic(args[i], 0)
            return built(*args)

        def first_call(*args):
            # inductor's import of cpp_extension logs "No CUDA runtime is found" on CPU-only
            # machines, which is noise here: quiet that logger for the call that compiles
            import logging

            log = logging.getLogger("torch.utils.cpp_extension")
            level = log.level
            log.setLevel(logging.ERROR)
            try:
                out = marked(*args)
            finally:
                log.setLevel(level)
            _COMPILE_STATE[key] = marked
            return out

        _COMPILE_STATE[key] = first_call
    return _COMPILE_STATE[key]


def failed(err: Exception, what: str, stacklevel: int = 3) -> None:
    """Record that compiling failed (every later call runs eagerly) and warn once, naming ``what``."""
    _COMPILE_STATE["failed"] = repr(err)
    warnings.warn(f"torch.compile of {what} failed ({type(err).__name__}: {err}); "
                  "running it eagerly from now on (same results, slower)", RuntimeWarning, stacklevel=stacklevel + 1)
