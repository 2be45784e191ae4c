"""The notebooks' shared setting: small or full, the project root, the Cornell data."""

from __future__ import annotations

import warnings
from pathlib import Path

from dlsr_torch.viz.notebook import SMALL_ENV, find_cornell, notebook_setting, project_root
from tests.conftest import PROJECT_ROOT


def test_project_root_is_this_checkout():
    assert project_root() == PROJECT_ROOT
    assert (project_root() / "pyproject.toml").is_file()


def test_find_cornell_needs_cornell_images(tmp_path, monkeypatch):
    monkeypatch.delenv("DLSR_CORNELL", raising=False)
    assert find_cornell(tmp_path / "absent") is None
    (tmp_path / "empty").mkdir()
    assert find_cornell(tmp_path / "empty") is None
    (tmp_path / "root" / "01").mkdir(parents=True)
    (tmp_path / "root" / "01" / "pcd0100r.png").write_bytes(b"")
    assert find_cornell(tmp_path / "root") == tmp_path / "root"
    (tmp_path / "flat").mkdir()
    (tmp_path / "flat" / "pcd0123r.png").write_bytes(b"")
    monkeypatch.setenv("DLSR_CORNELL", str(tmp_path / "flat"))
    assert find_cornell() == tmp_path / "flat"


def test_setting_from_the_environment(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(SMALL_ENV, "1")
    monkeypatch.setenv("DLSR_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("DLSR_CORNELL", str(tmp_path / "nowhere"))
    s = notebook_setting("nb")
    assert s.small and s.pick("a", "b") == "a" and s.out == tmp_path / "nb" and s.out.is_dir()
    assert s.cornell is None and s.root == PROJECT_ROOT
    assert "small (CI)" in capsys.readouterr().out
    assert s.skip_cornell("the Cornell cells") is True and s.cornell_dataset() is None
    note = capsys.readouterr().out
    assert "note: the Cornell cells needs the real Cornell data" in note and "nowhere" in note and "skipped" in note
    monkeypatch.setenv(SMALL_ENV, "0")
    full = notebook_setting("nb")
    assert not full.small and full.pick("a", "b") == "b"


def test_setting_reads_cornell_when_present(cornell_root, monkeypatch, tmp_path):
    monkeypatch.setenv("DLSR_CORNELL", str(cornell_root))
    monkeypatch.setenv("DLSR_NOTEBOOK_OUT", str(tmp_path))
    s = notebook_setting("nb")
    assert s.cornell == Path(cornell_root) and s.skip_cornell() is False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # dropped NaN rectangles are reported; not what this test checks
        assert len(s.cornell_dataset()) >= 1
