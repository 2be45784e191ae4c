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
