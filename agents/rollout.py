"""The episode loop: an agent in an env from reset to the end of the episode.

Every loop of the project runs through here: the evaluation runner (``ballbeam_eval.runner``),
the training's validation (``ballbeam_train.evaluation``) and the tests. :func:`run_episode` runs
one env, :func:`run_episodes` several in lockstep with one batched ``predict`` per step; both
step each env through an :class:`EpisodeRecorder`, so the action check, the samples and the
score's convention for the last input are the same everywhere.

Samples ``k = 0..N`` (``N`` steps) follow the score (:mod:`ballbeam_env.scoring`): ``u[k]`` is the
input computed at ``t_k`` and applied over ``[t_k, t_k+1]``; no input is computed at ``t_N``, so
``u[N] = u[N-1]`` (the zero-order hold).

An action must be a finite real voltage: a number, or an array of shape ``(1,)`` (``(n, 1)`` or
``(n,)`` for a batch of ``n`` envs). Anything else (NaN, inf, ``None``, a string, a bool, another
shape) raises :class:`BadAction` naming the step and the value; nothing is coerced.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BadAction",
    "Episode",
    "EpisodeRecorder",
    "check_action",
    "check_actions",
    "inputs_at_samples",
    "run_episode",
    "run_episodes",
]

SampleHook = Callable[[dict[str, Any]], None]


class BadAction(ValueError):
    """An agent returned something that is not a finite voltage of shape ``(1,)``.

    Attributes
    ----------
    step : int
        The step ``k`` (0-based: the input for ``[t_k, t_k+1]``) whose action was bad.
    value : str
        ``repr`` of the action (shortened).
    """

    def __init__(self, step: int, action: Any, problem: str):
        self.step = int(step)
        self.value = _short_repr(action)
        super().__init__(f"bad action at step {self.step}: {problem}, got {self.value}")


def _short_repr(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _real_array(action: Any, step: int) -> NDArray:
    """``action`` as an array of real numbers, without converting strings, bools or objects."""
    if action is None or isinstance(action, (str, bytes, bool, np.bool_)):
        raise BadAction(step, action, "expected a voltage (a real number)")
    try:
        a = np.asarray(action)
    except (TypeError, ValueError):  # ragged nesting and the like
        raise BadAction(step, action, "expected a voltage (a real number)") from None
    if a.dtype.kind not in "fiu":
        raise BadAction(step, action, f"expected a real voltage, got dtype {a.dtype}")
    return a


def check_action(action: Any, step: int) -> None:
    """Raise :class:`BadAction` unless ``action`` is one finite real voltage (shape ``()`` or ``(1,)``)."""
    a = _real_array(action, step)
    if a.shape not in ((), (1,)):
        raise BadAction(step, action, f"expected one voltage of shape (1,), got shape {a.shape}")
    if not math.isfinite(float(a.reshape(()))):
        raise BadAction(step, action, "the voltage is not finite")


def check_actions(actions: Any, n: int, step: int) -> NDArray[np.float32]:
    """The actions of a batch of ``n`` envs as float32 of shape ``(n, 1)``; :class:`BadAction` if
    the batch is not ``n`` finite real voltages (shape ``(n,)`` or ``(n, 1)``)."""
    a = _real_array(actions, step)
    if a.shape not in ((n,), (n, 1)):
        raise BadAction(step, actions, f"expected {n} voltages of shape ({n}, 1), got shape {a.shape}")
    bad = ~np.isfinite(a.astype(float).reshape(n))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BadAction(step, actions, f"the voltage of env {i} is not finite")
    return a.astype(np.float32).reshape(n, 1)


def inputs_at_samples(applied: Sequence[float]) -> NDArray[np.float64]:
    """Inputs ``u[k]`` at the samples from the env's ``info["voltage"]`` of samples ``0..N``.

    ``info["voltage"]`` at sample ``k > 0`` is the input applied over ``[t_k-1, t_k]`` (0 at
    reset): shift it to the sample where it was computed and hold the last one,
    ``u[N] = u[N-1]`` (the score's convention).
    """
    u = np.asarray(applied, dtype=float)
    return np.concatenate((u[1:], u[-1:])) if u.size > 1 else u.copy()


@dataclass
class Episode:
    """Samples of one episode (``k = 0..N``), its score and how it ended."""

    t: NDArray  # sample times t_k, s
    z: NDArray  # true (or measured on a rig) ball position, m
    z_ref: NDArray  # reference, m
    theta: NDArray  # true (or measured) servo angle, rad
    u: NDArray  # input computed at t_k, V; u[N] = u[N-1]
    cost: dict[str, float] = field(default_factory=dict)
    terminated: bool = False  # stopped early (ball off the beam, servo past its range)
    steps: int = 0  # N
    info: dict[str, Any] = field(default_factory=dict)  # the last step's info

    @property
    def stop_reason(self) -> str | None:
        """Why the episode stopped early (None if it ran to its horizon)."""
        return str(self.info.get("stop_reason", "stopped early")) if self.terminated else None


class EpisodeRecorder:
    """One env through one episode: reset, checked steps, the samples.

    Parameters
    ----------
    env : gymnasium.Env
        A ``BallBeam-v0`` env (its ``info`` carries ``time``, ``reference``, ``voltage``,
        ``measurement`` and, on the simulator, ``state``).
    seed, options :
        Passed to ``env.reset``.
    on_sample : callable, optional
        Called with each sample's ``info`` (``k = 0..N``), e.g. to keep more of it.
    """

    def __init__(
        self,
        env: Any,
        seed: int | None = None,
        options: Mapping[str, Any] | None = None,
        on_sample: SampleHook | None = None,
    ):
        self.env = env
        self.on_sample = on_sample
        self.steps = 0
        self.done = False
        self.terminated = False
        self._t: list[float] = []
        self._z: list[float] = []
        self._z_ref: list[float] = []
        self._theta: list[float] = []
        self._applied: list[float] = []
        self.obs, self.info = env.reset(seed=seed, options=None if options is None else dict(options))
        self._record(self.info)

    def _record(self, info: dict[str, Any]) -> None:
        x = info.get("state", None)
        y = info["measurement"]
        self._t.append(float(info["time"]))
        self._z.append(float(x[0]) if x is not None else float(y[0]))
        self._theta.append(float(x[2]) if x is not None else float(y[1]))
        self._z_ref.append(float(info["reference"]))
        self._applied.append(float(info["voltage"]))
        if self.on_sample is not None:
            self.on_sample(info)

    def step(self, action: Any) -> None:
        """Check ``action`` (:class:`BadAction`) and step the env with it, unchanged."""
        if self.done:
            raise RuntimeError("the episode has ended")
        check_action(action, self.steps)
        self.obs, _, terminated, truncated, self.info = self.env.step(action)
        self.steps += 1
        self._record(self.info)
        if terminated or truncated:
            self.done, self.terminated = True, bool(terminated)

    def episode(self) -> Episode:
        """The samples so far and, once the episode has ended, its score."""
        a = np.asarray
        return Episode(
            t=a(self._t),
            z=a(self._z),
            z_ref=a(self._z_ref),
            theta=a(self._theta),
            u=inputs_at_samples(self._applied),
            cost=dict(self.info.get("episode_cost", {})),
            terminated=self.terminated,
            steps=self.steps,
            info=dict(self.info),
        )


def _reset_agent(agent: Any) -> None:
    if hasattr(agent, "reset"):
        agent.reset()


def run_episode(
    agent: Any,
    env: Any,
    seed: int | None = None,
    options: Mapping[str, Any] | None = None,
    on_sample: SampleHook | None = None,
) -> Episode:
    """Reset ``env`` and ``agent``, step with deterministic actions until the episode ends.

    Raises
    ------
    BadAction
        If the agent returns anything but a finite voltage (the episode stops there).
    """
    rec = EpisodeRecorder(env, seed, options, on_sample)
    _reset_agent(agent)
    state = None
    episode_start = np.ones((1,), dtype=bool)
    while not rec.done:
        action, state = agent.predict(rec.obs, state=state, episode_start=episode_start, deterministic=True)
        episode_start = np.zeros((1,), dtype=bool)
        rec.step(action)
    return rec.episode()


def run_episodes(
    agent: Any, envs: Sequence[Any], seeds: Sequence[int | None], options: Mapping[str, Any] | None = None
) -> list[Episode]:
    """One episode per env (seeded with ``seeds``), all stepped together: one ``predict`` on the
    stacked observations per step (an env that has ended keeps its last observation).

    Raises
    ------
    BadAction
        If the agent's batch is not one finite voltage per env.
    """
    recs = [
        EpisodeRecorder(e, None if s is None else int(s), options) for e, s in zip(envs, seeds, strict=True)
    ]
    n = len(recs)
    if n == 0:
        return []
    _reset_agent(agent)
    episode_start = np.ones(n, dtype=bool)
    step = 0
    while not all(r.done for r in recs):
        obs = np.stack([r.obs for r in recs])
        actions, _ = agent.predict(obs, episode_start=episode_start, deterministic=True)
        episode_start[:] = False
        actions = check_actions(actions, n, step)
        for rec, action in zip(recs, actions, strict=True):
            if not rec.done:
                rec.step(action)
        step += 1
    return [r.episode() for r in recs]
