"""What the research notebooks (``notebooks/*.ipynb``) share: where the project and the real
Cornell data are, and whether to run on the small setting.

Environment:
    DLSR_NOTEBOOK_SMALL: ``1`` (or ``true``, ``yes``) shrinks every notebook to a setting that
        runs in seconds (what CI executes, ``tests/test_notebooks.py``).
    DLSR_CORNELL: the Cornell root (default ``../shared/cornell`` beside the project root, as
        for the tests); without it the notebooks' Cornell cells print a note and skip.
    DLSR_NOTEBOOK_OUT: where notebooks write data, models and results (default: a fresh
        temporary folder on the small setting, ``runs/notebooks/`` of the project otherwise).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

__all__ = ["SMALL_ENV", "NotebookSetting", "notebook_setting", "project_root", "find_cornell", "show"]

SMALL_ENV = "DLSR_NOTEBOOK_SMALL"
T = TypeVar("T")


def project_root() -> Path:
    """The folder holding ``pyproject.toml`` and ``dlsr_torch/`` of the imported library (a
    source checkout), or the working directory when the library is installed elsewhere."""
    here = Path(__file__).resolve().parents[2]
    return here if (here / "pyproject.toml").is_file() else Path.cwd()


def find_cornell(root: str | os.PathLike | None = None) -> Path | None:
    """The Cornell root: ``root``, else ``$DLSR_CORNELL``, else ``<project>/../shared/cornell``;
    None when that folder holds no ``pcdXXXXr.png`` (directly or in its subfolders)."""
    if root is None:
        root = os.environ.get("DLSR_CORNELL") or project_root().parent / "shared" / "cornell"
    path = Path(root)
    if not path.is_dir():
        return None
    folders = [path, *(p for p in path.iterdir() if p.is_dir())]
    return path if any(next(f.glob("pcd[0-9][0-9][0-9][0-9]r.png"), None) for f in folders) else None


@dataclass
class NotebookSetting:
    """The setting a notebook runs on.

    Attributes:
        small: the CI-sized setting (``$DLSR_NOTEBOOK_SMALL``).
        root: the project root.
        cornell: the real Cornell root, or None (the Cornell cells skip).
        out: the folder for data, models and results.
    """

    small: bool
    root: Path
    cornell: Path | None
    out: Path

    def pick(self, small: T, full: T) -> T:
        """``small`` on the small setting, ``full`` otherwise."""
        return small if self.small else full

    def skip_cornell(self, what: str = "this part") -> bool:
        """True (with a printed note) when there is no Cornell data, so a cell can return early."""
        if self.cornell is None:
            print(f"note: {what} needs the real Cornell data, not found at {os.environ.get('DLSR_CORNELL') or self.root.parent / 'shared' / 'cornell'}"
                  " (set DLSR_CORNELL or place the dataset at ../shared/cornell); skipped.")
            return True
        return False

    def cornell_dataset(self, what: str = "this part"):
        """The :class:`~dlsr_torch.data.CornellDataset` of :attr:`cornell`, or None (with the note
        of :meth:`skip_cornell`)."""
        if self.skip_cornell(what):
            return None
        from dlsr_torch.data import CornellDataset

        return CornellDataset(self.cornell)

    def __str__(self) -> str:
        return (f"setting: {'small (CI)' if self.small else 'full'}; project {self.root}; "
                f"Cornell {self.cornell or 'absent (Cornell cells skip)'}; output in {self.out}")


def notebook_setting(name: str = "notebook") -> NotebookSetting:
    """The setting from the environment (see the module docstring); ``name`` names the output
    subfolder. Prints it, so an executed notebook records what it ran on."""
    small = os.environ.get(SMALL_ENV, "").strip().lower() in ("1", "true", "yes", "on")
    root = project_root()
    out_env = os.environ.get("DLSR_NOTEBOOK_OUT")
    if out_env:
        out = Path(out_env) / name
    elif small:
        out = Path(tempfile.mkdtemp(prefix=f"dlsr_{name}_"))
    else:
        out = root / "runs" / "notebooks" / name
    out.mkdir(parents=True, exist_ok=True)
    setting = NotebookSetting(small=small, root=root, cornell=find_cornell(), out=out)
    print(setting)
    return setting


def show(picture) -> None:
    """Display an ``(H, W, 3)`` uint8 RGB picture (a numpy array) in a notebook, as a PNG."""
    from IPython.display import Image, display

    from dlsr_torch.viz.draw import encode_png

    display(Image(encode_png(picture)))
