"""The episode loop: an agent in an env from reset to the end of the episode.

Every loop of the project runs through here: the evaluation runner (``ballbeam_eval.runner``),
the training's validation (``ballbeam_train.evaluation``) and the tests. :func:`run_episode` runs
one env, :func:`run_episodes` several in lockstep with one batched ``predict`` per step; both
step each env through an :class:`EpisodeRecorder`, so the action check, the samples and the
score's convention for the last input are the same everywhere.

Samples ``k = 0..N`` (``N`` steps) follow the score (:mod:`ballbeam_env.scoring`): ``u[k]`` is the
input computed at ``t_k`` and applied over ``[t_k, t_k+1]``; no input is computed at ``t_N``, so
``u[N] = u[N-1]`` (the zero-order hold).

Every action goes through :func:`agents.actions.check_action` (the check the safety filter makes
of the action it wraps): a finite real voltage of shape ``(1,)`` (``(n, 1)`` or ``(n,)`` for a
batch of ``n`` envs). Anything else (NaN, inf, ``None``, a string, a bool, another shape), here
or inside a safety filter, raises :class:`BadAction` naming the step and the value; nothing is
coerced: a valid action reaches the env as the same voltage, of shape ``(1,)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.actions import ActionError, check_action

__all__ = [
    "BadAction",
    "Episode",
    "EpisodeRecorder",
    "inputs_at_samples",
    "run_episode",
    "run_episodes",
]

SampleHook = Callable[[dict[str, Any]], None]


class BadAction(ActionError):
    """An :class:`~agents.actions.ActionError` with the step where it happened.

    Attributes
    ----------
    step : int
        The step ``k`` (0-based: the input for ``[t_k, t_k+1]``) whose action was bad.
    value : Any
        The action as the agent returned it.
    """

    def __init__(self, step: int, error: ActionError):
        self.step = int(step)
        super().__init__(f"step {self.step}: {error}", error.value, error.expected)


def _predict(agent: Any, obs: NDArray, state: Any, episode_start: NDArray, step: int) -> tuple[NDArray, Any]:
    """The agent's deterministic action for ``obs``, checked (:func:`agents.actions.check_action`:
    floats of shape ``(n,)``), and its state. An :class:`ActionError`, from the check or from a
    safety filter inside ``predict``, becomes :class:`BadAction` at ``step``."""
    try:
        action, state = agent.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        return check_action(action, None if obs.ndim == 1 else obs.shape[0]), state
    except ActionError as exc:
        raise BadAction(step, exc) from None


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
        """Step the env with ``action`` (checked by the caller)."""
        if self.done:
            raise RuntimeError("the episode has ended")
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
        action, state = _predict(agent, rec.obs, state, episode_start, rec.steps)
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
        volts, _ = _predict(agent, obs, None, episode_start, step)
        episode_start[:] = False
        for rec, action in zip(recs, volts.astype(np.float32).reshape(n, 1), strict=True):
            if not rec.done:
                rec.step(action)
        step += 1
    return [r.episode() for r in recs]
