"""The fast one-state paths of the agents and the safety filter give the numbers of their array
(batch) paths: the filter in plain floats against the filter in NumPy, FL's output terms in floats
against the batch-shaped ones, the precomputed servo-angle limit against the general interval, and
the observation checks that skip temporary arrays."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import agents
from agents import cbf
from agents.base import AgentContext
from agents.common import ServoAngleLimit, servo_angle_interval
from agents.feedback_linearization import model_constants, output_derivatives, output_terms
from agents.safety import SafetyConfig, SafetyFilter, _safe_input, position_cascade
from ballbeam_env import dynamics

CTX = AgentContext()
SPEC = CTX.obs
SCALAR = dynamics.ops_for(0.0)


class ListPolicy:
    """A foreign policy that returns preset voltages, one per row."""

    def __init__(self, u):
        self.u = np.asarray(u, dtype=np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        if obs.ndim == 1:
            return self.u[:1].copy(), state
        return self.u[: obs.shape[0]].reshape(-1, 1).copy(), state


def random_states(rng, n, wide):
    """States near the operating range, or far outside it (infeasible and |theta| > 90 deg)."""
    if wide:
        lo, hi = [-0.3, -2.0, -2.5, -30.0], [0.3, 2.0, 2.5, 30.0]
    else:
        lo, hi = [-0.2, -0.5, -1.0, -12.0], [0.2, 0.5, 1.0, 12.0]
    x = rng.uniform(lo, hi, size=(n, 4))
    x[: n // 50, 2] = rng.choice([math.pi / 2, -math.pi / 2], n // 50)  # the input gain ~ 0
    return x


def assert_close(a, b, rtol=1e-12):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-300)
    assert np.all((a == b) | (np.abs(a - b) <= rtol * scale)), float(np.max(np.abs(a - b) / scale))


@pytest.mark.parametrize("wide", [False, True])
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"z_max": 0.12, "rates": [1.0, 2.0, 5.0, 20.0], "theta_rates": [5.0, 30.0], "rate_max": 4.0},
        # A margin D (0.6 m/s^2) the walls 5 cm away cannot both absorb: the two position rows
        # conflict by a few volts wherever cos(theta) > 0 (the filter splits the difference).
        {"z_max": 0.05, "rate_max": 30.0},
    ],
)
def test_filter_scalar_path_equals_array_path(wide, options):
    f = SafetyFilter(ListPolicy([0.0]), CTX, **options)
    rng = np.random.default_rng(11 if wide else 12)
    n = 4000
    x = random_states(rng, n, wide)
    u_nom = rng.uniform(-CTX.u_max, CTX.u_max, n)
    u_nom[: n // 10] = rng.choice([-CTX.u_max, 0.0, CTX.u_max], n // 10)
    u_arr, feas_arr = f.safe_inputs(x, u_nom)
    one = [f.safe_input(x[i], float(u_nom[i])) for i in range(n)]
    assert_close([u for u, _ in one], u_arr)
    assert [ok for _, ok in one] == feas_arr.tolist()
    # Both paths reach every branch: untouched, corrected, infeasible.
    moved = np.abs(u_arr - u_nom) > 1e-6
    assert moved.any() and (~moved).any()
    if wide:
        assert (~feas_arr).any()


def test_filter_paths_agree_when_the_input_gain_vanishes():
    # lg = a cos(theta) K / tau is never exactly 0 for a valid plant; force it (and K / tau) to 0
    # to compare the paths on the rows that do not involve u at all.
    k = cbf.Constants.build(CTX.plant, SafetyConfig(), CTX.u_max)._replace(K=0.0, k_tau=0.0)
    rng = np.random.default_rng(13)
    x = random_states(rng, 500, wide=True)
    u_nom = rng.uniform(-CTX.u_max, CTX.u_max, 500)
    u_arr, feas_arr = _safe_input(k, *x.T, u_nom, cbf.ARRAY)
    one = [_safe_input(k, *x[i].tolist(), float(u_nom[i]), cbf.SCALAR) for i in range(500)]
    assert_close([u for u, _ in one], u_arr)
    assert [ok for _, ok in one] == feas_arr.tolist()
    assert feas_arr.any() and (~feas_arr).any()


def test_filter_single_and_batch_predict_agree_and_count_the_same():
    rng = np.random.default_rng(3)
    n, steps = 16, 40
    u = rng.uniform(-12.0, 12.0, (steps, n))
    single = [SafetyFilter(ListPolicy([0.0]), CTX) for _ in range(n)]
    batch = SafetyFilter(ListPolicy(np.zeros(n)), CTX)
    for k in range(steps):
        obs = np.zeros((n, SPEC.size))
        obs[:, 0:4] = random_states(rng, n, wide=k % 2 == 1)
        batch.agent.u = u[k].astype(np.float32)
        a_batch, _ = batch.predict(obs)
        assert a_batch.shape == (n, 1) and a_batch.dtype == np.float32
        for i, f in enumerate(single):
            f.agent.u = u[k, i : i + 1].astype(np.float32)
            a, _ = f.predict(obs[i])
            assert a.shape == (1,)
            assert_close(a[0], a_batch[i, 0], rtol=1e-6)  # float32 actions
    for key in ("steps", "interventions", "infeasible"):
        assert batch.stats[key] == sum(f.stats[key] for f in single), key
    assert batch.stats["max_correction"] == pytest.approx(
        max(f.stats["max_correction"] for f in single), rel=1e-12
    )


def test_filter_batch_non_finite_rows_are_handled_row_by_row():
    n = 3
    f = SafetyFilter(ListPolicy([np.nan, 10.0, 10.0]), CTX)
    obs = np.zeros((n, SPEC.size))
    obs[:, 0:4] = [0.17, 0.1, 0.2, 0.0]
    obs[0, 0:4] = np.nan  # no earlier estimate: 0 V, nothing remembered (its NaN nominal ignored)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        a1, _ = f.predict(obs)
        obs[1, 1] = np.inf  # now with an earlier estimate: filtered against the prediction
        a2, _ = f.predict(obs)
    assert a1[0, 0] == 0.0 and np.isfinite(a1).all() and np.isfinite(a2).all()
    assert a2[1, 0] < 0.0  # braking against the wall from the model's prediction
    text = [str(w.message) for w in rec]
    assert sum("no state" in t for t in text) == 2  # row 0 at both steps
    assert sum("prediction from the last finite estimate" in t for t in text) == 1
    # The same row alone, through the one-state path.
    g = SafetyFilter(ListPolicy([10.0]), CTX)
    first = np.zeros(SPEC.size)
    first[0:4] = [0.17, 0.1, 0.2, 0.0]
    g.predict(first)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b, _ = g.predict(obs[1])
    assert b[0] == a2[1, 0]


def test_position_cascade_is_batch_shaped():
    rng = np.random.default_rng(5)
    x = random_states(rng, 50, wide=False)
    cfg = SafetyConfig()
    batch = position_cascade(x, CTX.plant, cfg)
    assert batch[0].shape == (50, 2) and batch[4].shape == (50, 2, 2)
    for i in range(50):
        for b, s in zip(batch, position_cascade(x[i], CTX.plant, cfg), strict=True):
            assert_close(b[i], s)


@pytest.mark.parametrize("better", [True, False])
def test_fl_output_terms_in_floats_equal_the_batch(better):
    rng = np.random.default_rng(6)
    x = random_states(rng, 2000, wide=True)
    sm = rng.choice([-0.15, -0.1, 0.0, 0.1, 0.15], 2000)
    _, _, *batch = output_derivatives(x, CTX.plant, better, sm)
    k = model_constants(CTX.plant, better)
    one = np.array([output_terms(*x[i].tolist(), float(sm[i]), k, SCALAR) for i in range(2000)])
    for j in range(4):
        assert_close(one[:, j], batch[j])


def test_servo_angle_limit_equals_the_interval():
    rng = np.random.default_rng(7)
    for theta_max, rates in ((math.radians(56.0), (20.0, 20.0)), (0.5, (3.0, 40.0))):
        limit = ServoAngleLimit(CTX.plant, theta_max, rates)
        for th, w in rng.uniform([-1.5, -20.0], [1.5, 20.0], size=(2000, 2)):
            assert limit(th, w) == servo_angle_interval(th, w, CTX.plant, theta_max, rates)


def test_servo_angle_limit_clips_into_the_interval():
    rng = np.random.default_rng(8)
    limit = ServoAngleLimit(CTX.plant, math.radians(56.0))
    for th, w, u in rng.uniform([-1.5, -20.0, -12.0], [1.5, 20.0, 12.0], size=(2000, 3)):
        lo, hi = limit(th, w)
        got = limit.clip(u, th, w)
        assert got == min(max(u, lo), hi)
        assert (lo <= got <= hi) or (lo > hi and got == hi)
    assert math.isnan(limit.clip(math.nan, 0.0, 0.0))


@pytest.mark.parametrize("name", ["pid_lqr", "fl_hw", "lqr", "preview_lqr_hw"])
def test_every_non_finite_entry_is_caught_and_large_finite_ones_pass(name):
    agent = agents.make(name, safety=False)
    base = np.zeros(SPEC.size)
    base[SPEC.time] = 1.0
    for i in range(SPEC.size):
        for bad in (np.nan, np.inf, -np.inf):
            obs = base.copy()
            obs[i] = bad
            with warnings.catch_warnings(record=True) as rec:
                warnings.simplefilter("always")
                a, _ = agent.predict(obs)
            assert a[0] == 0.0 and any("non-finite observation" in str(w.message) for w in rec), (i, bad)
    # Finite entries whose sum overflows are finite: no warning (the check falls back to NumPy).
    obs = base.copy()
    obs[SPEC.preview] = 1e308
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        agent.predict(obs)
    assert not any("non-finite observation" in str(w.message) for w in rec)
