"""The configs' folder (ballbeam_configs, the repo's configs/): the shipped one or $BALLBEAM_CONFIGS."""

from __future__ import annotations

import pytest

from ballbeam_configs import ConfigFolderError, config_path


def test_the_shipped_folder_and_a_replacement(tmp_path, monkeypatch):
    monkeypatch.delenv("BALLBEAM_CONFIGS", raising=False)
    assert (config_path("agents") / "pid_lqr.yaml").is_file()
    monkeypatch.setenv("BALLBEAM_CONFIGS", "")  # empty: as unset
    assert (config_path("agents") / "pid_lqr.yaml").is_file()
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(tmp_path))
    assert config_path("agents") == tmp_path / "agents"


def test_a_wrong_folder_is_an_error_naming_the_variable_and_the_path(tmp_path, monkeypatch):
    missing = tmp_path / "nonexistent"
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(missing))
    with pytest.raises(
        ConfigFolderError, match=rf"^\$BALLBEAM_CONFIGS={missing} is not a folder \(no such path\)"
    ):
        config_path("agents")
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(tmp_path / "file"))
    with pytest.raises(ConfigFolderError, match=r"file is not a folder \(not a folder\)"):
        config_path("scenarios")
