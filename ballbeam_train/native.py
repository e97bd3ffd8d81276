"""Training on the native vector env (``--vec native``): the same training envs, stepped as one batch.

:class:`StartStateVectorEnv` is :class:`~ballbeam_env.vector_env.BallBeamVectorEnv` with the
training start-state distribution at every (auto)reset; :class:`PolicyVecWrapper` is the batch
form of :class:`~ballbeam_train.envs.TrainingWrapper` (features, action scaling, reward scale,
residual agent), on top of the SB3 adapter :class:`~ballbeam_train.sb3.BallBeamSB3VecEnv`.

With ``ballbeam.hardware_mix`` the envs are several native vector envs, one per hardware
setting, stepped one after another behind :class:`ConcatVecEnv` (one SB3 VecEnv).

One difference from the subprocess envs: for a residual policy, the classical agent's voltage in
the features of a terminal observation (used only to bootstrap the value of a truncated episode)
is the one of the step before.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor

import ballbeam_env
from agents.features import PolicyInterface
from agents.learned import make_base_agent
from ballbeam_env.vector_env import BallBeamVectorEnv
from ballbeam_train.config import StartStates, TrainConfig, hardware_groups
from ballbeam_train.envs import make_interface, start_sampler

__all__ = ["StartStateVectorEnv", "ConcatVecEnv", "PolicyVecWrapper", "make_native_vec_env"]


class StartStateVectorEnv(BallBeamVectorEnv):
    """The native vector env drawing each new episode's initial state from ``start`` (the
    env's public ``start_states`` sampler, env ``i`` from the stream of its seed, the same as
    the subprocess envs' :class:`~ballbeam_train.envs.TrainingWrapper`)."""

    def __init__(self, *args: Any, start: StartStates | None = None, **kwargs: Any):
        super().__init__(*args, start_states=start_sampler(start), **kwargs)
        self.start = start


class ConcatVecEnv(VecEnv):
    """Several SB3 VecEnvs with the same spaces as one: env ``i`` of the whole is env ``i - start``
    of the part holding it. Seeding with ``s`` seeds env ``i`` with ``s + i``, as one VecEnv would.
    """

    def __init__(self, parts: list[VecEnv]):
        if not parts:
            raise ValueError("ConcatVecEnv needs at least one VecEnv")
        first = parts[0]
        for p in parts[1:]:
            if p.observation_space != first.observation_space or p.action_space != first.action_space:
                raise ValueError("ConcatVecEnv: every part must have the same observation and action spaces")
        self.parts = parts
        self._starts = np.cumsum([0] + [p.num_envs for p in parts])
        super().__init__(int(self._starts[-1]), first.observation_space, first.action_space)

    def _slices(self):
        return [
            (p, slice(int(a), int(b)))
            for p, a, b in zip(self.parts, self._starts[:-1], self._starts[1:], strict=True)
        ]

    def seed(self, seed: int | None = None) -> list:
        return [s for p, sl in self._slices() for s in p.seed(None if seed is None else seed + sl.start)]

    def reset(self):
        return np.concatenate([p.reset() for p in self.parts])

    def step_async(self, actions: NDArray) -> None:
        for p, sl in self._slices():
            p.step_async(actions[sl])

    def step_wait(self):
        out = [p.step_wait() for p in self.parts]
        obs = np.concatenate([o[0] for o in out])
        rewards = np.concatenate([o[1] for o in out])
        dones = np.concatenate([o[2] for o in out])
        infos = [info for o in out for info in o[3]]
        return obs, rewards, dones, infos

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def _part_indices(self, indices: Any):
        for i in self._get_indices(indices):
            k = int(np.searchsorted(self._starts, i, side="right")) - 1
            yield self.parts[k], int(i - self._starts[k])

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [p.get_attr(attr_name, j)[0] for p, j in self._part_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for p in self.parts:
            p.set_attr(attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: Any = None, **method_kwargs) -> list[Any]:
        return [
            p.env_method(method_name, *method_args, indices=j, **method_kwargs)[0]
            for p, j in self._part_indices(indices)
        ]

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [p.env_is_wrapped(wrapper_class, j)[0] for p, j in self._part_indices(indices)]

    def get_images(self):
        return [img for p in self.parts for img in p.get_images()]


class PolicyVecWrapper(VecEnvWrapper):
    """Features, action scaling, reward scale and the residual agent, for a whole batch."""

    def __init__(
        self,
        venv,
        iface: PolicyInterface,
        reward_scale: float = 1.0,
        base_agent: Any = None,
        penalty: float = 0.0,
    ):
        obs_space = spaces.Box(-np.inf, np.inf, shape=(iface.size,), dtype=np.float32)
        act_space = spaces.Box(-iface.action_bound, iface.action_bound, shape=(1,), dtype=np.float32)
        super().__init__(venv, observation_space=obs_space, action_space=act_space)
        if iface.residual and base_agent is None:
            raise ValueError("a residual interface needs a base agent")
        self.iface = iface
        self.reward_scale = float(reward_scale)
        self.base_agent = base_agent
        self._u_agent: NDArray | None = None
        self._nonfinite = np.zeros(self.num_envs, bool)
        self.penalty = float(penalty)  # reward - penalty * a**2 (a residual's action)
        self._cost = np.zeros(self.num_envs)

    def _agent(self, obs: NDArray, starts: NDArray) -> NDArray | None:
        if self.base_agent is None:
            return None
        act, _ = self.base_agent.predict(obs, episode_start=starts, deterministic=True)
        return np.asarray(act, dtype=np.float64).reshape(self.num_envs)

    def reset(self):
        obs = self.venv.reset()
        if self.base_agent is not None:
            self.base_agent.reset()
        self._u_agent = self._agent(obs, np.ones(self.num_envs, bool))
        return self.iface.features(obs, self._u_agent)

    def step_async(self, actions: NDArray) -> None:
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 1)
        self._nonfinite = ~np.all(np.isfinite(a), axis=1)
        a = np.where(np.isfinite(a), a, 0.0)
        b = self.iface.action_bound
        self._cost = self.penalty * np.sum(np.clip(a, -b, b) ** 2, axis=1)
        u = self.iface.volts(a, self._u_agent)
        self.venv.step_async(u.reshape(self.num_envs, 1).astype(np.float32))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        prev = self._u_agent
        for i in np.flatnonzero(dones):
            term = infos[i].get("terminal_observation")
            if term is not None:
                u_i = None if prev is None else prev[i : i + 1]
                infos[i]["terminal_observation"] = self.iface.features(np.asarray(term)[None, :], u_i)[0]
        for i in np.flatnonzero(self._nonfinite):
            infos[i]["nonfinite_action"] = True
        self._u_agent = self._agent(obs, np.asarray(dones, bool))
        feats = self.iface.features(obs, self._u_agent)
        rewards = np.asarray(rewards, dtype=np.float64) * self.reward_scale - self._cost
        return feats, rewards.astype(np.float32), dones, infos


def make_native_vec_env(cfg: TrainConfig, residual: str | None = None):
    """``cfg.n_envs`` training envs on the native vector env, as an SB3 VecEnv (VecMonitor-wrapped);
    one native vector env per ``ballbeam.hardware_mix`` setting (the base agent, one for the
    whole batch, is built for ``env_kwargs``' nominal env)."""
    from ballbeam_train.sb3 import BallBeamSB3VecEnv

    iface = make_interface(cfg)
    env_cfg = ballbeam_env.EnvConfig.from_kwargs(**cfg.env_kwargs)
    parts = [
        BallBeamSB3VecEnv(
            StartStateVectorEnv(
                num_envs=n,
                max_episode_steps=env_cfg.n_steps,
                autoreset_mode=AutoresetMode.SAME_STEP,
                start=cfg.ballbeam.start,
                **kwargs,
            )
        )
        for n, kwargs in hardware_groups(cfg)
    ]
    venv = parts[0] if len(parts) == 1 else ConcatVecEnv(parts)
    name = (
        residual if residual is not None else (cfg.ballbeam.residual.agent if cfg.ballbeam.residual else None)
    )
    base = make_base_agent(name, env_cfg) if name else None
    penalty = cfg.ballbeam.residual.penalty if cfg.ballbeam.residual else 0.0
    wrapped = PolicyVecWrapper(venv, iface, cfg.ballbeam.reward_scale, base, penalty)
    return VecMonitor(wrapped)
