"""The course score against a small hand-computed case."""

import math

import numpy as np
import pytest

from ballbeam_env.params import ScoreParams
from ballbeam_env.scoring import episode_cost


def test_hand_computed_case():
    # Five samples 0.5 s apart (T = 2 s). Sample 3 (t = 1.5 s) is unsafe in z.
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    z = np.array([0.0, 0.1, -0.1, 0.19, 0.0])
    zr = np.array([0.0, 0.0, 0.0, 0.1, 0.1])
    theta = np.zeros(5)
    u = np.array([1.0, 2.0, 0.0, -1.0, -1.0])
    c = episode_cost(t, z, zr, theta, u)
    # tracking: 1800 * (0 + .01 + .01 + .0081 + .01) * 0.5 / 2
    assert c["tracking"] == pytest.approx(1800 * 0.0381 * 0.25)
    assert c["energy"] == pytest.approx(5 * (1 + 4 + 0 + 1 + 1) * 0.25)
    assert c["safety"] == 10.0
    assert c["total"] == pytest.approx(c["tracking"] + c["energy"] + 10)


def test_safety_counts_only_after_one_second_and_at_the_thresholds():
    t = np.linspace(0, 2, 201)
    z = np.zeros(201)
    theta = np.zeros(201)
    z[50] = 0.3  # t = 0.5 s: not counted
    theta[100] = math.radians(61)  # t = 1.0 s: not counted (t > 1 s only)
    assert episode_cost(t, z, z, theta, z)["safety"] == 0.0
    theta[101] = math.radians(60)  # |theta| >= 60 deg at t = 1.01 s
    assert episode_cost(t, z, z, theta, z)["safety"] == 10.0


def test_weights_and_early_stop():
    t = np.linspace(0, 1, 11)
    c = episode_cost(
        t,
        np.full(11, 0.1),
        np.zeros(11),
        np.zeros(11),
        np.ones(11),
        ScoreParams(tracking=1.0, energy=2.0, safety=0.0),
        completed=False,
    )
    assert c["tracking"] == pytest.approx(0.01 * 11 * 0.1)
    assert c["energy"] == pytest.approx(2 * 11 * 0.1)
    assert c["total"] == math.inf
