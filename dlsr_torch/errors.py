"""Exceptions and warnings raised at dlsr_torch's public boundaries.

Every error names the argument (or file and line), what was expected, what came, and a hint.
Inner kernels do not re-check: the public function that calls them checks once.
"""

from __future__ import annotations

import math
import numbers
import os
from typing import Any, Sequence

import torch

__all__ = [
    "DLSRError",
    "ShapeError",
    "DTypeError",
    "DeviceError",
    "DataFormatError",
    "NotFittedError",
    "ConfigError",
    "DLSRWarning",
    "DataWarning",
    "DroppedRectangleWarning",
    "NumericalError",
    "NumericalWarning",
    "check_shape",
    "check_config_number",
    "check_seed",
    "check_float",
    "check_same_device",
    "check_sample",
    "resolve_device",
]


class DLSRError(Exception):
    """Base class of dlsr_torch's own exceptions."""


class ShapeError(DLSRError, ValueError):
    """A tensor has the wrong number of dimensions or the wrong size along one of them."""


class DTypeError(DLSRError, TypeError):
    """A tensor has a dtype the kernel does not accept (numeric kernels take float32/float64)."""


class DeviceError(DLSRError, ValueError):
    """Tensors that must live together are on different devices, or a device that cannot be used."""


class DataFormatError(DLSRError, ValueError):
    """A data file is missing, unreadable or malformed. The message names the file (and line)."""

    def __init__(self, message: str, path: str | os.PathLike | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{os.fspath(path)}"
            if line is not None:
                where += f", line {line}"
            where += ": "
        super().__init__(where + message)
        self.path = None if path is None else os.fspath(path)
        self.line = line


class NotFittedError(DLSRError, RuntimeError):
    """A learner or transform was used before ``fit``."""


class ConfigError(DLSRError, ValueError):
    """A configuration value is unknown or out of range."""


class NumericalError(DLSRError, ValueError):
    """A computation gave values that cannot be used, such as NaN scores to rank."""


class DLSRWarning(UserWarning):
    """Base class of dlsr_torch's warnings."""


class DataWarning(DLSRWarning):
    """Files of a dataset were skipped or read as empty (a missing label file, files without an
    RGB image); the message counts and names them."""


class DroppedRectangleWarning(DLSRWarning):
    """Rectangles were skipped (NaN corners, not a rectangle); the message counts them."""


class NumericalWarning(DLSRWarning):
    """Numerical degeneracy: dead atoms re-drawn, dependent atoms, no convergence; with counts."""


def check_config_number(name: str, v: Any, *, positive: bool = True) -> None:
    """Raise a ConfigError unless ``v`` is a finite int or float (not a bool: YAML's ``true`` is
    one to Python) that is ``> 0`` (``positive``) or ``>= 0``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (v <= 0 if positive else v < 0):
        raise ConfigError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")


def check_finite(t: torch.Tensor, name: str, hint: str = "") -> None:
    """Raise a ValueError naming ``name`` and counting its NaN / inf entries when it has any (one
    reduction when it has none). ``hint``: what to do instead, appended to the message."""
    if t.numel() and not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name} has {bad} NaN/inf entries of {t.numel()}" + (f"; {hint}" if hint else ""))


def check_seed(v: Any, name: str = "seed", *, sequence: bool = False) -> None:
    """Raise a ConfigError naming ``name`` unless ``v`` is an integer seed in ``[0, 2**63)``
    (NumPy integers included), or with ``sequence`` a non-empty list or tuple of them (what
    ``numpy.random.default_rng`` also takes)."""
    items = list(v) if sequence and isinstance(v, (list, tuple)) else [v]
    if not items or any(isinstance(x, bool) or not isinstance(x, numbers.Integral) or not 0 <= x < 2**63 for x in items):
        raise ConfigError(f"{name} must be an integer >= 0{' (or a sequence of them)' if sequence else ''}, got {v!r}")


def check_shape(x: torch.Tensor, name: str, shape: Sequence[int | str | None]) -> None:
    """Check ``x.shape`` against ``shape``; ``None`` or a symbol string matches any size.

    Symbol strings that repeat must have equal sizes (``("N", "P")`` against ``("K", "P")`` is
    checked by the caller). Raises:
        ShapeError: naming ``name``, the expected and the actual shape.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    pretty = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if x.dim() != len(shape):
        raise ShapeError(f"{name} must have shape {pretty}, got {tuple(x.shape)} ({x.dim()} dims instead of {len(shape)})")
    seen: dict[str, int] = {}
    for axis, (want, got) in enumerate(zip(shape, x.shape)):
        if want is None:
            continue
        if isinstance(want, str):
            if want in seen and seen[want] != got:
                raise ShapeError(f"{name} must have shape {pretty}, got {tuple(x.shape)}: axis {axis} ({want}) is {got}, expected {seen[want]}")
            seen[want] = got
        elif got != want:
            raise ShapeError(f"{name} must have shape {pretty}, got {tuple(x.shape)}: axis {axis} is {got}, expected {want}")


def check_float(*named: tuple[str, torch.Tensor]) -> torch.dtype:
    """Check that every tensor is float32 or float64, all of one dtype; return that dtype.

    Raises:
        DTypeError: naming the offending argument and its dtype.
    """
    dtype = None
    for name, t in named:
        if t.dtype not in (torch.float32, torch.float64):
            raise DTypeError(f"{name} must be float32 or float64, got {t.dtype}; convert with {name}.float() or .double()")
        if dtype is None:
            dtype = t.dtype
        elif t.dtype != dtype:
            raise DTypeError(f"{name} has dtype {t.dtype} but {named[0][0]} has {dtype}; pass tensors of one dtype")
    return dtype  # type: ignore[return-value]


def check_same_device(*named: tuple[str, torch.Tensor]) -> torch.device:
    """Check that every tensor is on one device; return it.

    Raises:
        DeviceError: naming both arguments and their devices.
    """
    first_name, first = named[0]
    for name, t in named[1:]:
        if t.device != first.device:
            raise DeviceError(f"{name} is on {t.device} but {first_name} is on {first.device}; move them to one device")
    return first.device


def resolve_device(device: "str | torch.device", name: str = "device") -> torch.device:
    """The :class:`torch.device` ``device`` names, checked by allocating an empty tensor there.

    Raises:
        DeviceError: the string is not a device torch knows (``"gpu"``), or the device cannot be
            used here (``"cuda"`` without a CUDA GPU or a CUDA build of torch, ``"cuda:3"``
            beside one GPU), naming it and what torch said.
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise DeviceError(f"{name} {device!r} is not a device torch knows; name one such as cpu, cuda, cuda:1 or mps") from None
    try:
        torch.empty(0, device=dev)
    except (RuntimeError, AssertionError) as exc:
        why = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(". ")[0][:200]  # torch's first sentence
        hint = " (torch.cuda.is_available() is False here)" if dev.type == "cuda" and not torch.cuda.is_available() else ""
        raise DeviceError(f"{name} {str(dev)!r} cannot be used{hint}: {why}") from None
    return dev


def check_sample(sample: Any, name: str = "sample") -> None:
    """Check that ``sample`` has the RGB-D fields ``rgb``, ``depth`` and ``depth_mask`` (a
    :class:`dlsr_torch.data.GraspSample`), raising a TypeError that names the missing ones."""
    missing = [f for f in ("rgb", "depth", "depth_mask") if not hasattr(sample, f)]
    if missing:
        raise TypeError(
            f"{name} must be an RGB-D sample with rgb, depth and depth_mask (a dlsr_torch.data.GraspSample, e.g. "
            f"CornellDataset(...)[i]); {type(sample).__name__} has no {', '.join(missing)}"
        )
