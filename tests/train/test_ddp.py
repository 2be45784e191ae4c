"""A 2-process CPU (gloo) DDP run of ``python -m train fit`` on the tiny case (slow: every rank
crops the data and the processes share the machine's cores)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.distributed
def test_two_process_ddp_fit_saves_a_loadable_model(tmp_path):
    from dlsr_torch.data import write_synthetic_dataset
    from dlsr_torch.io import load_model

    data = write_synthetic_dataset(tmp_path / "cornell", n_images=8, seed=0, height=240, width=320)
    cmd = [
        sys.executable, "-m", "train", "fit", "--config", str(ROOT / "configs/recognition/tiny.yaml"),
        "--data.data_dir", str(data), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
        "--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu",
        "--trainer.enable_progress_bar", "false",
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    run = tmp_path / "runs" / "tiny" / "version_0"
    model = load_model(run / "model")
    assert model.is_fitted and model.config.n_components == 16
    assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert "val_accuracy" in (run / "metrics.csv").read_text()
