"""stable-baselines3 on the native vector env: :class:`BallBeamSB3VecEnv` and :func:`make_sb3_vec_env`.

SB3's ``VecEnv`` protocol resets an env in the step that ends its episode and hands the last
observation over in ``infos[i]["terminal_observation"]``. That is Gymnasium's ``SAME_STEP``
autoreset mode, which :class:`~ballbeam_env.vector_env.BallBeamVectorEnv` provides natively, so
the adapter only translates the info dict of arrays into SB3's list of per-env dicts::

    from stable_baselines3 import PPO
    from ballbeam_train.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env(num_envs=16, seed=0, reference="random")  # VecMonitor-wrapped
    PPO("MlpPolicy", venv).learn(100_000)

Per-env ``infos`` carry only what SB3 uses, at the end of an episode: ``terminal_observation``,
``TimeLimit.truncated``, ``episode_cost`` (dict of floats) and ``stop_reason`` when the run
stopped early; :class:`~stable_baselines3.common.vec_env.VecMonitor` adds ``episode``. Building
the single env's full per-step info for thousands of envs would cost more than the step.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from ballbeam_env.vector_env import BallBeamVectorEnv

__all__ = ["BallBeamSB3VecEnv", "make_sb3_vec_env"]


class BallBeamSB3VecEnv(VecEnv):
    """A :class:`~ballbeam_env.vector_env.BallBeamVectorEnv` behind SB3's ``VecEnv`` API.

    Parameters
    ----------
    venv : BallBeamVectorEnv
        The native vector env, in ``AutoresetMode.SAME_STEP``.

    Notes
    -----
    ``get_attr``, ``set_attr`` and ``env_method`` act on the one vector env (all its envs share
    one configuration): ``get_attr(name)`` returns its attribute once per requested index.
    """

    def __init__(self, venv: BallBeamVectorEnv):
        if not isinstance(venv, BallBeamVectorEnv):
            raise TypeError(f"expected a BallBeamVectorEnv, got {type(venv).__name__}")
        if venv.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                "SB3 needs the vector env in AutoresetMode.SAME_STEP "
                "(BallBeamVectorEnv(..., autoreset_mode='SameStep') or make_sb3_vec_env)"
            )
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> VecEnvObs:
        seeds: Any = None
        if any(s is not None for s in self._seeds):
            seeds = list(self._seeds)
        options = self._options[0] if self._options else {}
        if any(o != options for o in self._options):
            raise ValueError("the native vector env takes one reset option set for all envs")
        obs, info = self.venv.reset(seed=seeds, options=options or None)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        actions, self._actions = self._actions, None
        obs, reward, terminated, truncated, info = self.venv.step(actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final_obs = info["final_obs"]
            final_info = info["final_info"]
            cost = final_info.get("episode_cost")
            cost_mask = final_info.get("_episode_cost")
            reason = final_info.get("stop_reason")
            for i in np.flatnonzero(dones):
                d = infos[i]
                d["terminal_observation"] = final_obs[i]
                d["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                if cost is not None and cost_mask[i]:
                    d["episode_cost"] = {key: float(v[i]) for key, v in cost.items()}
                if reason is not None and reason[i] is not None:
                    d["stop_reason"] = reason[i]
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if len(self._indices(indices)) != self.num_envs:
            raise ValueError("the native vector env's attributes are shared: set them for all envs")
        setattr(self.venv, attr_name, value)

    def env_method(
        self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return [None] * self.num_envs if frames is None else list(frames)

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)


def make_sb3_vec_env(
    num_envs: int = 8,
    seed: int | None = None,
    monitor: bool = True,
    max_episode_steps: int | None = None,
    **env_kwargs: Any,
) -> VecEnv:
    """``num_envs`` BallBeam-v0 envs as one SB3 ``VecEnv`` (wrapped in ``VecMonitor`` unless
    ``monitor=False``); ``env_kwargs`` are ``gym.make("BallBeam-v0", ...)``'s options.

    ``seed`` seeds env ``i`` with ``seed + i`` at the first reset. ``max_episode_steps`` defaults
    to the registration's (9000).
    """
    if max_episode_steps is None:
        max_episode_steps = gym.spec("BallBeam-v0").max_episode_steps
    venv = BallBeamVectorEnv(
        num_envs=num_envs,
        max_episode_steps=max_episode_steps,
        autoreset_mode=AutoresetMode.SAME_STEP,
        **env_kwargs,
    )
    out: VecEnv = BallBeamSB3VecEnv(venv)
    if seed is not None:
        out.seed(seed)
    if monitor:
        out = VecMonitor(out)
    return out
