"""Property-based tests (Hypothesis) over what users hand the project: env keyword arguments,
actions, scenario YAML and evaluate's command line.

Each input either works, with the value it was given (no silent coercion), or raises the
project's documented error type with a message: :class:`~ballbeam_env.params.ConfigError` for
configuration (env kwargs, scenarios), :class:`~agents.actions.ActionError` for actions, an exit
code of :data:`ballbeam_eval.cli.EXIT_CODES` and no traceback for the command line. Example
counts are small so that the default suite stays fast; ``--hypothesis-seed`` and a larger
``max_examples`` explore further.
"""

from __future__ import annotations

import contextlib
import io
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from agents.actions import ActionError  # noqa: E402
from agents.rollout import BadAction, run_episode  # noqa: E402
from ballbeam_env.config import EnvConfig  # noqa: E402
from ballbeam_env.params import ConfigError  # noqa: E402
from ballbeam_eval import cli  # noqa: E402
from ballbeam_eval.scenarios import ScenarioError, parse_scenario  # noqa: E402

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---------------------------------------------------------------------------- values of any kind
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**12), max_value=10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)


# ---------------------------------------------------------------------------- actions
def _expected_voltage(action) -> float | None:
    """The voltage an action stands for, or None if it is not one finite real number."""
    if action is None or isinstance(action, (bool, np.bool_, str, bytes)):
        return None
    try:
        a = np.asarray(action)
    except (TypeError, ValueError):
        return None
    if a.dtype.kind not in "fiu" or a.size != 1 or a.ndim > 2:
        return None
    u = float(a.reshape(()))
    return u if math.isfinite(u) else None


def _array(value: float, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # NaN cast to an integer dtype
        return np.full(shape, value).astype(dtype)


actions = st.one_of(
    scalars,
    st.lists(st.one_of(st.floats(), st.integers(-5, 5), st.booleans(), st.none()), max_size=3),
    st.lists(st.lists(st.floats(-10, 10), min_size=1, max_size=2), min_size=1, max_size=2),
    st.builds(
        lambda v, dtype, shape: _array(v, dtype, shape),
        st.floats(allow_nan=True, allow_infinity=True, width=32),
        st.sampled_from(["float32", "float64", "int64", "bool", "object", "U3"]),
        st.sampled_from([(), (1,), (1, 1), (3,), (0,), (2, 1)]),
    ),
)


class _Once:
    """An agent that returns ``action`` at its first step."""

    def __init__(self, action):
        self.action = action

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.action, state


@pytest.fixture(scope="module")
def env():
    import gymnasium as gym

    import ballbeam_env  # noqa: F401

    e = gym.make("BallBeam-v0", duration=0.01, disable_env_checker=True)  # one step
    yield e
    e.close()


@FAST
@given(action=actions)
def test_an_action_is_one_finite_voltage_or_an_action_error(env, action):
    expected = _expected_voltage(action)
    try:
        with np.errstate(all="ignore"):
            ep = run_episode(_Once(action), env, seed=0)
    except BadAction as exc:
        assert isinstance(exc, ActionError) and exc.step == 0 and str(exc)
        assert expected is None, f"{action!r} is a voltage but was refused: {exc}"
        return
    assert expected is not None, f"{action!r} was applied as {ep.u[0]!r}"
    u_max = env.unwrapped.config.limits.u_max
    assert ep.u[0] == pytest.approx(
        min(max(expected, -u_max), u_max), rel=1e-6
    )  # the given value (saturated)


# ---------------------------------------------------------------------------- env kwargs
env_kwargs = st.fixed_dictionaries(
    {},
    optional={
        "duration": st.one_of(st.floats(-1, 200), st.integers(-2, 200), values),
        "dt": st.one_of(st.sampled_from([0.01, 0.02, 0.005, 0.0, -0.01, 0.013]), values),
        "x0": st.one_of(st.lists(st.floats(-1, 1), min_size=3, max_size=5), values),
        "reference": st.one_of(st.sampled_from(["sine", "square", "random", "tester", "junk", ""]), values),
        "plant": st.one_of(st.sampled_from(["ideal", "friction", "other"]), values),
        "substeps": st.one_of(st.integers(-1, 12), values),
        "observation": st.one_of(st.sampled_from(["estimate", "measurement", "state", "x"]), values),
        "limits": st.one_of(st.fixed_dictionaries({}, optional={"u_max": st.floats(-1, 20)}), values),
        "amplitude": st.one_of(st.floats(-1, 1), values),
        "colour": values,
    },
)


@FAST
@given(kwargs=env_kwargs)
def test_env_kwargs_work_as_given_or_raise_config_error(kwargs):
    try:
        cfg = EnvConfig.from_kwargs(**kwargs)
    except ConfigError as exc:
        assert str(exc)
        return
    assert "colour" not in kwargs  # unknown keys are never accepted
    if "duration" in kwargs:
        assert cfg.duration == kwargs["duration"]
    if "dt" in kwargs:
        assert cfg.dt == kwargs["dt"]
    if "x0" in kwargs:
        # x0=None means "the default start" (the course's), like leaving the key out
        expected = EnvConfig().x0 if kwargs["x0"] is None else kwargs["x0"]
        assert tuple(cfg.x0) == tuple(expected)


# ---------------------------------------------------------------------------- scenario YAML
scenario_docs = st.fixed_dictionaries(
    {},
    optional={
        "reference": st.one_of(st.sampled_from(["sine", "tester", "nope"]), values),
        "duration": st.one_of(st.floats(0, 100), values),
        "x0": st.one_of(
            st.lists(st.one_of(st.floats(-1, 1), st.just("-55 deg")), min_size=4, max_size=4), values
        ),
        "seeds": st.one_of(
            st.lists(st.integers(-1, 2**33), max_size=4), st.sampled_from(["0-3", "1,1,2", "x"]), values
        ),
        "tags": values,
        "order": values,
        "description": values,
        "hardware": st.one_of(st.fixed_dictionaries({}, optional={"z_std": st.floats(-1, 2)}), values),
        "unknown_key": values,
    },
)


@FAST
@given(doc=scenario_docs, raw=st.booleans(), garbage=st.binary(max_size=30))
def test_scenario_yaml_parses_as_written_or_raises_scenario_error(doc, raw, garbage):
    text = yaml.safe_dump(doc, allow_unicode=True).encode() if not raw else garbage
    try:
        s = parse_scenario(text, "prop", "prop.yaml")
    except ScenarioError as exc:
        assert isinstance(exc, ConfigError) and str(exc).strip()
        return
    data = yaml.safe_load(text.decode("utf-8-sig"))
    assert isinstance(data, dict) and "reference" in data and "unknown_key" not in data
    if "duration" in data:
        assert s.duration == data["duration"]
    if isinstance(data.get("seeds"), list):
        assert s.seeds == tuple(dict.fromkeys(data["seeds"]))


# ---------------------------------------------------------------------------- evaluate's command line
flags = st.lists(
    st.one_of(
        st.tuples(st.just("--jobs"), st.sampled_from(["0", "-1", "-2", "x", "1.5", ""])),
        st.tuples(st.just("--duration"), st.sampled_from(["0.05", "0", "-1", "nan", "inf", "0.015", "abc"])),
        st.tuples(st.just("--seeds"), st.sampled_from(["0", "0-1", "1,1", "5-2", "-1", "0-4294967295", "a"])),
        st.tuples(st.just("--scenarios"), st.sampled_from(["sine", "nope", "course/x.yaml", ""])),
        st.tuples(
            st.just("--agents"), st.sampled_from(["zero", "nobody", "ppo:", "ppo:/nonexistent", "x:y"])
        ),
        st.tuples(st.just("--safety-filter"), st.sampled_from(["on", "off", "maybe"])),
        st.tuples(st.just("--backend"), st.sampled_from(["sim", "rig", "junk"])),
        st.tuples(st.just("--rig"), st.sampled_from(["emulator,u_maxx=1", "usb", "emulator,x"])),
        st.tuples(st.sampled_from(["--animate", "--no-plots", "--bogus", "--no-trajectories"])),
    ),
    max_size=4,
)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(args=flags)
def test_any_command_line_gives_a_documented_exit_code_and_no_traceback(args):
    argv = [a for pair in args for a in pair]
    defaults = {"--agents": ["zero"], "--scenarios": ["sine"], "--duration": ["0.05"], "--jobs": ["0"]}
    for flag, value in defaults.items():
        if flag not in argv:
            argv += [flag, *value]
    with tempfile.TemporaryDirectory() as tmp:
        argv += ["--db", str(Path(tmp) / "lb.sqlite"), "--no-progress", "--no-oracle", "--no-plots"]
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(argv)
    assert code in cli.EXIT_CODES, (argv, code, err.getvalue())
    assert "Traceback" not in err.getvalue(), argv
    if code == 2:
        assert "error" in err.getvalue(), (argv, err.getvalue())
