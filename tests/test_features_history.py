"""agents.features: the history features (memory per env, reset at episode starts), the residual's
deadband, their descriptions (old ones load unchanged) and their config checks."""

from __future__ import annotations

import numpy as np
import pytest

from agents.features import FeatureHistory, HistorySpec, PolicyInterface
from ballbeam_env.config import ObservationSpec
from ballbeam_env.params import ConfigError
from ballbeam_train.config import FeatureSettings, ResidualSettings

OBS = ObservationSpec("estimate", 1.0, 10)


def iface(**kw) -> PolicyInterface:
    return PolicyInterface(obs=OBS, u_max=10.0, preview_stride=2, residual_scale=1.0, **kw)


def brute_force(x: np.ndarray, starts: np.ndarray, lag: int, tc: float) -> tuple[np.ndarray, np.ndarray]:
    """x(t) - x(t - lag) and lp(t) - x(t) of one env's signal, written out step by step."""
    d_lag, d_lp = np.zeros_like(x), np.zeros_like(x)
    t0, lp = 0, 0.0
    for t in range(len(x)):
        if starts[t]:
            t0, lp = t, x[t]
        lp = lp + (x[t] - lp) / tc
        d_lag[t] = x[t] - x[max(t - lag, t0)]
        d_lp[t] = lp - x[t]
    return d_lag, d_lp


def test_history_matches_its_definition_per_env_and_resets_at_starts():
    rng = np.random.default_rng(0)
    T, n = 80, 3
    x = rng.normal(size=(T, n, 1))
    starts = np.zeros((T, n), bool)
    starts[0] = True
    starts[37, 1] = True  # env 1 starts a new episode mid-way; the others go on
    spec = HistorySpec(("z",), lags=(3,), lowpass=(4.0,))
    h = FeatureHistory(spec, n)
    out = np.array([h.step(x[t], starts[t]) for t in range(T)])  # (T, n, 2)
    for i in range(n):
        d_lag, d_lp = brute_force(x[:, i, 0], starts[:, i], 3, 4.0)
        np.testing.assert_allclose(out[:, i, 0], d_lag, atol=1e-12)
        np.testing.assert_allclose(out[:, i, 1], d_lp, atol=1e-12)
    assert np.all(out[0] == 0.0) and np.all(out[37, 1] == 0.0) and np.any(out[37, 0] != 0.0)


def test_features_append_the_history_of_the_named_signals():
    pi = iface(history=HistorySpec(("error", "u_agent"), lags=(1,)))
    assert pi.size == iface().size + 2
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(2, 2, OBS.size))
    u = np.array([[0.8, 0.0], [0.0, -0.9]])
    h = pi.new_history(2)
    f0 = pi.features(obs[0], u[0], h, np.array([True, True]))
    f1 = pi.features(obs[1], u[1], h, np.array([False, False]))
    np.testing.assert_array_equal(f0[:, :-2], iface().features(obs[0], u[0]))  # the old features first
    assert np.all(f0[:, -2:] == 0.0)
    s = OBS.n_state
    err = obs[:, :, 0] - obs[:, :, s]
    np.testing.assert_allclose(f1[:, -2], err[1] - err[0], rtol=1e-6)
    np.testing.assert_allclose(f1[:, -1], (u[1] - u[0]) / 10.0, rtol=1e-6)
    with pytest.raises(ValueError, match="needs its FeatureHistory"):
        pi.features(obs[0], u[0])


def test_deadband_sends_zero_below_it_only():
    pi = iface(residual_deadband=0.45)
    u = pi.volts(np.array([[-0.4], [0.0], [0.1], [0.0]]), np.array([0.8, 0.3, 0.5, -3.0]))
    np.testing.assert_allclose(u, [0.0, 0.0, 0.6, -3.0])
    np.testing.assert_allclose(iface().volts(np.array([[0.0]]), np.array([0.3])), [0.3])


def test_descriptions_round_trip_and_old_ones_load_unchanged():
    new = iface(history=HistorySpec(("z", "u_prev"), lags=(2, 10), lowpass=(5.0,)), residual_deadband=0.45)
    assert PolicyInterface.from_description(new.describe()) == new
    old = iface()
    desc = old.describe()
    assert "history" not in desc and "residual_deadband" not in desc  # an old layout describes as before
    assert PolicyInterface.from_description(desc) == old
    assert old.new_history(3) is None


@pytest.mark.parametrize(
    "history, message",
    [
        ({"signals": ["z"], "lags": [0]}, "lags: 0 must be an integer in [1, 1000]"),
        ({"signals": ["z"], "lags": [1001]}, "lags: 1001 must be an integer in [1, 1000]"),
        ({"signals": ["z"], "lags": [2.5]}, "lags: 2.5 must be an integer"),
        ({"signals": ["z"], "lowpass": [0.5]}, "lowpass: 0.5 must be a number in [1, 10000]"),
        ({"signals": ["speed"], "lags": [1]}, "unknown signal 'speed'"),
        ({"signals": [], "lags": [1]}, "at least one signal"),
        ({"signals": ["z"]}, "needs lags or lowpass"),
        ({"signals": ["z", "z"], "lags": [1]}, "names a signal twice"),
        ({"signals": ["z"], "lags": [1], "window": 3}, "unknown key(s) ['window']"),
        ({"signals": "z", "lags": [1]}, "signals must be a list"),
    ],
)
def test_bad_history_settings_are_rejected_naming_the_key(history, message):
    with pytest.raises(ConfigError) as exc:
        FeatureSettings.from_mapping({"history": history})
    assert message in str(exc.value) and "ballbeam.features.history" in str(exc.value)


@pytest.mark.parametrize("value", [-0.1, 5.5, "wide"])
def test_bad_deadband_is_rejected_naming_the_key(value):
    with pytest.raises(ConfigError, match="ballbeam.residual.deadband"):
        ResidualSettings.from_mapping({"agent": "preview_vc_hw", "deadband": value})


def test_interface_refuses_what_has_no_meaning():
    with pytest.raises(ValueError, match="residual_deadband is for residual policies"):
        PolicyInterface(obs=OBS, residual_deadband=0.4)
    with pytest.raises(ValueError, match="'u_agent' is for residual policies"):
        PolicyInterface(obs=OBS, history=HistorySpec(("u_agent",), lags=(1,)))
    with pytest.raises(ValueError, match="residual_deadband"):
        iface(residual_deadband=10.0)


def test_bad_acts_on_is_rejected_naming_the_key():
    with pytest.raises(
        ConfigError, match=r"ballbeam.residual.acts_on = 'torque'; allowed: \['voltage', 'command'\]"
    ):
        ResidualSettings.from_mapping({"agent": "preview_vc_hw", "acts_on": "torque"})


def test_old_configs_and_models_are_unchanged():
    """The new options are written only when set: the shipped ARS config keeps the digest its
    model was trained under, and the shipped model's interface has none of them."""
    pytest.importorskip("stable_baselines3")
    import json
    from pathlib import Path

    from ballbeam_train.ars import load_ars_config

    repo = Path(__file__).resolve().parent.parent
    shipped = repo / "pretrained" / "ars_vc_hw"
    if not (shipped / "run.json").is_file():
        pytest.skip("pretrained/ars_vc_hw is not there")
    rec = json.loads((shipped / "run.json").read_text())
    assert load_ars_config(repo / "configs" / "ars_vc_hw.yaml").digest() == rec["config_digest"]
    pi = PolicyInterface.from_description(rec["interface"])
    assert pi.history is None and pi.residual_deadband == 0.0 and pi.residual_on == "voltage"
    assert pi.describe() == rec["interface"]
