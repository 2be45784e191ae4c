"""Run small dense linear algebra (eigh, solve, lstsq) on one thread.

On the 2-core CPU builds this library targets, torch's multi-threaded LAPACK calls on small
matrices are pathologically slow whenever the cores are shared: a 288 x 288 ``eigh`` (the ZCA of
6x6x8 patches) took 3.4 s on 2 threads against 12 ms on one, a 1000 x 1000 one 15 s against
0.18 s (torch 2.14.1, measured 2026-12-14 with other processes on the cores). These problems
are far too small to gain from threads, so they run single-threaded.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["single_threaded"]


@contextlib.contextmanager
def single_threaded():
    """Context in which torch uses one intra-op thread; the previous count is restored."""
    previous = torch.get_num_threads()
    if previous == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
