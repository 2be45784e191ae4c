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

    def before_fit(self) -> None:
        _refuse_spawned_processes(self.trainer)

    def before_validate(self) -> None:
        _refuse_spawned_processes(self.trainer)


def _refuse_spawned_processes(trainer) -> None:
    """``ddp_spawn`` sends the module and the data to the new processes by pickling; with torch 2.14
    the children fail to rebuild a tensor of the module
    ("unable to resize file <filename not specified> to the right size: Invalid argument (22)")
    and the parent then waits for them forever (2026-12-25, CPU, 1 and 2 devices). ``ddp`` starts each
    rank as a fresh ``python -m train`` and works, and so do the forked ranks of ``ddp_fork``
    (nothing is pickled): say so up front instead of hanging."""
    from dlsr_torch.errors import ConfigError

    method = getattr(trainer.strategy, "_start_method", "popen")
    if method == "spawn":  # with one device too: the launcher still starts a child process
        raise ConfigError(f"strategy {type(trainer.strategy).__name__} with start method {method!r} is not supported for these "
                          "runs (its child processes cannot rebuild the module's tensors and the run hangs); use "
                          "--trainer.strategy ddp, which starts each rank as its own process")


def main(args: list[str] | dict[str, Any] | None = None, run: bool = True) -> LightningCLI:
    """Build (and with ``run=True`` run) the CLI; ``args`` replaces ``sys.argv[1:]`` (tests)."""
    return DLSRCLI(
        DLSRRecognitionModule,
        CornellDataModule,
        save_config_kwargs={"overwrite": True},
        args=args,
        run=run,
    )
