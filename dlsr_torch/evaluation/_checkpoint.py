"""Checkpoint files of resumable cross-validation runs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` as JSON atomically (a temporary file, then a rename), so an interrupted
    run never leaves a half-written checkpoint behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(path)


def resume_folds(path: Path | None, state: dict[str, Any], keys: tuple[str, ...], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """The finished folds recorded in the checkpoint at ``path`` (none if it does not exist).

    ``defaults``: the value a key had before it existed, for checkpoints written without it.
    Likewise a ``config`` (a :class:`~dlsr_torch.pipeline.PipelineConfig` dict) written before
    some pipeline option existed reads as having that option's default, since a new option's
    default keeps the behaviour from before it.

    Raises:
        ConfigError: the checkpoint was written by a run whose ``keys`` (config, split, folds,
            grid, seed, ...) differ from ``state``'s.
    """
    from dlsr_torch.errors import ConfigError

    if path is None or not path.is_file():
        return {}
    previous = json.loads(path.read_text())
    defaults = defaults or {}
    if "config" in keys and isinstance(previous.get("config"), dict):
        from dlsr_torch.pipeline import PipelineConfig

        base = PipelineConfig().to_dict()
        previous["config"] = {**{k: v for k, v in base.items() if k not in previous["config"]}, **previous["config"]}
    differ = [k for k in keys if previous.get(k, defaults.get(k)) != state[k]]
    if differ:
        raise ConfigError(f"checkpoint {path} belongs to another run ({', '.join(differ)} differ); remove it or pick another path")
    return previous["folds"]


def pending_folds(outer, done: dict[str, Any], stop_after: int | None = None):
    """``(k, train_images, test_images)`` of the outer folds not in ``done`` (a checkpoint's
    ``folds``), stopping after ``stop_after`` of them (to test resuming)."""
    computed = 0
    for k, (train_img, test_img) in enumerate(outer):
        if str(k) in done:
            continue
        if stop_after is not None and computed >= stop_after:
            return
        yield k, train_img, test_img
        computed += 1


def fold_bar(enabled: bool, total: int, done: int, desc: str):
    """A tqdm bar over outer folds that starts at the folds already done, or None."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc=desc, unit="fold")
