"""Agent presets (agents/presets.py): files of data, read strictly, named in every error."""

from __future__ import annotations

import pytest

import agents
from agents.presets import agent_classes, load_preset
from ballbeam_env.params import ConfigError


@pytest.fixture
def preset_dir(tmp_path, monkeypatch):
    (tmp_path / "agents").mkdir()
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(tmp_path))
    return tmp_path / "agents"


def test_every_shipped_preset_names_a_registered_class():
    kinds = agent_classes()
    for name in agents.available():
        assert load_preset(name)["agent"] in kinds, name


def test_bad_preset_files_are_clear_errors(preset_dir):
    (preset_dir / "twice.yaml").write_text("agent: zero\nagent: lqr\n")
    (preset_dir / "extra.yaml").write_text("agent: zero\ncolour: blue\n")
    (preset_dir / "nokind.yaml").write_text("params: {}\n")
    (preset_dir / "badkind.yaml").write_text("agent: nonesuch\n")
    (preset_dir / "badfield.yaml").write_text("agent: zero\nparams: {gain: 2}\n")
    with pytest.raises(ConfigError, match=r"twice.yaml.*duplicate key 'agent'"):
        agents.make("twice")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\] in .*extra.yaml"):
        agents.make("extra")
    with pytest.raises(ConfigError, match="nokind.yaml: a preset must be a mapping with an 'agent' key"):
        agents.make("nokind")
    with pytest.raises(ConfigError, match="names agent class 'nonesuch'"):
        agents.make("badkind")
    with pytest.raises(
        ConfigError, match=r"unknown key\(s\) \['gain'\] in the parameters of agent 'badfield'"
    ):
        agents.make("badfield")
    with pytest.raises(ConfigError, match="unknown agent 'missing'"):
        agents.make("missing")


def test_preset_config_validates_the_parameters_without_building_the_agent(preset_dir, monkeypatch):
    from agents.base import registered
    from agents.presets import preset_config

    (preset_dir / "mine.yaml").write_text("agent: pid_lqr\nparams: {kp1: 2.5}\n")
    (preset_dir / "low.yaml").write_text("agent: pid_lqr\nparams: {kp1: -5}\n")
    (preset_dir / "typo.yaml").write_text("agent: pid_lqr\nparams: {kp1: 1, bogus: 1}\n")
    cls, cfg_cls = registered()["pid_lqr"]
    monkeypatch.setattr(cls, "__init__", lambda *a, **k: pytest.fail("preset_config built the agent"))
    preset, got_cls, cfg = preset_config("mine", kp2=4.0)
    assert preset["params"] == {"kp1": 2.5} and got_cls is cls
    assert isinstance(cfg, cfg_cls) and (cfg.kp1, cfg.kp2) == (2.5, 4.0)
    with pytest.raises(ConfigError, match=r"kp1 = -5 is out of range"):
        preset_config("low")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['bogus'\] in the parameters of agent 'typo'"):
        preset_config("typo")
