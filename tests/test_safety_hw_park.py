"""benchmarks/safety_hw_park.py: its argument check, and a short run that draws its figure and
finds the rest estimate at work (the 40 s figure is docs/img/safety_hw_park.png)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "safety_hw_park.py"


def _module():
    spec = importlib.util.spec_from_file_location("safety_hw_park", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_duration_out_of_range_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        _module().main(["--duration", "0.5"])
    assert exc.value.code == 2 and "--duration must be within [1, 90] s" in capsys.readouterr().err


def test_it_draws_the_two_runs_and_the_rest_estimate_takes_the_parked_ball(tmp_path):
    mod = _module()
    out = tmp_path / "park.png"
    assert mod.main(["--duration", "1", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    parked = mod.run(seed=0, duration=12.0, rest=True)
    assert int(parked["at_rest"]) > 300  # parked from about 5.4 s
    assert float(abs(parked["u"][-300:]).max()) == 0.0  # and nothing sent after it
    assert int(mod.run(seed=0, duration=12.0, rest=False)["at_rest"]) == 0
