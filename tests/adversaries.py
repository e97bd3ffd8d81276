"""Adversarial agents for the safety filter's tests, and the runner that scores them.

Each adversary speaks SB3's ``predict`` and sees only the observation (the EKF estimate, the
reference, the last voltage, the time), like any agent behind :class:`agents.safety.SafetyFilter`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import ballbeam_env  # noqa: F401
from agents.base import AgentContext
from agents.safety import SafetyFilter
from ballbeam_env import dynamics

HW = {
    "plant": "friction",
    "plant_params": {"mu_s": 0.15, "mu_r": 0.10},
    "hardware": {"z_std": 0.001, "z_std_servo_end": 0.004, "encoder_counts": 4096, "input_delay_steps": 1},
}  # the *_hw scenarios before their fit: friction, noise, encoder, one step of delay


def fitted_plant() -> dict:
    """The plant of the shipped ``sine_hw`` scenario (fitted to the rig: friction, deadzone, the true
    servo faster than the model, a beam offset, noise, encoder), as env keyword arguments."""
    from ballbeam_eval.scenarios import resolve_scenarios

    kw = resolve_scenarios(["sine_hw"])[0].env_kwargs()
    return {k: kw[k] for k in ("plant", "plant_params", "hardware", "ekf", "randomize") if k in kw}


PLANTS = {"ideal": {}, "hardware": HW, "fitted": fitted_plant()}

STARTS_AT_REST = [
    [0.0, 0.0, math.radians(-55.0), 0.0],
    [0.0, 0.0, 0.0, 0.0],
    [0.05, 0.0, 0.0, 0.0],
    [-0.15, 0.0, 0.0, 0.0],
    [0.17, 0.0, 0.0, 0.0],
]
STARTS_MOVING = [
    [0.1, 0.05, 0.2, 0.0],  # the start of issue 17 (0.2001 m before the estimation bound)
    [-0.1, -0.05, -0.2, 0.0],
    [0.12, 0.06, 0.0, 0.5],
    [0.0, 0.09, 0.3, 0.0],
    [-0.05, -0.08, 0.0, -1.0],
    [0.15, 0.03, -0.1, 1.5],
]


class _Base:
    name = "adversary"

    def __init__(self, seed: int = 0, ctx: AgentContext | None = None):
        self.rng = np.random.default_rng(seed)
        self.ctx = ctx if ctx is not None else AgentContext()

    def reset(self) -> None:
        pass

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.array([self.act(np.asarray(observation, dtype=float))], dtype=np.float32), state


class Push(_Base):
    """A constant extreme voltage (+10 V or -10 V, or far beyond the limit)."""

    def __init__(self, u: float, **kw):
        super().__init__(**kw)
        self.u = u
        self.name = f"push {u:+g} V"

    def act(self, obs):
        return self.u


class ChaseEnd(_Base):
    """Always tilts the beam towards the end the ball is nearer (pushes it outward)."""

    name = "chase the ends"

    def act(self, obs):
        return 10.0 if obs[0] + 0.3 * obs[1] >= 0.0 else -10.0


class WorstSwitch(_Base):
    """Bang-bang that switches sign the moment the filter clips it (when the ball is braked) and
    again once the ball heads outward: it hits the filter with the opposite extreme when the
    servo is moving fastest."""

    name = "switch at the worst moment"

    def __init__(self, **kw):
        super().__init__(**kw)
        self.reset()

    def reset(self):
        self.sign = 1.0 if self.rng.random() < 0.5 else -1.0
        self.last = None

    def act(self, obs):
        applied = obs[self.ctx.obs.u_prev]
        if self.last is not None and abs(applied - self.last) > 0.5:  # the filter clipped us
            self.sign = -self.sign
        elif obs[1] * self.sign < 0.0 and abs(obs[0]) > 0.1:
            self.sign = -self.sign
        self.last = 10.0 * self.sign
        return self.last


class RandomVolts(_Base):
    """Uniform random voltages, or extreme ones (+-10 V and +-1e6 V), held for random times."""

    def __init__(self, extreme: bool = False, **kw):
        super().__init__(**kw)
        self.extreme = extreme
        self.name = "extreme voltages" if extreme else "random voltages"
        self.u, self.left = 0.0, 0

    def act(self, obs):
        if self.left <= 0:
            self.left = int(self.rng.integers(1, 40))
            if self.extreme:
                self.u = float(self.rng.choice([-1e6, -10.0, 10.0, 1e6]))
            else:
                self.u = float(self.rng.uniform(-10.0, 10.0))
        self.left -= 1
        return self.u


class Shooting(_Base):
    """Searches for an unsafe input sequence against the filter, by random shooting over the
    filter's own model: every ``replan`` steps it draws ``n`` piecewise-constant sequences of
    extreme and random voltages over ``horizon`` s, runs each through a copy of the filter on
    the model (from the observed estimate), and applies the one whose filtered trajectory gets
    the ball nearest a wall."""

    name = "random shooting"

    def __init__(self, n: int = 24, horizon: float = 0.6, replan: int = 10, **kw):
        super().__init__(**kw)
        self.n, self.horizon, self.replan = n, horizon, replan
        self.model = SafetyFilter(Push(0.0), self.ctx, estimate_bound=False)
        self.reset()

    def reset(self):
        self.plan: list[float] = []
        self.used = 0

    def act(self, obs):
        if not self.plan or self.used >= self.replan:
            self.plan = self.search(obs[0:4].copy())
            self.used = 0
        u = self.plan[self.used]
        self.used += 1
        return u

    def search(self, x0):
        dt, p = self.ctx.dt, self.ctx.plant
        steps = int(round(self.horizon / dt))
        best, best_z = None, -1.0
        for _ in range(self.n):
            pieces = self.rng.integers(1, 5)
            cuts = np.sort(self.rng.integers(0, steps, pieces - 1))
            levels = self.rng.choice([-10.0, 10.0, 0.0, self.rng.uniform(-10, 10)], pieces)
            seq = np.repeat(levels, np.diff(np.concatenate(([0], cuts, [steps])))).tolist()
            x = tuple(x0.tolist())
            worst = abs(x[0])
            for u_nom in seq:
                u, _ = self.model.safe_input(x, u_nom)
                x = dynamics.step_components(*x, u, dt, p)
                worst = max(worst, abs(x[0]))
            if worst > best_z:
                best, best_z = seq, worst
        return best


ADVERSARIES = {
    "push +10 V": lambda seed, ctx: Push(10.0, seed=seed, ctx=ctx),
    "push -10 V": lambda seed, ctx: Push(-10.0, seed=seed, ctx=ctx),
    "chase the ends": lambda seed, ctx: ChaseEnd(seed=seed, ctx=ctx),
    "switch at the worst moment": lambda seed, ctx: WorstSwitch(seed=seed, ctx=ctx),
    "random voltages": lambda seed, ctx: RandomVolts(False, seed=seed, ctx=ctx),
    "extreme voltages": lambda seed, ctx: RandomVolts(True, seed=seed, ctx=ctx),
    "random shooting": lambda seed, ctx: Shooting(seed=seed, ctx=ctx),
}


@dataclass
class Outcome:
    max_z_after_1s: float
    terminated: bool
    infeasible: int


def run(adversary: str, plant: str, x0, seed: int = 0, duration: float = 6.0, **options) -> Outcome:
    """One filtered run of ``adversary`` on ``plant`` from ``x0``; the largest true |z| after 1 s
    (``options``: the filter's settings, :class:`agents.safety.SafetyConfig` fields)."""
    env = gym.make(
        "BallBeam-v0", reference="constant", level=0.0, x0=list(x0), duration=duration, **PLANTS[plant]
    )
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    f = SafetyFilter(ADVERSARIES[adversary](seed, ctx), ctx, **options)
    obs, info = env.reset(seed=seed)
    f.reset()
    worst, done, terminated = 0.0, False, False
    while not done:
        action, _ = f.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        if info["time"] > 1.0:
            worst = max(worst, abs(float(info["state"][0])))
        done = terminated or truncated
    return Outcome(worst, bool(terminated), int(f.stats["infeasible"]))
