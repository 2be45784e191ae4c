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


class DLSRCLI(LightningCLI):
    """LightningCLI with the options the model and the data must share linked."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("model.random_negatives", "data.random_negatives")
        parser.link_arguments("model.rotated_negatives", "data.rotated_negatives")
        parser.link_arguments("model.augment", "data.augment")
        # the crops must be cut at the model's S: one value, set under model:
        parser.link_arguments("model.crop_size", "data.crop_size")


def main(args: list[str] | dict[str, Any] | None = None, run: bool = True) -> LightningCLI:
    """Build (and with ``run=True`` run) the CLI; ``args`` replaces ``sys.argv[1:]`` (tests)."""
    return DLSRCLI(
        DLSRRecognitionModule,
        CornellDataModule,
        save_config_kwargs={"overwrite": True},
        args=args,
        run=run,
    )
