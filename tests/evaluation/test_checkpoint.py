import json

import pytest

from dlsr_torch.errors import ConfigError
from dlsr_torch.evaluation._checkpoint import resume_folds, write_checkpoint


def test_resume_folds_with_a_key_older_checkpoints_lack(tmp_path):
    path = tmp_path / "cv.json"
    write_checkpoint(path, {"seed": 0, "folds": {"0": {"accuracy": 0.5}}})  # written before "mining" existed
    state = {"seed": 0, "mining": 0, "folds": {}}
    assert resume_folds(path, state, ("seed", "mining"), defaults={"mining": 0}) == {"0": {"accuracy": 0.5}}
    with pytest.raises(ConfigError, match="mining differ"):
        resume_folds(path, {**state, "mining": 3}, ("seed", "mining"), defaults={"mining": 0})
    with pytest.raises(ConfigError, match="mining differ"):  # no default: a missing key is a mismatch
        resume_folds(path, state, ("seed", "mining"))
    assert resume_folds(tmp_path / "none.json", state, ("seed",)) == {}
    assert not (tmp_path / "cv.json.tmp").exists() and json.loads(path.read_text())["seed"] == 0
