"""The SB3 vector env of a training run: subprocess, one-process or native (``--vec``).

Its own module so that the training envs (:mod:`~ballbeam_train.envs`) and the native vector env
(:mod:`~ballbeam_train.native`, which builds on them) do not import each other.
"""

from __future__ import annotations

import multiprocessing

from ballbeam_env.params import ConfigError
from ballbeam_train.config import TrainConfig, hardware_groups
from ballbeam_train.envs import TRAIN_SEED_OFFSET, make_train_env

__all__ = ["make_vec_env", "VEC_KINDS"]

VEC_KINDS = ("auto", "subproc", "dummy", "native")


def make_vec_env(cfg: TrainConfig, seed: int, vec: str = "auto", residual: str | None = None):
    """The SB3 VecEnv of ``cfg.n_envs`` training envs, seeded from ``TRAIN_SEED_OFFSET + 1000 seed``."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if vec not in VEC_KINDS:
        raise ConfigError(f"--vec {vec!r}; allowed: {list(VEC_KINDS)}")
    n = cfg.n_envs
    if vec == "native":
        from ballbeam_train.native import make_native_vec_env

        venv = make_native_vec_env(cfg, residual)
    else:
        fns = [make_train_env(cfg, residual, kw) for m, kw in hardware_groups(cfg) for _ in range(m)]
        if vec == "dummy" or (vec == "auto" and n == 1):
            venv = DummyVecEnv(fns)
        else:
            venv = SubprocVecEnv(fns, start_method="forkserver" if _has_forkserver() else "spawn")
    venv.seed(TRAIN_SEED_OFFSET + 1000 * seed)
    return venv


def _has_forkserver() -> bool:
    return "forkserver" in multiprocessing.get_all_start_methods()
