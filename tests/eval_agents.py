"""Small agents for the evaluate.py tests, loaded through ``--agents path/to/eval_agents.py:NAME``.

They follow the agent protocol (``predict(obs, state, episode_start, deterministic)``, ``reset``)
and read only the observation and the :class:`agents.AgentContext`, like a user's own agent.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import numpy as np
from scipy.linalg import solve_continuous_are


class LQR:
    """LQR on the model linearised at the origin, tracking z_ref with the EKF estimate."""

    def __init__(self, ctx, q=(400.0, 10.0, 1.0, 0.01), r=1.0):
        p = ctx.plant
        a = np.zeros((4, 4))
        a[0, 1] = 1.0
        a[1, 2] = p.gain
        a[2, 3] = 1.0
        a[3, 3] = -1.0 / p.tau
        b = np.array([[0.0], [0.0], [0.0], [p.K / p.tau]])
        s = solve_continuous_are(a, b, np.diag(q), np.array([[r]]))
        self.k = (b.T @ s / r).reshape(4)
        self.spec = ctx.obs
        self.u_max = ctx.u_max
        self.steps = 0

    def reset(self):
        self.steps = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=float)
        x = obs[self.spec.state].copy()
        x[0] -= obs[self.spec.ref][0]
        self.steps += 1
        u = float(np.clip(-self.k @ x, -self.u_max, self.u_max))
        return np.array([u], dtype=np.float32), state


class Push(LQR):
    """Pushes the ball off the beam: every run stops early."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.array([3.0], dtype=np.float32), state


class Crash(LQR):
    """Raises after a few steps, like a buggy agent."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.steps += 1
        if self.steps > 5:
            raise RuntimeError("this agent is broken")
        return np.zeros(1, dtype=np.float32), state


class Interrupt(LQR):
    """Stands in for Ctrl-C: raises KeyboardInterrupt at its 50th step."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if self.steps >= 49:  # LQR.predict counts the steps
            raise KeyboardInterrupt
        return super().predict(observation, state, episode_start, deterministic)


class Die(LQR):
    """Kills its own process on its 10th step, like a crash in native code."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if self.steps >= 10:
            os._exit(3)
        return super().predict(observation, state, episode_start, deterministic)


class Bad(LQR):
    """Returns ``value`` from its 20th step on (the steps before are LQR's)."""

    value: object = None

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        action, state = super().predict(observation, state, episode_start, deterministic)
        return (self.value if self.steps > 20 else action), state


class Exits(LQR):
    """Calls ``sys.exit(0)`` on its 10th step."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if self.steps >= 10:
            sys.exit(0)
        return super().predict(observation, state, episode_start, deterministic)


class Signals(LQR):
    """Sends ``sig`` to its own process on its 20th step (Ctrl-C or SIGTERM in the middle of a run)."""

    sig = signal.SIGINT

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if self.steps == 20:
            os.kill(os.getpid(), self.sig)
        return super().predict(observation, state, episode_start, deterministic)


class Slow(LQR):
    """LQR taking 5 ms a step (a run of 1 s takes about half a second)."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        time.sleep(0.005)
        return super().predict(observation, state, episode_start, deterministic)


class Pid(LQR):
    """LQR telling the process it ran in (through ``stats``, which the run's record keeps)."""

    @property
    def stats(self):
        return {"pid": os.getpid()}


def _bad(value):
    def make(ctx):
        agent = Bad(ctx)
        agent.value = value
        return agent

    return make


nan_action = _bad(np.array([np.nan], dtype=np.float32))
inf_action = _bad(np.inf)
none_action = _bad(None)
string_action = _bad("1")
wide_action = _bad(np.zeros(3, dtype=np.float32))


def exits(ctx):
    return Exits(ctx)


def sigint(ctx):
    return Signals(ctx)


def sigterm(ctx):
    agent = Signals(ctx)
    agent.sig = signal.SIGTERM
    return agent


def sigkill(ctx):
    agent = Signals(ctx)
    agent.sig = signal.SIGKILL
    return agent


def sigsegv(ctx):  # a crash in native code, as the kernel reports it
    agent = Signals(ctx)
    agent.sig = signal.SIGSEGV
    return agent


def pid(ctx):
    return Pid(ctx)


def slow(ctx):
    return Slow(ctx)


def lqr(ctx):
    return LQR(ctx)


def push(ctx):
    return Push(ctx)


def crash(ctx):
    return Crash(ctx)


def push_behind_own_filter(ctx):
    """:class:`Push` behind a safety filter of its own, with its wall at 0.24 m (beyond the score's
    0.19 m): the evaluator must not wrap it in a second, default filter."""
    from agents.safety import SafetyFilter

    return SafetyFilter(Push(ctx), ctx, z_max=0.24)


def interrupt(ctx):
    return Interrupt(ctx)


def not_an_agent(ctx):
    return object()


def die(ctx):
    return Die(ctx)
