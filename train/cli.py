"""``python -m train fit --config configs/recognition/<learner>_<coder>.yaml``: LightningCLI entry.

The resolved config is written by LightningCLI's ``SaveConfigCallback`` to ``<log_dir>/config.yaml``,
the fitted model by :class:`train.module.DLSRRecognitionModule` to ``<log_dir>/model/``.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch.cli import LightningCLI

from train.datamodule import CornellDataModule
from train.module import DLSRRecognitionModule

__all__ = ["main"]


def main(args: list[str] | dict[str, Any] | None = None, run: bool = True) -> LightningCLI:
    """Build (and with ``run=True`` run) the CLI; ``args`` replaces ``sys.argv[1:]`` (tests)."""
    return LightningCLI(
        DLSRRecognitionModule,
        CornellDataModule,
        save_config_kwargs={"overwrite": True},
        args=args,
        run=run,
    )
