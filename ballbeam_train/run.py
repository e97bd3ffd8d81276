"""One training run: its folder, the model, the callbacks, resume, Ctrl-C and divergence.

A run folder holds::

    run.json             algorithm, seed, command line, versions, git commit, policy interface,
                         env settings, status, timesteps done, best validation score, wall time
    config.yaml          the resolved config (every default written out)
    model.json, model.pt the final policy (agents.model_file; normalization.json beside it)
    best/                the best policy on the validation runs (model files, normalization.json, score.json)
    checkpoint/          the last checkpoint, for --resume (ballbeam_train.checkpoint)
    evaluations.csv      one row per periodic course evaluation; best = 1 where it was saved in best/
    tb/                  TensorBoard logs

A validation better than the best so far whose policy has non-finite parameters is not saved:
its row has best = 0, and it is appended to ``run.json``'s ``best_refused`` (with the reason)
and said on stderr; ``best`` in ``run.json`` stays the one in ``best/``.

Non-finite parameters, losses or actions stop a run as diverged (:class:`DivergenceGuard`): exit
code 3, ``status: diverged`` and the reason (``diverged``) in ``run.json``, a line on stderr, the
last good checkpoint and ``best/`` kept, no final model. So does the ``ValueError`` torch raises
when NaN parameters reach the policy's distribution within an update, before the guard's check
after it (PPO's next minibatch, SAC's next gradient step); one raised while the parameters are
finite is a defect and propagates. ARS's and DAgger's runs
(:class:`TrainerRun`) end the same way (:meth:`TrainerRun.diverged`), checked after every update.

:func:`train` reads as three steps: :func:`plan_run` checks every input and the folder and
writes nothing; :func:`start_run` builds the envs and the model (restoring a checkpoint) and
only then marks the folder ``running``; :func:`run_training` learns and :func:`report` says how
it ended. Nothing in a run folder is unpickled (``--trust-model`` resumes an old SB3 checkpoint).
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import shlex
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import ballbeam_env
from agents.features import Normalizer, PolicyInterface
from agents.learned import LearnedAgent, make_base_agent
from agents.model_file import MODEL_JSON, MODEL_PT, save_model
from agents.run_record import NORM_FILE, RUN_FILE, ModelFileError, read_json
from ballbeam_env.params import ConfigError
from ballbeam_env.provenance import git_state
from ballbeam_train import jsonio
from ballbeam_train.callbacks import (
    NON_FINITE,
    CheckpointCallback,
    CourseEvalCallback,
    DivergenceGuard,
    ProgressCallback,
    TrainingDiverged,
    is_better,
    note_refused,
    params_finite,
)
from ballbeam_train.checkpoint import (
    CKPT,
    LEGACY_MODEL,
    LEGACY_REPLAY,
    LEGACY_VECNORM,
    CheckpointState,
    inspect_checkpoint,
    restore_checkpoint_model,
    restore_replay_buffer,
    restore_vecnormalize,
    write_checkpoint,
)
from ballbeam_train.config import (
    EvalSettings,
    ResidualSettings,
    TrainConfig,
    check_hardware_mix,
    linear_schedule,
    load_config,
    refuse_history,
)
from ballbeam_train.envs import agent_env_kwargs, make_interface, make_train_env
from ballbeam_train.vec import close_vec_env, make_vec_env

__all__ = [
    "RunOptions",
    "RunPlan",
    "plan_run",
    "train",
    "RunFolderError",
    "EXIT_OK",
    "EXIT_INTERRUPTED",
    "EXIT_DIVERGED",
]

EXIT_OK, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 3, 130
CONFIG_FILE = "config.yaml"
MAX_SEED = 2**32 - 1  # numpy's and SB3's seeds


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
    trust_model: bool = False
    argv: list[str] | None = None
    # called with each validation summary; a returned reason (e.g. "pruned") ends the run early
    # with that status, its policy saved (a hyperparameter study's pruner: ballbeam_train.study)
    on_evaluation: Callable[[dict[str, Any]], str | None] | None = None


def size_overrides(cfg: TrainConfig, opts: RunOptions) -> TrainConfig:
    """``cfg`` with the command line's ``--n-envs`` and ``--timesteps`` (validated) applied."""
    if opts.n_envs is not None:
        if opts.n_envs < 1:
            raise ConfigError(f"--n-envs {opts.n_envs}; allowed an integer >= 1")
        cfg = cfg.replace(n_envs=opts.n_envs)
        check_hardware_mix(cfg, f"--n-envs {opts.n_envs}")
    if opts.timesteps is not None:
        if opts.timesteps < 1:
            raise ConfigError(f"--timesteps {opts.timesteps}; allowed an integer >= 1")
        cfg = cfg.replace(n_timesteps=opts.timesteps)
    return cfg


def resolve_config(opts: RunOptions) -> TrainConfig:
    """The config file with the command line's overrides applied (and validated)."""
    return apply_options(load_config(opts.config, opts.algo), opts)


def apply_options(cfg: TrainConfig, opts: RunOptions) -> TrainConfig:
    """``cfg`` with the command line's overrides applied, and the checks across them (PPO's batch
    within ``n_steps * n_envs``, the residual's agent); :class:`ConfigError` otherwise."""
    cfg = size_overrides(cfg, opts)
    if opts.residual is not None or opts.residual_scale is not None:
        cur = cfg.ballbeam.residual
        name = opts.residual if opts.residual is not None else (cur.agent if cur else None)
        if name is None:
            raise ConfigError("--residual-scale needs --residual NAME (or ballbeam.residual in the config)")
        data: dict[str, Any] = {"agent": name}
        scale = opts.residual_scale if opts.residual_scale is not None else (cur.scale if cur else None)
        if scale is not None:
            data["scale"] = scale
        if cur is not None:
            data.update(zero_init=cur.zero_init, penalty=cur.penalty)
        cfg = cfg.with_ballbeam(residual=ResidualSettings.from_mapping(data))
    ev = dataclasses.asdict(cfg.ballbeam.eval)
    for flag, key, value in (
        ("--eval-freq", "freq", opts.eval_freq),
        ("--eval-episodes", "episodes", opts.eval_episodes),
    ):
        if value is not None:
            try:  # the same check as the config file's ballbeam.eval (no clamping)
                EvalSettings.from_mapping({**ev, key: value})
            except ConfigError as exc:
                raise ConfigError(f"{flag} {value}: {exc}") from None
            ev[key] = value
    cfg = cfg.with_ballbeam(eval=EvalSettings.from_mapping(ev))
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
    tmp.write_text(jsonio.dumps(data, indent=2) + "\n")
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
    if force and not resume:
        return None
    if not run_file.is_file():
        raise RunFolderError(
            f"--out {out} is not empty and holds no train.py run; choose another folder "
            "or pass --force to overwrite it"
        )
    try:
        old = read_json(run_file, "run record")
    except ModelFileError as exc:
        raise RunFolderError(f"--out {out}: {exc}; nothing was changed (--force starts over)") from None
    if not isinstance(old, dict):
        raise RunFolderError(
            f"--out {out}: {run_file} is not a run record (a JSON {type(old).__name__}, not an object); "
            "nothing was changed (--force starts over)"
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
    return old


def check_fresh_folder(out: Path, identity: dict[str, Any], force: bool) -> None:
    """:func:`check_out_folder` for a trainer whose runs cannot be resumed (ARS, DAgger): over a
    run already in ``out``, only ``--force`` is offered."""
    try:
        check_out_folder(out, identity, False, force)
    except RunFolderError as exc:
        raise RunFolderError(
            str(exc).replace("pass --resume to continue it or --force", "pass --force")
        ) from None


def write_run_config(out: Path, algo: str, seed: int, config: dict[str, Any]) -> None:
    """Write ``config`` (a resolved config's YAML form) as the run's ``config.yaml``."""
    (out / CONFIG_FILE).write_text(
        f"# resolved config of this run ({algo}, seed {seed}); the command is in {RUN_FILE}\n"
        + yaml.safe_dump(config, sort_keys=False)
    )


def policy_holder(cfg: TrainConfig, seed: int, device: str, policy_kwargs: dict[str, Any]) -> Any:
    """A PPO model whose policy a trainer of its own fills (ARS, DAgger): built on one training
    env, for the spaces only."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([make_train_env(cfg)])
    return PPO(cfg.policy, env, policy_kwargs=policy_kwargs, seed=seed, device=device, verbose=0)


def _clear_run(out: Path) -> None:
    """Remove a previous run's files from ``out`` (``--force``)."""
    for name in (RUN_FILE, CONFIG_FILE, MODEL_JSON, MODEL_PT, LEGACY_MODEL, NORM_FILE, "evaluations.csv"):
        p = out / name
        if p.is_file():
            p.unlink()
    for name in ("best", CKPT, "tb"):
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)


def _policy_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    from agents.model_file import torch_activations

    pk = {k: (dict(v) if isinstance(v, dict) else v) for k, v in cfg.policy_kwargs.items()}
    if "activation_fn" in pk:
        pk["activation_fn"] = torch_activations()[pk["activation_fn"]]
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


# ---------------------------------------------------------------------------- 1. plan
def _check_device(device: str) -> None:
    """A torch device this machine has (``auto`` lets SB3 choose); :class:`ConfigError` otherwise."""
    if device == "auto":
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(
            f"--device {device!r} is not a torch device; allowed: cpu, cuda, cuda:N, mps, auto"
        ) from None
    available = {
        "cpu": True,
        "cuda": torch.cuda.is_available(),
        "mps": bool(getattr(torch.backends, "mps", None)) and torch.backends.mps.is_available(),
    }
    if not available.get(dev.type, False):
        raise ConfigError(f"--device {device!r}: this machine has no such device; use cpu")


def check_options(opts: RunOptions) -> None:
    """The command-line values the config does not check."""
    seed = opts.seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"--seed {seed}; allowed an integer in [0, {MAX_SEED}]")
    if isinstance(opts.threads, bool) or not isinstance(opts.threads, int) or opts.threads < 1:
        raise ConfigError(f"--threads {opts.threads}; allowed an integer >= 1")
    _check_device(opts.device)


@dataclass
class RunPlan:
    """A checked run, before anything is written: the config, the folder, what is resumed."""

    opts: RunOptions
    cfg: TrainConfig
    out: Path
    identity: dict[str, Any]
    old: dict[str, Any] | None  # the record of the run being resumed
    checkpoint: CheckpointState | None
    iface: PolicyInterface
    env_kwargs: dict[str, Any]  # the env the trained agent expects
    residual: str | None
    argv: list[str] = field(default_factory=list)

    @property
    def command(self) -> str:
        return train_command(self.argv)


def plan_run(opts: RunOptions) -> RunPlan:
    """Check the options, the config and ``--out`` (and its checkpoint on ``--resume``); write nothing."""
    check_options(opts)
    cfg = resolve_config(opts)
    refuse_history(cfg, f"--algo {opts.algo}")
    out = Path(opts.out)
    identity = _identity(cfg, opts.seed)
    old = check_out_folder(out, identity, opts.resume, opts.force)
    ckpt = inspect_checkpoint(out, opts.trust_model) if old is not None else None
    return RunPlan(
        opts=opts,
        cfg=cfg,
        out=out,
        identity=identity,
        old=old,
        checkpoint=ckpt,
        iface=make_interface(cfg),
        env_kwargs=agent_env_kwargs(dict(cfg.env_kwargs)),
        residual=cfg.ballbeam.residual.agent if cfg.ballbeam.residual else None,
        argv=run_argv(opts),
    )


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def run_argv(opts: RunOptions) -> list[str]:
    """The run's command-line arguments: ``opts.argv``, or this process's when ``main`` got none."""
    return list(opts.argv) if opts.argv is not None else sys.argv[1:]


def train_command(argv: list[str]) -> str:
    """The ``train.py`` command line that repeats a run, shell-quoted."""
    return "python train.py " + " ".join(shlex.quote(a) for a in argv)


def fresh_record_fields() -> dict[str, Any]:
    """The fields every new ``run.json`` starts with, whatever trains it: versions, git commit,
    machine, start time and the not-yet-trained status."""
    return {
        "versions": _versions(),
        "git_commit": git_state()[0],
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "started": _now(),
        "status": "running",
        "timesteps": 0,
        "wall_seconds": 0.0,
        "best": None,
    }


def _new_record(plan: RunPlan) -> dict[str, Any]:
    """The ``run.json`` of a new run."""
    cfg, opts = plan.cfg, plan.opts
    return {
        **plan.identity,
        "name": f"{opts.algo}:{plan.out.name}",
        "command": plan.command,
        "argv": plan.argv,
        "config_file": str(opts.config),
        "n_timesteps": cfg.n_timesteps,
        "n_envs": cfg.n_envs,
        "vec": opts.vec,
        "threads": opts.threads,
        "interface": plan.iface.describe(),
        "env_kwargs": plan.env_kwargs,
        "train_env_kwargs": dict(cfg.env_kwargs),
        "residual": plan.residual,
        "normalize_obs": bool(cfg.normalize.get("norm_obs", True)),
        **fresh_record_fields(),
        "resumed": [],
    }


def _run_record(plan: RunPlan) -> dict[str, Any]:
    """The ``run.json`` this run writes: a new one, or the resumed one with this resume appended."""
    if plan.old is None:
        meta = _new_record(plan)
    else:
        meta = dict(plan.old)
        resumed = meta.get("resumed") if isinstance(meta.get("resumed"), list) else []
        meta["resumed"] = [*resumed, {"at": meta.get("timesteps"), "time": _now(), "command": plan.command}]
    meta["status"] = "running"
    meta["n_timesteps"] = plan.cfg.n_timesteps
    return meta


# ---------------------------------------------------------------------------- 2. start
class RunFiles:
    """The run folder while training: the record, the policies, the checkpoint."""

    def __init__(self, plan: RunPlan, model: Any, vecnorm: Any, meta: dict[str, Any]):
        self.plan, self.model, self.vecnorm, self.meta = plan, model, vecnorm, meta
        self.out = plan.out
        self.wall0 = time.perf_counter() - float(meta.get("wall_seconds", 0.0))
        self.evaluator: CourseEvalCallback | None = None

    def normalizer(self) -> Normalizer | None:
        return Normalizer.from_vecnormalize(self.vecnorm)

    def make_agent(self, model: Any, nz: Normalizer | None) -> LearnedAgent:
        plan = self.plan
        base = None
        if plan.residual:
            base = make_base_agent(plan.residual, ballbeam_env.EnvConfig.from_kwargs(**plan.env_kwargs))
        return LearnedAgent(
            model, plan.opts.algo, plan.iface, nz, base, plan.env_kwargs, name=self.meta["name"]
        )

    def update(self, **extra: Any) -> None:
        self.meta["timesteps"] = int(self.model.num_timesteps)
        self.meta["wall_seconds"] = round(time.perf_counter() - self.wall0, 1)
        self.meta.update(extra)
        _write_json(self.out / RUN_FILE, self.meta)

    def save_policy(self, folder: Path) -> None:
        save_model(self.model, folder)
        nz = self.normalizer()
        if nz is not None:
            _write_json(folder / NORM_FILE, nz.to_dict())

    def save_best(self, folder: Path, best: dict[str, Any]) -> None:
        self.save_policy(folder)
        _write_json(folder / "score.json", best)
        self.meta["best"] = best
        self.update()

    def refuse_best(self, summary: dict[str, Any], reason: str) -> None:
        note_refused(self.meta, summary, reason)
        self.update()

    def save_checkpoint(self) -> None:
        ev = self.evaluator
        state = {"timesteps": int(self.model.num_timesteps), "last_eval": ev.last_eval, "best": ev.best}
        write_checkpoint(self.out, self.model, self.vecnorm, state, replay=self.plan.opts.algo != "ppo")
        self.update(checkpoint_timesteps=int(self.model.num_timesteps))


class TrainerRun:
    """The bookkeeping of a run of the project's own trainers (:mod:`ballbeam_train.ars`,
    :mod:`ballbeam_train.imitation`), shared by their run dataclasses, which hold the attributes
    below (``normalizer`` as a field or a property) and may add progress to the record
    (:meth:`progress`)."""

    cfg: Any  # an ARSConfig or a DaggerConfig: the TrainConfig in cfg.train
    out: Path
    model: Any
    meta: dict[str, Any]
    normalizer: Normalizer | None
    best: dict[str, Any] | None
    wall0: float
    cpu0: float

    @property
    def iface(self) -> PolicyInterface:
        return make_interface(self.cfg.train)

    def progress(self) -> dict[str, Any]:
        """The trainer's own counters in the record, written after ``timesteps``."""
        return {}

    def update(self, **extra: Any) -> None:
        """Write ``run.json``: the timesteps, :meth:`progress`, the wall and CPU seconds, ``extra``."""
        self.meta["timesteps"] = int(self.model.num_timesteps)
        self.meta.update(self.progress())
        self.meta["wall_seconds"] = round(time.perf_counter() - self.wall0, 1)
        self.meta["cpu_seconds"] = round(time.process_time() - self.cpu0, 1)
        self.meta.update(extra)
        _write_json(self.out / RUN_FILE, self.meta)

    def finite(self) -> bool:
        """Whether the policy's parameters and its normalisation statistics are all finite."""
        nz = self.normalizer
        stats = () if nz is None else (nz.mean, nz.var)
        return params_finite(self.model) and all(bool(np.isfinite(a).all()) for a in stats)

    def check_finite(self, where: str) -> None:
        """Raise :class:`~ballbeam_train.callbacks.TrainingDiverged` (``NON_FINITE`` and ``where``)
        unless the policy is :meth:`finite`."""
        if not self.finite():
            raise TrainingDiverged(f"{NON_FINITE} {where}")

    def save_policy(self, folder: Path) -> None:
        """Write the policy (model files, ``normalization.json``) into ``folder``; a non-finite one
        is never written (:meth:`check_finite` raises first)."""
        self.check_finite(f"when saving the policy in {folder}")
        save_model(self.model, folder)
        _write_json(folder / NORM_FILE, self.normalizer.to_dict())

    def diverged(self, exc: TrainingDiverged) -> int:
        """End a run whose policy became non-finite, as :func:`run_training` ends a diverged PPO,
        SAC or TD3 run: ``status: diverged`` and the reason in ``run.json``, a line on stderr, no
        final model in the folder (the last validated policy ARS keeps there is removed) and
        ``best/`` as it was; returns :data:`EXIT_DIVERGED`."""
        for name in (MODEL_JSON, MODEL_PT, NORM_FILE):
            if (self.out / name).is_file():
                (self.out / name).unlink()
        self.update(status="diverged", diverged=str(exc))
        best = self.out / "best"
        kept = f"the best model is in {best}" if self.best is not None else "no validation was kept in best/"
        print(
            f"training diverged: {exc}. Stopped; no final model was saved, {kept}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_DIVERGED

    def keep_if_best(self, summary: dict[str, Any], finite: bool) -> bool:
        """Whether the validation ``summary`` became the best: it beats the best so far (fewer runs
        stopped, then a lower mean of the others) and the policy's parameters are ``finite``. Its
        policy is then in ``best/`` with ``best/score.json``, and ``best`` in the record; a better
        one with non-finite parameters is refused (:func:`~ballbeam_train.callbacks.note_refused`)."""
        if not is_better(summary, self.best):
            return False
        if not finite:
            note_refused(self.meta, summary, NON_FINITE)
            return False
        keys = ("iteration", "timesteps", "mean", "std", "failed", "finite_mean", "totals")
        self.best = {k: summary[k] for k in keys}
        self.save_policy(self.out / "best")
        _write_json(self.out / "best" / "score.json", self.best)
        self.meta["best"] = self.best
        return True


def _normalized(plan: RunPlan, venv: Any) -> tuple[Any, Any]:
    """The training env (VecNormalize-wrapped if the config normalises) and the VecNormalize."""
    from stable_baselines3.common.vec_env import VecNormalize

    norm = dict(plan.cfg.normalize)
    if not (norm.get("norm_obs", True) or norm.get("norm_reward", False)):
        return venv, None
    ckpt = plan.checkpoint
    if ckpt is not None and ckpt.legacy and (ckpt.folder / LEGACY_VECNORM).is_file():
        vecnorm = VecNormalize.load(str(ckpt.folder / LEGACY_VECNORM), venv)  # --trust-model: a pickle
        vecnorm.training = True
        return vecnorm, vecnorm
    vecnorm = VecNormalize(venv, gamma=plan.cfg.hyperparams.get("gamma", 0.99), **norm)
    if ckpt is not None:
        restore_vecnormalize(vecnorm, ckpt.folder)
    return vecnorm, vecnorm


def _model(plan: RunPlan, env: Any) -> Any:
    """The model of a new run, or the resumed run's model with its checkpoint restored."""
    from stable_baselines3 import PPO, SAC, TD3

    algo_cls = {"ppo": PPO, "sac": SAC, "td3": TD3}[plan.opts.algo]
    ckpt, opts, tb = plan.checkpoint, plan.opts, str(plan.out / "tb")
    if ckpt is not None and ckpt.legacy:  # --trust-model: SB3's pickles
        model = algo_cls.load(
            str(ckpt.folder / LEGACY_MODEL), env=env, device=opts.device, tensorboard_log=tb
        )
        if opts.algo != "ppo" and (ckpt.folder / LEGACY_REPLAY).is_file():
            model.load_replay_buffer(str(ckpt.folder / LEGACY_REPLAY))
        return model
    model = algo_cls(
        plan.cfg.policy,
        env,
        policy_kwargs=_policy_kwargs(plan.cfg),
        tensorboard_log=tb,
        seed=opts.seed,
        device=opts.device,
        verbose=0,
        **_hyperparams(plan.cfg),
    )
    if ckpt is not None:
        restore_checkpoint_model(model, ckpt.folder, opts.device)
        if opts.algo != "ppo":
            restore_replay_buffer(model, ckpt.folder)
    elif plan.cfg.ballbeam.residual is not None and plan.cfg.ballbeam.residual.zero_init:
        zero_last_layer(model, opts.algo)
    return model


def zero_last_layer(model: Any, algo: str) -> None:
    """Zero the weights and bias of the layer giving the policy's (mean) action, so that the
    deterministic action is 0 (tanh-squashed for SAC and TD3); TD3's target actor is synced."""
    import torch
    import torch.nn as nn

    if algo == "ppo":
        layer = model.policy.action_net
    elif algo == "sac":
        layer = model.actor.mu
    else:  # td3: mu is Sequential(..., Linear, Tanh)
        layer = [m for m in model.actor.mu.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.zero_()
    if algo == "td3":
        model.actor_target.load_state_dict(model.actor.state_dict())


def start_run(plan: RunPlan, venv: Any) -> RunFiles:
    """Build the model on ``venv`` (restoring the checkpoint), then mark the folder ``running``.

    A checkpoint that does not load raises before ``run.json`` is touched.
    """
    env, vecnorm = _normalized(plan, venv)
    model = _model(plan, env)
    if plan.old is None:
        plan.out.mkdir(parents=True, exist_ok=True)
        write_run_config(plan.out, plan.opts.algo, plan.opts.seed, plan.cfg.to_yaml_dict())
    files = RunFiles(plan, model, vecnorm, _run_record(plan))
    _write_json(plan.out / RUN_FILE, files.meta)
    return files


# ---------------------------------------------------------------------------- 3. run and report
def _callbacks(files: RunFiles) -> list[Any]:
    plan, ckpt = files.plan, files.plan.checkpoint
    done = int(files.model.num_timesteps)
    files.evaluator = CourseEvalCallback(
        files.make_agent,
        files.normalizer,
        plan.env_kwargs,
        plan.cfg.ballbeam.eval,
        plan.out,
        files.save_best,
        files.refuse_best,
        best=jsonio.summary_from_json(
            ckpt.best if ckpt is not None and ckpt.best is not None else files.meta.get("best")
        ),
        last_eval=ckpt.last_eval if ckpt is not None else 0,
        on_evaluation=plan.opts.on_evaluation,
    )
    callbacks = [
        DivergenceGuard(),
        CheckpointCallback(plan.cfg.ballbeam.checkpoint_freq, files.save_checkpoint, last=done),
        files.evaluator,
    ]
    if plan.opts.progress:
        callbacks.append(ProgressCallback(plan.cfg.n_timesteps, done, files.evaluator))
    return callbacks


def run_training(files: RunFiles) -> int:
    """Learn the remaining timesteps; returns the exit code (Ctrl-C and divergence included)."""
    plan, model = files.plan, files.model
    done, total = int(model.num_timesteps), plan.cfg.n_timesteps
    callbacks = _callbacks(files)
    if total - done <= 0:
        print(f"{plan.out}: the run is already complete ({done} of {total} timesteps)")
        files.update(status="finished")
        return EXIT_OK
    if plan.old is None:
        files.save_checkpoint()  # a good checkpoint exists from the start
    try:
        model.learn(
            total_timesteps=total - done,
            callback=callbacks,
            reset_num_timesteps=plan.old is None,
            tb_log_name="run",
            progress_bar=False,
        )
    except KeyboardInterrupt:
        if params_finite(model):
            files.save_checkpoint()
        files.update(status="interrupted")
        for cb in callbacks:
            if isinstance(cb, ProgressCallback) and cb.bar is not None:
                cb.bar.close()
        print(
            f"\ninterrupted at timestep {model.num_timesteps}: checkpoint saved in {plan.out / CKPT}; "
            f"continue with --resume",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    except TrainingDiverged as exc:
        return _diverged(files, str(exc))
    except ValueError as exc:
        if params_finite(model):  # a defect, not a divergence: it surfaces
            raise
        # torch's Normal refuses NaN parameters within an update, before DivergenceGuard checks
        # them after it: at PPO's next minibatch, at SAC's next gradient step
        why = str(exc).split("\n")[0]
        return _diverged(files, f"{NON_FINITE} at timestep {model.num_timesteps} ({why})")
    files.save_policy(plan.out)
    files.save_checkpoint()
    stopped = files.evaluator.stopped
    files.update(status=stopped or "finished", finished=_now())
    if stopped:
        print(f"{plan.out}: stopped ({stopped}) at {model.num_timesteps} timesteps")
    else:
        report(files)
    return EXIT_OK


def _diverged(files: RunFiles, reason: str) -> int:
    """End a diverged PPO, SAC or TD3 run: ``status: diverged`` and ``reason`` in ``run.json``,
    a line on stderr, the last good checkpoint and ``best/`` kept; returns :data:`EXIT_DIVERGED`."""
    out = files.plan.out
    files.update(status="diverged", diverged=reason)
    print(
        f"training diverged: {reason}. Stopped; the last good checkpoint "
        f"({files.meta.get('checkpoint_timesteps')} timesteps) is kept in {out / CKPT}, "
        f"the best model in {out / 'best'}",
        file=sys.stderr,
    )
    return EXIT_DIVERGED


def report(files: RunFiles) -> None:
    """One line on a finished run: timesteps, wall time, the best validation score."""
    best = files.evaluator.best or {}
    print(
        f"{files.out}: {files.model.num_timesteps} timesteps in {files.meta['wall_seconds']:.0f} s; best "
        f"validation score {best.get('finite_mean', math.nan):.4g} ({best.get('failed')} of "
        f"{files.plan.cfg.ballbeam.eval.episodes} runs stopped) at {best.get('timesteps')} timesteps"
    )


def train(opts: RunOptions) -> int:
    """Run (or resume) one training; returns the exit code (0, 3 diverged, 130 interrupted).

    Bad options, configs, folders and checkpoints raise :class:`ConfigError` before anything in
    ``--out`` changes.
    """
    import torch
    from stable_baselines3.common.utils import set_random_seed

    plan = plan_run(opts)
    if plan.old is None and opts.force:
        _clear_run(plan.out)
    torch.set_num_threads(opts.threads)
    set_random_seed(opts.seed)
    venv = make_vec_env(plan.cfg, opts.seed, opts.vec, plan.residual)
    try:
        return run_training(start_run(plan, venv))
    finally:
        close_vec_env(venv)
