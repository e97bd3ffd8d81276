"""Messages of a damaged learned-agent folder: the file named once, the missing entry named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

import agents  # noqa: E402
from agents.features import LayoutError, Normalizer  # noqa: E402
from agents.learned import ModelFileError  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "pretrained" / "ppo"


def test_normalizer_names_the_missing_entry():
    with pytest.raises(LayoutError, match=r"^N\.json: malformed normalisation statistics: no 'var' entry$"):
        Normalizer.from_dict({"mean": [0.0]}, 1, "N.json")


def test_a_normalisation_file_without_var_names_the_file_once(tmp_path):
    folder = tmp_path / "model"
    shutil.copytree(SHIPPED, folder)
    norm = folder / "normalization.json"
    data = json.loads(norm.read_text())
    del data["var"]
    norm.write_text(json.dumps(data))
    with pytest.raises(ModelFileError) as info:
        agents.load(folder)
    message = str(info.value)
    assert message.count("normalization.json") == 1, message
    assert "no 'var' entry" in message
