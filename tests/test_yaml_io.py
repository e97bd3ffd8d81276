"""ballbeam_env.yaml_io: the strict reader of every config, preset and scenario file."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import yaml

from ballbeam_env.params import ConfigError
from ballbeam_env.yaml_io import load_yaml

ROOT = Path(__file__).resolve().parent.parent
# a YAML 1.2 float with an exponent (the forms YAML 1.1 reads as strings among them)
EXP_FLOAT = re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)[eE][-+]?[0-9]+$")


@pytest.mark.parametrize(
    "text, value",
    [
        ("3e-4", 3e-4),
        ("1e-2", 1e-2),
        ("1e0", 1.0),
        ("1E+3", 1000.0),
        ("1.5e3", 1500.0),
        ("-2e5", -2e5),
        ("+.5e1", 5.0),
        ("1.e2", 100.0),
    ],
)
def test_yaml_1_2_floats_with_an_exponent_are_floats(text, value):
    got = load_yaml(f"x: {text}")["x"]
    assert type(got) is float and got == value


@pytest.mark.parametrize(
    "text",
    ["1", "09", "0o7", "0x1f", "1_000", "1.5", ".5", "3.0e-4", "1:30", "12:30:45.5", "-.inf", ".inf", ".Inf",
     ".nan", ".NaN", "inf", "nan", "NaN", "e5", "1e", "1e-", "1e2.5", "1 e2", "0e", "2001-12-14", "true",
     "yes", "~", "null", "lin_3e-4", "'1e-2'", '"3e-4"'],
)  # fmt: skip
def test_everything_else_resolves_as_safe_load_does(text):
    got, ref = load_yaml(f"x: {text}")["x"], yaml.safe_load(f"x: {text}")["x"]
    if isinstance(ref, float) and math.isnan(ref):
        assert isinstance(got, float) and math.isnan(got)
    else:
        assert got == ref and type(got) is type(ref), (text, got, ref)


def test_quoted_exponents_stay_strings_and_inf_nan_keep_their_meaning():
    data = load_yaml("a: '1e-2'\nb: .inf\nc: -.inf\nd: .nan\ne: inf\nf: [1e-2, 2]\n")
    assert data["a"] == "1e-2" and data["b"] == math.inf and data["c"] == -math.inf
    assert math.isnan(data["d"]) and data["e"] == "inf" and data["f"] == [0.01, 2]


def test_still_strict_duplicate_keys_and_python_tags():
    with pytest.raises(ConfigError, match="duplicate key 'a'"):
        load_yaml("a: 1e-2\na: 2\n", "t.yaml")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_yaml("a: !!python/object/apply:os.system ['true']\n", "t.yaml")


def _same(ours, theirs, changed: list[str]) -> bool:
    """``ours`` equals PyYAML's ``theirs`` but for strings of a YAML 1.2 float, read as that float
    (appended to ``changed``)."""
    if isinstance(theirs, str) and isinstance(ours, float) and EXP_FLOAT.match(theirs):
        changed.append(theirs)
        return ours == float(theirs)
    if isinstance(ours, float) and isinstance(theirs, float) and math.isnan(ours) and math.isnan(theirs):
        return True
    if isinstance(ours, dict) and isinstance(theirs, dict):
        return ours.keys() == theirs.keys() and all(_same(ours[k], theirs[k], changed) for k in ours)
    if isinstance(ours, list) and isinstance(theirs, list):
        return len(ours) == len(theirs) and all(
            _same(x, y, changed) for x, y in zip(ours, theirs, strict=True)
        )
    return type(ours) is type(theirs) and ours == theirs


def test_every_shipped_yaml_file_reads_as_safe_load_reads_it():
    """The shipped files: the same data as ``safe_load`` but the numbers PyYAML left as strings,
    which only the training configs hold (``n_timesteps: 2.0e6``; ``ballbeam_train.config`` read
    those strings as the same numbers, so the configs and their digests are unchanged)."""
    files = sorted(p for folder in ("configs", "pretrained") for p in (ROOT / folder).rglob("*.y*ml"))
    assert len(files) > 20
    changed: dict[str, list[str]] = {}
    for path in files:
        text = path.read_text()
        seen: list[str] = []
        assert _same(load_yaml(text, str(path)), yaml.safe_load(text), seen), path
        if seen:
            changed[path.relative_to(ROOT).as_posix()] = seen
    assert changed  # (the check above can fail: some shipped files do write 2.0e6)
    assert not [f for f in changed if f.startswith(("configs/agents/", "configs/scenarios/"))], changed
