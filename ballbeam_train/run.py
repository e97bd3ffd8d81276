"""One training run: its folder, the model, the callbacks, resume, Ctrl-C and divergence.

A run folder holds::

    run.json             algorithm, seed, command line, versions, git commit, policy interface,
                         env settings, status, timesteps done, best validation score, wall time
    config.yaml          the resolved config (every default written out)
    model.zip            the final policy (normalization.json beside it: observation statistics)
    best/                the best policy on the validation runs (model.zip, normalization.json, score.json)
    checkpoint/          the last checkpoint, for --resume (model, VecNormalize, replay buffer, state)
    evaluations.csv      one row per periodic course evaluation
    tb/                  TensorBoard logs
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

import ballbeam_env
from agents.features import Normalizer
from agents.learned import MODEL_FILE, NORM_FILE, RUN_FILE, LearnedAgent, make_base_agent
from ballbeam_env.params import ConfigError
from ballbeam_train.callbacks import (
    CheckpointCallback,
    CourseEvalCallback,
    DivergenceGuard,
    ProgressCallback,
    TrainingDiverged,
    params_finite,
)
from ballbeam_train.config import ResidualSettings, TrainConfig, linear_schedule, load_config
from ballbeam_train.envs import agent_env_kwargs, make_interface, make_vec_env

__all__ = ["RunOptions", "train", "RunFolderError", "EXIT_OK", "EXIT_INTERRUPTED", "EXIT_DIVERGED"]

EXIT_OK, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 3, 130
CONFIG_FILE = "config.yaml"
CKPT = "checkpoint"


class RunFolderError(ConfigError):
    """``--out`` holds something that this run must not overwrite."""


@dataclass
class RunOptions:
    """Everything ``train.py`` is asked on its command line."""

    algo: str
    config: Path
    out: Path
    seed: int = 0
    n_envs: int | None = None
    timesteps: int | None = None
    vec: str = "auto"
    residual: str | None = None
    residual_scale: float | None = None
    eval_freq: int | None = None
    eval_episodes: int | None = None
    resume: bool = False
    force: bool = False
    progress: bool = True
    threads: int = 1
    device: str = "cpu"
    argv: list[str] | None = None


def resolve_config(opts: RunOptions) -> TrainConfig:
    """The config file with the command line's overrides applied (and validated)."""
    cfg = load_config(opts.config, opts.algo)
    if opts.n_envs is not None:
        if opts.n_envs < 1:
            raise ConfigError(f"--n-envs {opts.n_envs}; allowed an integer >= 1")
        cfg = cfg.replace(n_envs=opts.n_envs)
    if opts.timesteps is not None:
        if opts.timesteps < 1:
            raise ConfigError(f"--timesteps {opts.timesteps}; allowed an integer >= 1")
        cfg = cfg.replace(n_timesteps=opts.timesteps)
    if opts.residual is not None or opts.residual_scale is not None:
        cur = cfg.ballbeam.residual
        name = opts.residual if opts.residual is not None else (cur.agent if cur else None)
        if name is None:
            raise ConfigError("--residual-scale needs --residual NAME (or ballbeam.residual in the config)")
        data: dict[str, Any] = {"agent": name}
        scale = opts.residual_scale if opts.residual_scale is not None else (cur.scale if cur else None)
        if scale is not None:
            data["scale"] = scale
        cfg = cfg.with_ballbeam(residual=ResidualSettings.from_mapping(data))
    ev = cfg.ballbeam.eval
    if opts.eval_freq is not None:
        ev = dataclasses.replace(ev, freq=max(1, opts.eval_freq))
    if opts.eval_episodes is not None:
        ev = dataclasses.replace(ev, episodes=max(1, opts.eval_episodes))
    cfg = cfg.with_ballbeam(eval=ev)
    if cfg.algo == "ppo":
        n_steps = cfg.hyperparams.get("n_steps", 2048)
        batch = cfg.hyperparams.get("batch_size", 64)
        if batch > n_steps * cfg.n_envs:
            raise ConfigError(f"batch_size = {batch} exceeds n_steps * n_envs = {n_steps * cfg.n_envs}")
    if cfg.ballbeam.residual is not None:
        make_base_agent(cfg.ballbeam.residual.agent, ballbeam_env.EnvConfig.from_kwargs(**cfg.env_kwargs))
    return cfg


def _identity(cfg: TrainConfig, seed: int) -> dict[str, Any]:
    """What makes two runs the same run (the budget may grow on --resume)."""
    return {"algo": cfg.algo, "seed": seed, "config_digest": cfg.replace(n_timesteps=1).digest()}


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    return {
        "ballbeam_env": ballbeam_env.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "python": platform.python_version(),
    }


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    os.replace(tmp, path)


def check_out_folder(out: Path, identity: dict[str, Any], resume: bool, force: bool) -> dict[str, Any] | None:
    """The existing run's record when resuming; raise :class:`RunFolderError` where ``out`` must be kept."""
    run_file = out / RUN_FILE
    if not out.exists():
        if resume:
            raise RunFolderError(f"--resume: {out} does not exist; there is no run to resume")
        return None
    if not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder")
    if not any(out.iterdir()):
        if resume:
            raise RunFolderError(f"--resume: {out} is empty; there is no run to resume")
        return None
    old = None
    if run_file.is_file():
        try:
            old = json.loads(run_file.read_text())
        except ValueError:
            old = None
    if force and not resume:
        return None
    if old is None:
        raise RunFolderError(
            f"--out {out} is not empty and holds no train.py run; choose another folder "
            "or pass --force to overwrite it"
        )
    old_id = {k: old.get(k) for k in identity}
    if old_id != identity:
        diffs = ", ".join(
            f"{k} {old_id[k]!r} (asked {identity[k]!r})" for k in identity if old_id[k] != identity[k]
        )
        raise RunFolderError(
            f"--out {out} holds a different run: {diffs}; refusing to overwrite it "
            "(choose another folder, or pass --force to start over)"
        )
    if not resume:
        done = old.get("timesteps", 0)
        raise RunFolderError(
            f"--out {out} already holds this run ({old.get('status')}, {done} of "
            f"{old.get('n_timesteps')} timesteps); pass --resume to continue it or --force "
            "to start over"
        )
    if not (out / CKPT / MODEL_FILE).is_file():
        raise RunFolderError(f"--resume: {out} has no checkpoint ({CKPT}/{MODEL_FILE}) to resume from")
    return old


def _clear_run(out: Path) -> None:
    """Remove a previous run's files from ``out`` (``--force``)."""
    for name in (RUN_FILE, CONFIG_FILE, MODEL_FILE, NORM_FILE, "evaluations.csv"):
        p = out / name
        if p.is_file():
            p.unlink()
    for name in ("best", CKPT, "tb"):
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)


def _policy_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    import torch.nn as nn

    acts = {
        "tanh": nn.Tanh,
        "relu": nn.ReLU,
        "elu": nn.ELU,
        "leaky_relu": nn.LeakyReLU,
        "gelu": nn.GELU,
        "silu": nn.SiLU,
    }
    pk = {k: (dict(v) if isinstance(v, dict) else v) for k, v in cfg.policy_kwargs.items()}
    if "activation_fn" in pk:
        pk["activation_fn"] = acts[pk["activation_fn"]]
    return pk


def _hyperparams(cfg: TrainConfig) -> dict[str, Any]:
    hp = dict(cfg.hyperparams)
    for key in ("learning_rate", "clip_range"):
        if key in hp:
            hp[key] = linear_schedule(hp[key])
    if isinstance(hp.get("train_freq"), list):
        hp["train_freq"] = tuple(hp["train_freq"])
    if cfg.algo in ("sac", "td3") and cfg.noise_type is not None:
        import numpy as np
        from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

        cls = NormalActionNoise if cfg.noise_type == "normal" else OrnsteinUhlenbeckActionNoise
        hp["action_noise"] = cls(mean=np.zeros(1), sigma=cfg.noise_std * np.ones(1))
    return hp


def train(opts: RunOptions) -> int:
    """Run (or resume) one training; returns the exit code (0, 3 diverged, 130 interrupted)."""
    import torch
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    algo_cls = {"ppo": PPO, "sac": SAC, "td3": TD3}[opts.algo]
    cfg = resolve_config(opts)
    out = Path(opts.out)
    identity = _identity(cfg, opts.seed)
    old = check_out_folder(out, identity, opts.resume, opts.force)
    if old is None and opts.force:
        _clear_run(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, opts.threads))
    set_random_seed(opts.seed)

    iface = make_interface(cfg)
    env_kwargs = agent_env_kwargs(dict(cfg.env_kwargs))
    residual = cfg.ballbeam.residual.agent if cfg.ballbeam.residual else None
    norm = dict(cfg.normalize)
    argv = list(opts.argv) if opts.argv is not None else sys.argv[1:]
    meta: dict[str, Any] = old or {
        **identity,
        "name": f"{opts.algo}:{out.name}",
        "command": "python train.py " + " ".join(shlex.quote(a) for a in argv),
        "argv": argv,
        "config_file": str(opts.config),
        "n_timesteps": cfg.n_timesteps,
        "n_envs": cfg.n_envs,
        "vec": opts.vec,
        "threads": opts.threads,
        "interface": iface.describe(),
        "env_kwargs": env_kwargs,
        "train_env_kwargs": dict(cfg.env_kwargs),
        "residual": residual,
        "normalize_obs": bool(norm.get("norm_obs", True)),
        "versions": _versions(),
        "git_commit": _git_commit(),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "status": "running",
        "timesteps": 0,
        "wall_seconds": 0.0,
        "best": None,
        "resumed": [],
    }
    if old is not None:
        meta["resumed"] = list(old.get("resumed", [])) + [
            {
                "at": old.get("timesteps"),
                "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "command": "python train.py " + " ".join(shlex.quote(a) for a in argv),
            }
        ]
    else:
        (out / CONFIG_FILE).write_text(
            f"# resolved config of this run ({opts.algo}, seed {opts.seed}); the command is in {RUN_FILE}\n"
            + yaml.safe_dump(cfg.to_yaml_dict(), sort_keys=False)
        )
    meta["status"] = "running"
    meta["n_timesteps"] = cfg.n_timesteps
    _write_json(out / RUN_FILE, meta)

    venv = make_vec_env(cfg, opts.seed, opts.vec, residual)
    ckpt = out / CKPT
    vecnorm: VecNormalize | None = None
    try:
        gamma = cfg.hyperparams.get("gamma", 0.99)
        if norm.get("norm_obs", True) or norm.get("norm_reward", False):
            if old is not None and (ckpt / "vecnormalize.pkl").is_file():
                vecnorm = VecNormalize.load(str(ckpt / "vecnormalize.pkl"), venv)
                vecnorm.training = True
            else:
                vecnorm = VecNormalize(venv, gamma=gamma, **norm)
            env = vecnorm
        else:
            env = venv
        tb = str(out / "tb")
        if old is not None:
            model = algo_cls.load(str(ckpt / MODEL_FILE), env=env, device=opts.device, tensorboard_log=tb)
            if opts.algo != "ppo" and (ckpt / "replay_buffer.pkl").is_file():
                model.load_replay_buffer(str(ckpt / "replay_buffer.pkl"))
            done = int(model.num_timesteps)
        else:
            model = algo_cls(
                cfg.policy,
                env,
                policy_kwargs=_policy_kwargs(cfg),
                tensorboard_log=tb,
                seed=opts.seed,
                device=opts.device,
                verbose=0,
                **_hyperparams(cfg),
            )
            done = 0
        wall0 = time.perf_counter() - float(meta.get("wall_seconds", 0.0))

        def normalizer() -> Normalizer | None:
            return Normalizer.from_vecnormalize(vecnorm)

        def make_agent(m: Any, nz: Normalizer | None) -> LearnedAgent:
            base = (
                make_base_agent(residual, ballbeam_env.EnvConfig.from_kwargs(**env_kwargs))
                if residual
                else None
            )
            return LearnedAgent(m, opts.algo, iface, nz, base, env_kwargs, name=meta["name"])

        def save_policy(folder: Path) -> None:
            folder.mkdir(parents=True, exist_ok=True)
            model.save(str(folder / MODEL_FILE))
            nz = normalizer()
            if nz is not None:
                _write_json(folder / NORM_FILE, nz.to_dict())

        def save_best(folder: Path, best: dict[str, Any]) -> None:
            save_policy(folder)
            _write_json(folder / "score.json", best)
            meta["best"] = best
            _update_meta()

        def _update_meta(**extra: Any) -> None:
            meta["timesteps"] = int(model.num_timesteps)
            meta["wall_seconds"] = round(time.perf_counter() - wall0, 1)
            meta.update(extra)
            _write_json(out / RUN_FILE, meta)

        def save_checkpoint() -> None:
            tmp = out / (CKPT + ".tmp")
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir()
            model.save(str(tmp / MODEL_FILE))
            if vecnorm is not None:
                vecnorm.save(str(tmp / "vecnormalize.pkl"))
            if opts.algo != "ppo":
                model.save_replay_buffer(str(tmp / "replay_buffer.pkl"))
            _write_json(
                tmp / "state.json",
                {
                    "timesteps": int(model.num_timesteps),
                    "last_eval": evaluator.last_eval,
                    "best": evaluator.best,
                },
            )
            if ckpt.exists():
                shutil.rmtree(ckpt)
            os.replace(tmp, ckpt)
            _update_meta(checkpoint_timesteps=int(model.num_timesteps))

        state = {}
        if old is not None and (ckpt / "state.json").is_file():
            state = json.loads((ckpt / "state.json").read_text())
        evaluator = CourseEvalCallback(
            make_agent,
            normalizer,
            env_kwargs,
            cfg.ballbeam.eval,
            out,
            save_best,
            best=state.get("best", meta.get("best")),
            last_eval=state.get("last_eval", 0),
        )
        callbacks = [
            DivergenceGuard(),
            CheckpointCallback(cfg.ballbeam.checkpoint_freq, save_checkpoint, last=done),
            evaluator,
        ]
        if opts.progress:
            callbacks.append(ProgressCallback(cfg.n_timesteps, done, evaluator))
        remaining = cfg.n_timesteps - done
        if remaining <= 0:
            print(f"{out}: the run is already complete ({done} of {cfg.n_timesteps} timesteps)")
            _update_meta(status="finished")
            return EXIT_OK
        if old is None:
            save_checkpoint()  # a good checkpoint exists from the start
        try:
            model.learn(
                total_timesteps=remaining,
                callback=callbacks,
                reset_num_timesteps=old is None,
                tb_log_name="run",
                progress_bar=False,
            )
        except KeyboardInterrupt:
            if params_finite(model):
                save_checkpoint()
            _update_meta(status="interrupted")
            for cb in callbacks:
                if isinstance(cb, ProgressCallback) and cb.bar is not None:
                    cb.bar.close()
            print(
                f"\ninterrupted at timestep {model.num_timesteps}: checkpoint saved in {ckpt}; "
                f"continue with --resume",
                file=sys.stderr,
            )
            return EXIT_INTERRUPTED
        except TrainingDiverged as exc:
            _update_meta(status="diverged", diverged=str(exc))
            kept = meta.get("checkpoint_timesteps")
            print(
                f"training diverged: {exc}. Stopped; the last good checkpoint ({kept} timesteps) is kept "
                f"in {ckpt}, the best model in {out / 'best'}",
                file=sys.stderr,
            )
            return EXIT_DIVERGED
        save_policy(out)
        save_checkpoint()
        _update_meta(status="finished", finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        best = evaluator.best or {}
        print(
            f"{out}: {model.num_timesteps} timesteps in {meta['wall_seconds']:.0f} s; best validation "
            f"score {best.get('finite_mean', float('nan')):.4g} ({best.get('failed')} of "
            f"{cfg.ballbeam.eval.episodes} runs stopped) at {best.get('timesteps')} timesteps"
        )
        return EXIT_OK
    finally:
        venv.close()
