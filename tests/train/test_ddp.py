"""A 2-process CPU (gloo) DDP run of ``python -m train fit`` on the tiny case (slow: every rank
crops the data and the processes share the machine's cores)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


# ODL-0 with eta = 2 and a budget above every batch's patches: a rank's learner steps are as
# many as the rank with the fewest rows can fill (agreed by an all-reduce), where a count from the
# budget alone left ranks with empty steps (and the other rank waiting in the collective)
ODL_SMALL_STEPS = ["--model.learner", "odl0", "--model.coder", "omp", "--model.max_train_patches", "1000000",
                   "--model.learner_kwargs", "{batch_size: 64}"]


@pytest.mark.slow
@pytest.mark.distributed
@pytest.mark.parametrize("extra", [[], ODL_SMALL_STEPS], ids=["nkm", "odl0_steps_from_the_fewest_rows"])
def test_two_process_ddp_fit_saves_a_loadable_model(tmp_path, extra):
    from dlsr_torch.data import write_synthetic_dataset
    from dlsr_torch.io import load_model

    data = write_synthetic_dataset(tmp_path / "cornell", n_images=8, seed=0, height=240, width=320)
    cmd = [
        sys.executable, "-m", "train", "fit", "--config", str(ROOT / "configs/recognition/tiny.yaml"),
        "--data.data_dir", str(data), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
        "--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu",
        "--trainer.enable_progress_bar", "false", *extra,
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    run = tmp_path / "runs" / "tiny" / "version_0"
    model = load_model(run / "model")
    assert model.is_fitted and model.config.n_components == 16
    assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert "val_accuracy" in (run / "metrics.csv").read_text()
