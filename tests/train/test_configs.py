"""Every recognition config loads through LightningCLI and through PipelineConfig.from_yaml."""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("lightning")

from dlsr_torch.coding.natural import LEARNER_NAMES  # noqa: E402
from dlsr_torch.pipeline import PipelineConfig  # noqa: E402
from train.cli import main  # noqa: E402
from lightning.pytorch.callbacks import ModelCheckpoint  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "recognition"
LEARNERS = ("odl0", "odl1", "gsvq", "nkm", "rp", "r")
CODERS = ("lars", "mlars", "omp", "momp", "st", "n")
TABLE1 = [f"{l}_{c}" for l in LEARNERS for c in CODERS]


def test_one_config_per_table1_cell():
    assert set(LEARNERS) == set(LEARNER_NAMES)
    names = {p.stem for p in CONFIGS.glob("*.yaml")}
    assert names == set(TABLE1) | {"tiny"}


@pytest.mark.parametrize("name", TABLE1)
def test_config_reads_as_pipeline_config(name):
    path = CONFIGS / f"{name}.yaml"
    cfg = PipelineConfig.from_yaml(path)
    learner, coder = name.split("_")
    assert (cfg.learner, cfg.coder) == (learner, coder)
    assert (cfg.n_components, cfg.patch_size, cfg.crop_size, cfg.n_channels) == (300, 6, 24, 8)
    # not the paper's: each patch standardized on its own (BENCHMARKS.md, Table 1 with and without it)
    assert (cfg.patch_norm, cfg.patch_norm_eps) == ("standardize", 0.1)
    doc = yaml.safe_load(path.read_text())
    assert "crop_size" not in doc["data"]  # linked to model.crop_size by the CLI
    assert doc["trainer"]["max_epochs"] == 4
    assert path.read_text().startswith("# Trottier et al. 2017 (WACV), Table 1")


@pytest.fixture(autouse=True)
def _no_pytest_argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["python -m train"])


@pytest.fixture(scope="module")
def cli_parser():
    """The parser of ``python -m train`` without a subcommand (built once: building costs ~1 s)."""
    return main(["--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", "."], run=False).parser


@pytest.mark.parametrize("name", TABLE1 + ["tiny"])
def test_config_parses_and_prints_in_lightning_cli(name, cli_parser, tmp_path):
    """What ``python -m train fit --config <file> --print_config`` does: parse, dump, and (for
    ``fit``) instantiate model, data module and trainer."""
    path = CONFIGS / f"{name}.yaml"
    cfg = cli_parser.parse_args(["--config", str(path), "--data.data_dir", str(tmp_path)])
    printed = yaml.safe_load(cli_parser.dump(cfg))
    assert printed["model"]["learner"] == PipelineConfig.from_yaml(path).learner
    init = cli_parser.instantiate_classes(cfg)
    assert init.model.config == PipelineConfig.from_yaml(path)
    assert init.data.data_dir == str(tmp_path)
    assert init.data.crop_size == init.model.config.crop_size  # linked
    assert init.trainer.max_epochs == init.model.n_epochs
    (ckpt,) = [c for c in init.trainer.callbacks if isinstance(c, ModelCheckpoint)]
    assert ckpt.save_last and ckpt._every_n_epochs == 1
    # last.ckpt at every epoch end (Lightning 2.6 writes it only after an epoch's own checkpoint:
    # with save_top_k 0, only when the run ends; tests/train/test_module.py runs this setting)
    assert ckpt.save_top_k >= 1 and ckpt.monitor is None and ckpt._save_on_train_epoch_end is True


def test_print_config_of_the_fit_subcommand():
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(CONFIGS / "nkm_n.yaml"), "--print_config"])
    assert exc.value.code in (0, None)
    printed = yaml.safe_load(out.getvalue())
    assert printed["model"]["learner"] == "nkm" and printed["model"]["n_components"] == 300
    assert printed["data"]["data_dir"] == "../shared/cornell"


def test_ddp_options_are_accepted(tmp_path):
    cli = main(
        [
            "--config", str(CONFIGS / "tiny.yaml"),
            "--data.data_dir", str(tmp_path),
            "--trainer.strategy", "ddp",
            "--trainer.devices", "2",
            "--trainer.logger.init_args.save_dir", str(tmp_path),
        ],
        run=False,
    )
    assert type(cli.trainer.strategy).__name__ == "DDPStrategy"
    assert cli.trainer.num_devices == 2


def test_random_negatives_link_model_and_data(tmp_path):
    cli = main(["--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", str(tmp_path), "--model.random_negatives", "7",
                "--trainer.logger.init_args.save_dir", str(tmp_path)], run=False)
    assert cli.model.config.random_negatives == 7 and cli.datamodule.random_negatives == 7
    cli = main(["--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", str(tmp_path), "--model.rotated_negatives", "2",
                "--trainer.logger.init_args.save_dir", str(tmp_path)], run=False)
    assert cli.model.config.rotated_negatives == 2 and cli.datamodule.rotated_negatives == 2
    cli = main(["--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", str(tmp_path), "--model.augment", "[turn, mirror]",
                "--trainer.logger.init_args.save_dir", str(tmp_path)], run=False)
    assert cli.model.config.augment == ["turn", "mirror"] and cli.datamodule.augment == ["turn", "mirror"]


def test_crop_size_links_model_and_data(tmp_path):
    cli = main(["--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", str(tmp_path), "--model.crop_size", "16",
                "--trainer.logger.init_args.save_dir", str(tmp_path)], run=False)
    assert cli.model.config.crop_size == 16 and cli.datamodule.crop_size == 16
    # the data side is not a separate option any more: one S, set under model
    with pytest.raises(SystemExit):
        main(["--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", str(tmp_path), "--data.crop_size", "16",
              "--trainer.logger.init_args.save_dir", str(tmp_path)], run=False)


def test_library_errors_end_python_m_train_with_one_line(tmp_path):
    """``python -m train`` reports the library's errors as ``error: <message>`` with exit status 2
    (here: a data folder that does not exist), not as a traceback."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    missing = tmp_path / "nowhere"
    proc = subprocess.run([sys.executable, "-m", "train", "fit", "--config", str(CONFIGS / "tiny.yaml"), "--data.data_dir", str(missing),
                           "--trainer.logger", "false", "--trainer.enable_progress_bar", "false"],
                          cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and str(missing) in last and "Traceback" not in proc.stderr, proc.stderr


def test_spawned_ddp_processes_are_refused_before_they_hang():
    """ddp_spawn's children could not rebuild the module's tensors and the parent waited forever:
    the CLI refuses a spawning strategy (one device too: it still starts a child) and lets ddp through."""
    import lightning.pytorch as pl

    from dlsr_torch.errors import ConfigError
    from train.cli import _refuse_spawned_processes

    with pytest.raises(ConfigError, match="use --trainer.strategy ddp"):
        _refuse_spawned_processes(pl.Trainer(strategy="ddp_spawn", devices=2, accelerator="cpu", logger=False))
    with pytest.raises(ConfigError, match="start method 'spawn'"):
        _refuse_spawned_processes(pl.Trainer(strategy="ddp_spawn", devices=1, accelerator="cpu", logger=False))
    _refuse_spawned_processes(pl.Trainer(strategy="ddp", devices=2, accelerator="cpu", logger=False))
    _refuse_spawned_processes(pl.Trainer(strategy="ddp_fork", devices=2, accelerator="cpu", logger=False))  # forked: nothing pickled
    _refuse_spawned_processes(pl.Trainer(devices=1, accelerator="cpu", logger=False))
