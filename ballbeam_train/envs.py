"""Training envs: ``BallBeam-v0`` with a start-state distribution, policy features and scaled rewards.

Each training env is ``gym.make("BallBeam-v0", **env_kwargs)`` wrapped by :class:`TrainingWrapper`,
which draws the initial state of each episode (:class:`~ballbeam_train.config.StartStates`), turns
observations into the policy's features and the policy's action in [-1, 1] into volts (the same
:class:`~agents.features.PolicyInterface` the loaded agent uses), multiplies the reward by
``reward_scale`` and, for residual policies, runs the classical agent beside the policy.
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import ballbeam_env  # noqa: F401  (registers BallBeam-v0)
from agents.features import PolicyInterface
from agents.learned import make_base_agent
from ballbeam_env.params import ConfigError
from ballbeam_env.start_states import TESTER_X0, StartStateSampler, start_state_rng
from ballbeam_train.config import ENV_ID, TRAINING_ONLY_ENV_KEYS, StartStates, TrainConfig

__all__ = [
    "TESTER_X0",
    "TrainingWrapper",
    "make_interface",
    "make_base_agent",
    "start_sampler",
    "agent_env_kwargs",
    "make_train_env",
    "TRAIN_SEED_OFFSET",
]

TRAIN_SEED_OFFSET = 10**6  # training envs draw references from seeds >= 1e6: disjoint from evaluation


def start_sampler(start: StartStates | None) -> StartStateSampler | None:
    """The env layer's start-state sampler of a training config's ``ballbeam.start`` (None: none)."""
    if start is None:
        return None
    return StartStateSampler(start.course, start.tester, (start.z, start.dz, start.theta, start.dtheta))


def agent_env_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The env a trained agent expects: its training settings minus the training-only ones.

    The horizon, start, reference and termination penalty are left out, so that
    ``gym.make("BallBeam-v0", **agent.env_kwargs)`` is the course's 90 s run from
    ``[0, 0, -55 deg, 0]`` with the observation, plant and noise the agent was trained with.
    """
    out = {k: v for k, v in env_kwargs.items() if k not in TRAINING_ONLY_ENV_KEYS}
    obs = ballbeam_env.EnvConfig.from_kwargs(**env_kwargs).observation
    # the observation layout, always spelled out
    out.pop("observation", None)
    out.update(observation=obs.kind, preview_horizon=obs.preview_horizon, preview_points=obs.preview_points)
    return out


def make_interface(cfg: TrainConfig) -> PolicyInterface:
    """The policy interface of a config (observation layout from its env_kwargs)."""
    env_cfg = ballbeam_env.EnvConfig.from_kwargs(**cfg.env_kwargs)
    res = cfg.ballbeam.residual
    feats = cfg.ballbeam.features
    if feats.action_scale is not None:
        if res is not None:
            raise ConfigError(
                "ballbeam.features.action_scale is for plain policies (a residual has its scale)"
            )
        if feats.action_scale > env_cfg.limits.u_max:
            raise ConfigError(
                f"ballbeam.features.action_scale = {feats.action_scale} V exceeds u_max = {env_cfg.limits.u_max} V"
            )
    return PolicyInterface(
        obs=env_cfg.observation,
        u_max=env_cfg.limits.u_max,
        preview_stride=cfg.ballbeam.features.preview_stride,
        relative=cfg.ballbeam.features.relative,
        residual_scale=None if res is None else res.scale,
        velocity_error=cfg.ballbeam.features.velocity_error,
        action_scale=cfg.ballbeam.features.action_scale,
        history=feats.history,
        residual_deadband=0.0 if res is None else res.deadband,
        residual_on="voltage" if res is None else res.acts_on,
    )


class TrainingWrapper(gym.Wrapper):
    """One training env: start states, features, action scaling, reward scale, residual agent."""

    def __init__(
        self,
        env: gym.Env,
        iface: PolicyInterface,
        start: StartStates | None = None,
        reward_scale: float = 1.0,
        base_agent: Any = None,
        penalty: float = 0.0,
    ):
        super().__init__(env)
        if iface.residual and base_agent is None:
            raise ValueError("a residual interface needs a base agent")
        self.iface = iface
        self.start = start
        self._sampler = start_sampler(start)  # the env layer's, shared with the native vector env
        self.reward_scale = float(reward_scale)
        self.base_agent = base_agent
        self.penalty = float(penalty)  # reward - penalty * a**2 (a residual's action)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(iface.size,), dtype=np.float32)
        self.action_space = spaces.Box(-iface.action_bound, iface.action_bound, shape=(1,), dtype=np.float32)
        self._start_rng: np.random.Generator | None = None
        self._u_agent = np.zeros(1)
        self._history = iface.new_history(1)

    def _draw_x0(self) -> tuple[float, float, float, float]:
        return self._sampler.draw(self._start_rng)

    def _features(self, obs: np.ndarray, start: bool) -> np.ndarray:
        batch = obs[None, :]
        u_agent = None
        if self.base_agent is not None:
            act, _ = self.base_agent.predict(obs, episode_start=np.array([start]), deterministic=True)
            u_agent = np.asarray(act, dtype=float).reshape(1)
            self._u_agent = u_agent
        return self.iface.features(batch, u_agent, self._history, np.array([start]))[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        if seed is not None or self._start_rng is None:
            # the start states follow the env's seed (a stream of their own)
            self._start_rng = start_state_rng(seed)
        if "x0" not in options and self.start is not None:
            options["x0"] = self._draw_x0()
        obs, info = self.env.reset(seed=seed, options=options or None)
        if self.base_agent is not None:
            self.base_agent.reset()
        return self._features(obs, True), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        nonfinite = not np.all(np.isfinite(a))
        if nonfinite:
            a = np.zeros(1)
        u = self.iface.volts(a[None, :], self._u_agent if self.base_agent is not None else None)
        obs, reward, terminated, truncated, info = self.env.step(np.array([u[0]], dtype=np.float32))
        if nonfinite:
            info["nonfinite_action"] = True
        b = self.iface.action_bound
        cost = self.penalty * float(np.sum(np.clip(a, -b, b) ** 2))
        reward = float(reward) * self.reward_scale - cost
        return self._features(obs, False), reward, terminated, truncated, info


def make_train_env(
    cfg: TrainConfig, residual: str | None = None, env_kwargs: dict[str, Any] | None = None
) -> Callable[[], gym.Env]:
    """A picklable thunk building one training env (for SubprocVecEnv / DummyVecEnv); ``env_kwargs``
    (default ``cfg.env_kwargs``) are its env's options, one of :func:`~ballbeam_train.config.hardware_groups`'."""
    iface = make_interface(cfg)
    kwargs = dict(cfg.env_kwargs if env_kwargs is None else env_kwargs)
    env_cfg = ballbeam_env.EnvConfig.from_kwargs(**kwargs)
    nominal = ballbeam_env.EnvConfig.from_kwargs(**cfg.env_kwargs)
    n_steps = env_cfg.n_steps
    start = cfg.ballbeam.start
    scale = cfg.ballbeam.reward_scale
    penalty = cfg.ballbeam.residual.penalty if cfg.ballbeam.residual else 0.0
    res_name = (
        residual if residual is not None else (cfg.ballbeam.residual.agent if cfg.ballbeam.residual else None)
    )

    def thunk() -> gym.Env:
        from stable_baselines3.common.monitor import Monitor

        if multiprocessing.current_process().name != "MainProcess":
            # Ctrl-C is the main process's business: it saves a checkpoint, then closes the workers.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            import torch

            torch.set_num_threads(1)
        env = gym.make(ENV_ID, max_episode_steps=n_steps, **kwargs)
        # the base agent is the trained agent's: built for the nominal env (cfg.env_kwargs), also
        # when this env has one of ballbeam.hardware_mix's settings
        base = make_base_agent(res_name, nominal) if res_name else None
        env = TrainingWrapper(env, iface, start, scale, base, penalty)
        return Monitor(env)

    return thunk
