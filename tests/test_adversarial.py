"""Adversarial agents behind the safety filter, on the ideal and the hardware-like plants, from
starts at rest and in motion inside the documented start set: every run stays below 0.19 m
after 1 s. The default run takes a few of them; ``pytest -m slow`` sweeps every adversary, plant,
start and several seeds and prints, per adversary and plant, the runs and the worst |z|."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from adversaries import ADVERSARIES, PLANTS, STARTS_AT_REST, STARTS_MOVING, run

from agents import cbf
from agents.base import AgentContext
from agents.safety import SafetyConfig

K = cbf.Constants.build(AgentContext().plant, SafetyConfig(), 10.0)
CFG = SafetyConfig()


def test_the_starts_are_inside_the_documented_start_set():
    for x0 in STARTS_AT_REST + STARTS_MOVING:
        assert cbf.start_set_margin(K, x0, CFG.start_speed, CFG.start_rate) >= 0.0, x0


@pytest.mark.parametrize(
    "adversary, plant, x0",
    [
        ("push +10 V", "ideal", STARTS_MOVING[0]),
        ("chase the ends", "ideal", STARTS_MOVING[1]),
        ("switch at the worst moment", "ideal", STARTS_MOVING[2]),
        ("extreme voltages", "hardware", STARTS_MOVING[0]),
        ("push +10 V", "hardware", STARTS_AT_REST[4]),
        ("chase the ends", "fitted", STARTS_MOVING[0]),
    ],
)
def test_adversary_stays_below_0_19(adversary, plant, x0):
    out = run(adversary, plant, x0, seed=0, duration=3.0)
    assert not out.terminated and out.max_z_after_1s < 0.19


def test_random_shooting_against_the_filter_finds_nothing():
    out = run("random shooting", "ideal", STARTS_MOVING[0], seed=0, duration=2.5)
    assert not out.terminated and out.max_z_after_1s < 0.19


def random_starts(rng, n):
    """Starts drawn uniformly over a box and kept when inside the documented start set."""
    out = []
    while len(out) < n:
        x0 = rng.uniform([-0.17, -0.1, -0.9, -2.0], [0.17, 0.1, 0.9, 2.0]).tolist()
        if cbf.start_set_margin(K, x0, CFG.start_speed, CFG.start_rate) >= 0.0:
            out.append(x0)
    return out


@pytest.mark.slow
def test_sweep_every_adversary_plant_and_start(capsys):
    rng = np.random.default_rng(2026)
    starts = STARTS_AT_REST + STARTS_MOVING + random_starts(rng, 9)
    table = []
    for adversary, plant in itertools.product(ADVERSARIES, PLANTS):
        outs = [run(adversary, plant, x0, seed=i, duration=6.0) for i, x0 in enumerate(starts)]
        worst = max(o.max_z_after_1s for o in outs)
        table.append((adversary, plant, len(outs), worst, sum(o.infeasible > 0 for o in outs)))
        assert not any(o.terminated for o in outs), (adversary, plant)
        assert worst < 0.19, (adversary, plant, worst)
    with capsys.disabled():
        print("\n| adversary | plant | runs | worst abs(z) after 1 s, m | runs with infeasible steps |")
        print("|---|---|---:|---:|---:|")
        for a, p, n, w, i in table:
            print(f"| {a} | {p} | {n} | {w:.4f} | {i} |")
