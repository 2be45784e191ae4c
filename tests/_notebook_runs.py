"""The notebook executions of :mod:`tests.test_notebooks`, run in the background.

A notebook run spends 7-14 s in a kernel on one thread (``OMP_NUM_THREADS=1``), while the
pytest process that waits for it does nothing; the rest of the suite is mostly one busy core
too. So :func:`start` (called by ``tests/conftest.py`` when collection ends) queues every run
the selected notebook tests need, and a single worker executes them one after the other on the
core the rest of the suite leaves idle. Each test then takes its run's result with
:func:`result`, waiting if it is not done yet; a run no test asked for at collection time (a
test called some other way) is started when asked. :func:`stop` (at the end of the session)
cancels what has not started and kills what is running, kernel included.

A run is one notebook executed top to bottom in a fresh kernel, in a subprocess of this module
(``python -m tests._notebook_runs NOTEBOOK OUT``), with the environment of its kind:

* ``"small"``: ``DLSR_NOTEBOOK_SMALL=1``, the Cornell data wherever the suite finds it;
* ``"no_cornell"``: the same with ``DLSR_CORNELL`` naming a folder that does not exist.

Each run writes into a folder of its own (``DLSR_NOTEBOOK_OUT``), under one temporary folder
removed by :func:`stop`. A cell that raises ends the run with the cell's traceback on stderr,
and :func:`result` fails the test with it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = PROJECT_ROOT / "notebooks"
CELL_TIMEOUT_S = 300  # a hung cell fails instead of stalling CI
#: what a missing Cornell folder is called in the "no_cornell" runs (the notebooks print it)
NO_CORNELL = "no_cornell_here"
KINDS = ("small", "no_cornell")

_lock = threading.Lock()
_runs: dict[tuple[str, str], Future] = {}
_procs: set[subprocess.Popen] = set()
_state: dict = {"pool": None, "tmp": None, "stopped": False}


def _env(kind: str, out: Path) -> dict:
    env = dict(os.environ)
    env.update({
        "DLSR_NOTEBOOK_SMALL": "1",
        "DLSR_NOTEBOOK_OUT": str(out),
        "OMP_NUM_THREADS": "1",  # the kernel shares 2 cores with pytest's own process
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
    })
    if kind == "no_cornell":
        env["DLSR_CORNELL"] = str(out / NO_CORNELL)
    return env


def _execute(kind: str, stem: str) -> tuple[int, Path, str]:
    """Run one notebook in a subprocess; returns its exit code, the executed notebook's path and
    its stderr."""
    out = Path(_state["tmp"]) / f"{kind}-{stem}"
    out.mkdir(parents=True, exist_ok=True)
    executed = out / f"{stem}.executed.ipynb"
    cmd = [sys.executable, "-m", "tests._notebook_runs", str(NOTEBOOK_DIR / f"{stem}.ipynb"), str(executed)]
    # a session of its own, so that stop() can kill the kernel the run started with it
    proc = subprocess.Popen(cmd, cwd=PROJECT_ROOT, env=_env(kind, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    with _lock:
        _procs.add(proc)
    try:
        _, err = proc.communicate()
    finally:
        with _lock:
            _procs.discard(proc)
    return proc.returncode, executed, err


def _submit(kind: str, stem: str) -> Future:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    with _lock:
        if _state["stopped"]:
            raise RuntimeError("the notebook runs were stopped (the session is ending)")
        if (kind, stem) not in _runs:
            if _state["pool"] is None:
                _state["tmp"] = tempfile.mkdtemp(prefix="dlsr_notebooks_")
                _state["pool"] = ThreadPoolExecutor(max_workers=1, thread_name_prefix="notebook-run")
            _runs[(kind, stem)] = _state["pool"].submit(_execute, kind, stem)
        return _runs[(kind, stem)]


def start(runs) -> None:
    """Queue the runs ``(kind, stem)``, in order (each once)."""
    for kind, stem in runs:
        _submit(kind, stem)


def result(kind: str, stem: str):
    """The executed notebook (``nbformat`` node) of run ``(kind, stem)``, waiting for it (and
    starting it, when it was not queued); fails the calling test with the run's stderr (the
    failing cell's traceback) when the run did not finish cleanly."""
    import nbformat
    import pytest

    code, executed, err = _submit(kind, stem).result()
    if code != 0:
        pytest.fail(f"notebook {stem} ({kind} run) failed (exit {code}):\n{err}", pytrace=False)
    return nbformat.read(executed, as_version=4)


def stop() -> None:
    """Cancel the queued runs, kill the running one with its kernel, remove the runs' folder."""
    with _lock:
        _state["stopped"] = True
        pool, procs = _state["pool"], list(_procs)
    if pool is None:
        return
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    pool.shutdown(wait=True)
    shutil.rmtree(_state["tmp"], ignore_errors=True)


def _main(notebook: str, executed: str) -> int:
    """Execute ``notebook`` top to bottom in a fresh kernel, its working directory
    ``notebooks/`` as in Jupyter; write it, outputs included, to ``executed``."""
    import nbclient
    import nbformat
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(notebook, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    try:
        client.execute()
    except CellExecutionError as exc:
        print(exc, file=sys.stderr)
        return 1
    nbformat.write(nb, executed)
    return 0


if __name__ == "__main__":
    sys.exit(_main(*sys.argv[1:3]))
