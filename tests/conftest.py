"""Shared fixtures. Real Cornell data is read from ``../shared/cornell`` beside the project root
(or ``$DLSR_CORNELL``); tests that need it skip cleanly when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from dlsr_torch._linalg import onednn_available

# the fast detector's coder runs eagerly in the test suite, whatever the caller's environment
# (torch.compile would compile once per process and coder, seconds each);
# tests/detection/test_scorer.py checks the compiled path
os.environ["DLSR_COMPILE"] = "0"

PROJECT_ROOT = Path(__file__).resolve().parents[1]

#: for tests of the oneDNN float32 product backend (dlsr_torch._linalg)
needs_onednn = pytest.mark.skipif(not onednn_available(), reason="torch build without oneDNN")


def cornell_path() -> Path:
    return Path(os.environ.get("DLSR_CORNELL", PROJECT_ROOT.parent / "shared" / "cornell"))


@pytest.fixture(scope="session")
def cornell_root() -> Path:
    root = cornell_path()
    if not (root / "01").is_dir():
        pytest.skip(f"real Cornell subset not found at {root}")
    return root


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """A small synthetic dataset in the Cornell layout (10 images, tiff depth), made once."""
    from dlsr_torch.data import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "cornell", n_images=10, seed=3, depth_format="tiff")


def pytest_collection_finish(session) -> None:
    """Queue the notebook runs the selected tests need (:mod:`tests._notebook_runs`), so they
    execute in the background while the rest of the suite runs."""
    if session.config.option.collectonly:
        return
    wanted = []
    for item in session.items:
        runs_of = getattr(getattr(item, "module", None), "notebook_runs_of", None)
        if runs_of is not None:
            wanted += runs_of(item)
    if wanted:
        from tests import _notebook_runs

        _notebook_runs.start(wanted)


def pytest_sessionfinish(session, exitstatus) -> None:  # noqa: ARG001
    from tests import _notebook_runs

    _notebook_runs.stop()
