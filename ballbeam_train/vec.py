"""The SB3 vector env of a training run: subprocess, one-process or native (``--vec``).

Its own module so that the training envs (:mod:`~ballbeam_train.envs`) and the native vector env
(:mod:`~ballbeam_train.native`, which builds on them) do not import each other.
"""

from __future__ import annotations

import multiprocessing

from ballbeam_env.params import ConfigError
from ballbeam_env.processes import sigint_ignored
from ballbeam_train.config import TrainConfig, hardware_groups
from ballbeam_train.envs import TRAIN_SEED_OFFSET, make_train_env

__all__ = ["make_vec_env", "close_vec_env", "VEC_KINDS"]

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
            # the workers ignore SIGINT: on Ctrl-C to the process group the run checkpoints and
            # then closes them (a worker that stopped on its own would leave the run's envs broken)
            with sigint_ignored():
                venv = SubprocVecEnv(fns, start_method="forkserver" if _has_forkserver() else "spawn")
    venv.seed(TRAIN_SEED_OFFSET + 1000 * seed)
    return venv


def _has_forkserver() -> bool:
    return "forkserver" in multiprocessing.get_all_start_methods()


def close_vec_env(venv) -> None:
    """Close ``venv``, also after training stopped anywhere in a step (Ctrl-C, SIGTERM).

    SB3's ``SubprocVecEnv.close`` first reads every worker's reply to a step still awaited; after
    an interrupt some replies were read already and it would wait forever, so pending replies
    are dropped (each worker sends its reply, then reads "close" and exits). Workers that are
    already gone (killed with the process group) are reaped instead of raising ``EOFError`` or
    ``BrokenPipeError`` over the run's own report.
    """
    if getattr(venv, "waiting", False):
        venv.waiting = False
    try:
        venv.close()
    except (EOFError, OSError):
        for proc in getattr(venv, "processes", ()):
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()
