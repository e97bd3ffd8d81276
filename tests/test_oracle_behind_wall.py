"""benchmarks/oracle_behind_wall.py: its argument checks (the solves themselves take minutes and
are measured in docs/benchmark.md, "The limit behind the filter's wall")."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("casadi")

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "oracle_behind_wall.py"


def _main():
    spec = importlib.util.spec_from_file_location("oracle_behind_wall", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--scenario", "nope"], ["unknown scenario 'nope'", "safety_hw"]),
        (["--wall", "0.2"], ["--wall must lie in (0, 0.19]", "0.2"]),
        (["--wall", "0"], ["--wall must lie in (0, 0.19]"]),
    ],
)
def test_bad_arguments_are_named_before_any_solve(argv, words, capsys):
    with pytest.raises(SystemExit) as exc:
        _main()(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err
