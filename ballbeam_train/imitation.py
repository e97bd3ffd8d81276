"""Imitation of a classical agent (DAgger) into a plain stable-baselines3 policy.

    python train.py --algo dagger --config configs/dagger.yaml --seed 0 --out runs/dagger-0

The learner is PPO's ``MlpPolicy`` (its actor; the critic is left untrained) on the same features
(:class:`agents.features.PolicyInterface`) and observation normalisation as a PPO run; at run time
it is a neural network from the observation to the voltage, with no classical controller inside.
It is trained by behaviour cloning with DAgger relabelling (Ross, Gordon and Bagnell 2011):

1. iteration 0: the expert (a classical preset, ``preview_lqr`` by default, without its safety
   filter) drives the training envs; every visited observation is stored with the expert's voltage;
2. the actor's mean is regressed on every stored pair so far (mean squared error in the policy's
   action unit, Adam);
3. iteration ``i > 0``: at every step and in every env the expert acts with probability
   ``beta_i = beta0 * beta_decay**i`` and the learner otherwise, so the new samples come from
   the states the learner itself reaches; they are labelled with the expert's voltage there and
   added to the data (back to 2).

The expert must be a function of the observation the env gives (``preview_lqr`` is: the EKF
estimate, the reference and its preview; see :mod:`agents.preview`), otherwise the labels are not
something the policy can learn. After each iteration the policy is scored on the validation runs
(``ballbeam.eval``: ``random`` references on seeds 9000+, from the course's start); the best
is kept in ``best/``, which ``agents.load`` prefers (a better one whose parameters are not finite
is refused: :meth:`~ballbeam_train.run.TrainerRun.keep_if_best`).

The run folder is a ``train.py`` run folder: ``run.json`` (``algo: ppo``, ``trainer: dagger``),
``config.yaml``, ``model.json`` + ``model.pt`` + ``normalization.json`` (the safe format of
:mod:`agents.model_file`), ``best/``, ``evaluations.csv`` (one row per iteration; ``best`` 1 where
it was saved in ``best/``), all written as the run goes. ``n_timesteps`` is the number of env
samples collected in all, split evenly over ``imitation.iterations``. A fit that makes the
policy's parameters non-finite stops the run as diverged, before that policy is validated or
written (:meth:`~ballbeam_train.run.TrainerRun.diverged`: exit code 3, ``status: diverged`` in
``run.json``, ``best/`` kept, no final model, as PPO's).

The config is a PPO config (the same keys, validated by :mod:`ballbeam_train.config`) without
PPO's own hyperparameters, plus an ``imitation:`` section (:class:`ImitationSettings`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray

import ballbeam_env
from agents.features import Normalizer, PolicyInterface
from agents.learned import LearnedAgent, make_base_agent
from ballbeam_env.params import ConfigError
from ballbeam_env.yaml_io import read_yaml
from ballbeam_train import jsonio
from ballbeam_train.callbacks import TrainingDiverged
from ballbeam_train.config import (
    ENV_ID,
    EvalSettings,
    TrainConfig,
    config_digest,
    parse_config,
    refuse_history,
    section_mapping,
    section_number,
)
from ballbeam_train.envs import TRAIN_SEED_OFFSET, agent_env_kwargs, make_interface
from ballbeam_train.evaluation import course_scores, summarize
from ballbeam_train.native import StartStateVectorEnv
from ballbeam_train.run import (
    EXIT_INTERRUPTED,
    EXIT_OK,
    RunOptions,
    TrainerRun,
    _clear_run,
    _now,
    _policy_kwargs,
    check_fresh_folder,
    check_options,
    fresh_record_fields,
    policy_holder,
    run_argv,
    size_overrides,
    train_command,
    write_run_config,
)

__all__ = [
    "ImitationSettings",
    "DaggerConfig",
    "load_dagger_config",
    "parse_dagger_config",
    "ExpertCollector",
    "actor_mean",
    "fit_actor",
    "train_dagger",
    "TRAINER",
]

TRAINER = "dagger"
_OWNER = "imitation"


@dataclass(frozen=True)
class ImitationSettings:
    """The ``imitation:`` section of a DAgger config.

    The expert acts with probability ``beta0 * beta_decay**i`` in iteration ``i`` (per env and
    step), the learner otherwise; ``action_noise`` adds Gaussian noise of that standard deviation
    (V) to every voltage applied while collecting (the labels stay the expert's noise-free
    voltage), so that the data also covers the states next to the driver's path.
    """

    expert: str = "preview_lqr"  # a classical agent preset (run without its safety filter)
    iterations: int = 8
    beta0: float = 1.0
    beta_decay: float = 0.5
    action_noise: float = 0.0  # V
    gradient_steps: int = 2000  # Adam steps on the aggregated data after each iteration
    batch_size: int = 512
    learning_rate: float = 1e-3
    final_learning_rate: float = 1e-4  # linear decay over all gradient steps to this value
    max_samples: int = 2_000_000  # the aggregated data keeps at most this many (the newest)

    @classmethod
    def from_mapping(cls, data: Any) -> ImitationSettings:
        return cls(**{k: _check_setting(k, v) for k, v in section_mapping(_OWNER, data, cls).items()})


_INT_RANGES = {
    "iterations": (1, 10_000),
    "gradient_steps": (0, 10**8),
    "batch_size": (1, 10**7),
    "max_samples": (1, 10**9),
}
_FLOAT_RANGES = {  # (lo, hi, lo_open)
    "beta0": (0.0, 1.0, False),
    "beta_decay": (0.0, 1.0, False),
    "action_noise": (0.0, 20.0, False),
    "learning_rate": (0.0, 1.0, True),
    "final_learning_rate": (0.0, 1.0, False),
}


def _check_setting(key: str, value: Any) -> Any:
    if key == "expert":
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{_OWNER}.expert must be the name of a classical agent preset, got {value!r}")
        return value
    return section_number(_OWNER, key, value, _INT_RANGES, _FLOAT_RANGES)


@dataclass(frozen=True)
class DaggerConfig:
    """A validated DAgger config: the policy, env and features of a PPO config, and the imitation."""

    train: TrainConfig
    imitation: ImitationSettings

    def to_yaml_dict(self) -> dict[str, Any]:
        out = self.train.to_yaml_dict()
        out[ENV_ID]["imitation"] = dataclasses.asdict(self.imitation)
        return out

    def digest(self, budget: bool = True) -> str:
        cfg = self if budget else dataclasses.replace(self, train=self.train.replace(n_timesteps=1))
        return config_digest(TRAINER, cfg.to_yaml_dict())


def parse_dagger_config(data: Any, source: str = "config") -> DaggerConfig:
    """Validate a loaded DAgger YAML document (``{"BallBeam-v0": {..., "imitation": {...}}}``)."""
    if not isinstance(data, Mapping) or not isinstance(data.get(ENV_ID), Mapping):
        raise ConfigError(f"{source}: expected a mapping with the key {ENV_ID!r} holding a mapping")
    body = dict(data[ENV_ID])
    imitation = ImitationSettings.from_mapping(body.pop("imitation", None))
    train = parse_config({**data, ENV_ID: body}, "ppo", source)
    refuse_history(train, "--algo dagger")
    if train.hyperparams:
        raise ConfigError(
            f"{source}: {sorted(train.hyperparams)} are PPO's hyperparameters; a DAgger config takes "
            "none (its learning settings are in the imitation section)"
        )
    if train.ballbeam.residual is not None:
        raise ConfigError(f"{source}: ballbeam.residual: DAgger trains plain policies only")
    from agents.presets import available

    if imitation.expert not in available():
        raise ConfigError(
            f"{source}: imitation.expert = {imitation.expert!r} is not a classical agent preset; "
            f"available: {available()}"
        )
    return DaggerConfig(train, imitation)


def load_dagger_config(path: str | Path) -> DaggerConfig:
    """Read and validate a DAgger config file (strict ``safe_load``; never ``eval``)."""
    return parse_dagger_config(read_yaml(path), str(path))


# ---------------------------------------------------------------------------- the learner
def actor_mean(policy: Any, x: Any) -> Any:
    """The deterministic action (before clipping) of an SB3 ``ActorCriticPolicy`` for features ``x``."""
    features = policy.extract_features(x, policy.pi_features_extractor)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


def actor_parameters(policy: Any) -> list[Any]:
    """The parameters the actor's mean depends on (not the critic's, not ``log_std``)."""
    mods = (policy.pi_features_extractor, policy.mlp_extractor.policy_net, policy.action_net)
    return [p for m in mods for p in m.parameters()]


def learner_volts(
    policy: Any, normalizer: Normalizer, iface: PolicyInterface
) -> Callable[[NDArray], NDArray]:
    """The learner's voltages for a batch of features (its deterministic action, as volts)."""
    import torch

    def act(feats: NDArray) -> NDArray:
        with torch.no_grad():
            a = actor_mean(policy, torch.as_tensor(normalizer(feats)))
        return iface.volts(a.numpy())

    return act


def fit_normalizer(x: NDArray, clip: float = 10.0) -> Normalizer:
    """Normalisation statistics of the features ``x`` (a variance floor keeps constant ones finite)."""
    x = np.asarray(x, dtype=np.float64)
    return Normalizer(x.mean(axis=0), np.maximum(x.var(axis=0), 1e-6), clip)


@dataclass
class ActorFit:
    """Adam on the actor's mean, with its learning rate decayed linearly over ``total_steps``."""

    policy: Any
    settings: ImitationSettings
    total_steps: int
    done: int = 0
    optimizer: Any = None

    def __post_init__(self) -> None:
        import torch

        self.optimizer = torch.optim.Adam(actor_parameters(self.policy), lr=self.settings.learning_rate)

    def lr(self) -> float:
        s = self.settings
        frac = min(self.done / max(self.total_steps, 1), 1.0)
        return s.learning_rate + frac * (s.final_learning_rate - s.learning_rate)


def fit_actor(fit: ActorFit, x: NDArray, y: NDArray, steps: int, rng: np.random.Generator) -> float:
    """``steps`` minibatch steps of mean squared error between the actor's mean and ``y`` (policy
    units) on normalised features ``x``; returns the mean loss of the last quarter of the steps."""
    import torch

    policy = fit.policy
    policy.set_training_mode(True)
    xt = torch.as_tensor(np.asarray(x, dtype=np.float32))
    yt = torch.as_tensor(np.asarray(y, dtype=np.float32).reshape(-1, 1))
    losses = []
    batch = min(fit.settings.batch_size, len(xt))
    for _ in range(steps):
        for group in fit.optimizer.param_groups:
            group["lr"] = fit.lr()
        idx = torch.as_tensor(rng.integers(0, len(xt), batch))
        loss = torch.nn.functional.mse_loss(actor_mean(policy, xt[idx]), yt[idx])
        fit.optimizer.zero_grad()
        loss.backward()
        fit.optimizer.step()
        fit.done += 1
        losses.append(loss.item())
    policy.set_training_mode(False)
    tail = losses[len(losses) * 3 // 4 :]
    return float(np.mean(tail)) if tail else math.nan


# ---------------------------------------------------------------------------- the data
class ExpertCollector:
    """The training envs (native vector env, the config's start states) and the expert labelling them.

    Episodes run on across iterations; env ``i`` draws its references from the training seeds
    (``TRAIN_SEED_OFFSET + 1000 seed + i``), disjoint from validation and evaluation.
    """

    def __init__(self, cfg: TrainConfig, expert: str, seed: int):
        kwargs = dict(cfg.env_kwargs)
        env_cfg = ballbeam_env.EnvConfig.from_kwargs(**kwargs)
        self.iface = make_interface(cfg)
        self.n = cfg.n_envs
        self.u_max = env_cfg.limits.u_max
        self.venv = StartStateVectorEnv(
            num_envs=self.n,
            max_episode_steps=env_cfg.n_steps,
            autoreset_mode=AutoresetMode.SAME_STEP,
            start=cfg.ballbeam.start,
            **kwargs,
        )
        self.expert = make_base_agent(expert, env_cfg)
        self.obs, _ = self.venv.reset(seed=TRAIN_SEED_OFFSET + 1000 * seed)
        self.starts = np.ones(self.n, bool)
        self.episodes_ended = 0
        self.episodes_stopped = 0  # ended early (the ball off the beam, the servo at a stop)

    def collect(
        self,
        n_samples: int,
        learner: Callable[[NDArray], NDArray] | None,
        beta: float,
        noise: float,
        rng: np.random.Generator,
    ) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
        """At least ``n_samples`` (features, expert voltage) pairs along the mixed policy's path."""
        steps = max(1, math.ceil(n_samples / self.n))
        x = np.empty((steps * self.n, self.iface.size), dtype=np.float32)
        y = np.empty(steps * self.n)
        for k in range(steps):
            rows = slice(k * self.n, (k + 1) * self.n)
            u_e, _ = self.expert.predict(self.obs, episode_start=self.starts, deterministic=True)
            u_e = np.asarray(u_e, dtype=np.float64).reshape(self.n)
            feats = self.iface.features(self.obs)
            x[rows], y[rows] = feats, u_e
            u = u_e
            if learner is not None and beta < 1.0:
                u = np.where(rng.random(self.n) < beta, u_e, learner(feats))
            if noise > 0.0:
                u = u + noise * rng.standard_normal(self.n)
            u = np.clip(u, -self.u_max, self.u_max)
            self.obs, _, term, trunc, _ = self.venv.step(u.reshape(self.n, 1))
            self.starts = np.logical_or(term, trunc)
            self.episodes_ended += int(self.starts.sum())
            self.episodes_stopped += int(np.sum(term))
        return x, y

    def close(self) -> None:
        self.venv.close()


# ---------------------------------------------------------------------------- the run
def resolve_dagger_config(opts: RunOptions) -> DaggerConfig:
    """The config file with the command line's overrides (``--timesteps``, ``--n-envs``,
    ``--eval-episodes``); options DAgger has no use for are refused."""
    for flag, value in (
        ("--residual", opts.residual),
        ("--residual-scale", opts.residual_scale),
        ("--eval-freq", opts.eval_freq),
    ):
        if value is not None:
            raise ConfigError(f"{flag}: not an option of --algo dagger (it validates after every iteration)")
    if opts.resume:
        raise ConfigError("--resume: a DAgger run is not resumable; start it again (--force)")
    if opts.vec not in ("auto", "native"):
        raise ConfigError(f"--vec {opts.vec}: DAgger collects on the native vector env only")
    cfg = load_dagger_config(opts.config)
    train = size_overrides(cfg.train, opts)
    if opts.eval_episodes is not None:
        ev = {**dataclasses.asdict(train.ballbeam.eval), "episodes": opts.eval_episodes}
        try:
            train = train.with_ballbeam(eval=EvalSettings.from_mapping(ev))
        except ConfigError as exc:
            raise ConfigError(f"--eval-episodes {opts.eval_episodes}: {exc}") from None
    return dataclasses.replace(cfg, train=train)


@dataclass
class DaggerRun(TrainerRun):
    """One DAgger run's folder, model and bookkeeping."""

    opts: RunOptions
    cfg: DaggerConfig
    out: Path
    model: Any
    meta: dict[str, Any]
    normalizer: Normalizer | None = None
    best: dict[str, Any] | None = None
    wall0: float = dataclasses.field(default_factory=time.perf_counter)
    cpu0: float = dataclasses.field(default_factory=time.process_time)

    def agent(self) -> LearnedAgent:
        env_kwargs = self.meta["env_kwargs"]
        return LearnedAgent(
            self.model.policy, "ppo", self.iface, self.normalizer, None, env_kwargs, self.meta["name"]
        )

    def validate(self, iteration: int, loss: float, beta: float) -> dict[str, Any]:
        """Score the policy on the validation runs; keep it in ``best/`` if it is the best so far."""
        ev = self.cfg.train.ballbeam.eval
        seeds = [ev.seed + i for i in range(ev.episodes)]
        t0 = time.perf_counter()
        results = course_scores(self.agent(), self.meta["env_kwargs"], seeds, duration=ev.duration)
        s: dict[str, Any] = summarize(results)
        s.update(
            iteration=iteration,
            timesteps=int(self.model.num_timesteps),
            totals=[r["total"] for r in results],
            loss=loss,
            beta=beta,
            seconds=time.perf_counter() - t0,
        )
        kept = self.keep_if_best(s, finite=self.finite())
        self._row(s, kept)
        return s

    def _row(self, s: dict[str, Any], kept: bool) -> None:
        path = self.out / "evaluations.csv"
        first = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.writer(f)
            if first:
                w.writerow(["iteration", "timesteps", "beta", "loss", "mean_total", "runs_stopped",
                            "mean_total_finite", "best", "totals"])  # fmt: skip
            w.writerow([s["iteration"], s["timesteps"], s["beta"], s["loss"], s["mean"], s["failed"],
                        s["finite_mean"], int(kept), jsonio.dumps(s["totals"])])  # fmt: skip


def _new_record(opts: RunOptions, cfg: DaggerConfig, out: Path, identity: dict[str, Any]) -> dict[str, Any]:
    argv = run_argv(opts)
    train = cfg.train
    return {
        **identity,
        "algo": "ppo",  # the policy's class: agents.load and PPO fine-tuning read it as PPO's
        "trainer": TRAINER,
        "expert": cfg.imitation.expert,
        "name": f"{TRAINER}:{out.name}",
        "command": train_command(argv),
        "argv": argv,
        "config_file": str(opts.config),
        "n_timesteps": train.n_timesteps,
        "n_envs": train.n_envs,
        "vec": "native",
        "threads": opts.threads,
        "interface": make_interface(train).describe(),
        "env_kwargs": agent_env_kwargs(dict(train.env_kwargs)),
        "train_env_kwargs": dict(train.env_kwargs),
        "residual": None,
        "normalize_obs": True,
        **fresh_record_fields(),
    }


def start_dagger(opts: RunOptions) -> DaggerRun:
    """Check everything, then create the run folder and the model (nothing is written on bad input)."""
    check_options(opts)
    cfg = resolve_dagger_config(opts)
    if not cfg.train.normalize.get("norm_obs", True):
        raise ConfigError("normalize.norm_obs: false; DAgger always normalises the features")
    out = Path(opts.out)
    identity = {"trainer": TRAINER, "seed": opts.seed, "config_digest": cfg.digest(budget=False)}
    check_fresh_folder(out, identity, opts.force)
    model = policy_holder(cfg.train, opts.seed, opts.device, _policy_kwargs(cfg.train))  # the learner
    if opts.force:
        _clear_run(out)
    out.mkdir(parents=True, exist_ok=True)
    write_run_config(out, "dagger", opts.seed, cfg.to_yaml_dict())
    run = DaggerRun(opts, cfg, out, model, _new_record(opts, cfg, out, identity))
    run.update()
    return run


def _iterate(run: DaggerRun, collector: ExpertCollector, rng: np.random.Generator) -> None:
    """The DAgger iterations (module docstring), each validated and written; raises
    :class:`~ballbeam_train.callbacks.TrainingDiverged` as soon as a fit makes the policy non-finite."""
    s = run.cfg.imitation
    total = run.cfg.train.n_timesteps
    per_iter = max(1, total // s.iterations)
    fit = ActorFit(run.model.policy, s, s.gradient_steps * s.iterations)
    vpu, bound = run.iface.volts_per_unit, run.iface.action_bound
    xs: list[NDArray] = []
    ys: list[NDArray] = []
    for it in range(s.iterations):
        beta = s.beta0 * s.beta_decay**it
        learner = (
            None if run.normalizer is None else learner_volts(run.model.policy, run.normalizer, run.iface)
        )
        x, y = collector.collect(per_iter, learner, beta if learner is not None else 1.0, s.action_noise, rng)
        if run.normalizer is None:
            run.normalizer = fit_normalizer(x)
        xs.append(run.normalizer(x))
        ys.append(np.clip(y / vpu, -bound, bound))
        while sum(len(a) for a in xs) - len(xs[0]) >= s.max_samples:
            xs.pop(0), ys.pop(0)
        run.model.num_timesteps += len(x)
        loss = fit_actor(fit, np.concatenate(xs), np.concatenate(ys), s.gradient_steps, rng)
        run.check_finite(f"after the fit of iteration {it} ({run.model.num_timesteps} samples)")
        summary = run.validate(it, loss, beta)
        run.update(iterations_done=it + 1, episodes_stopped_in_training=collector.episodes_stopped)
        best = run.best or {}
        print(
            f"dagger {it + 1}/{s.iterations}: {run.model.num_timesteps} samples, beta {beta:.3g}, "
            f"loss {loss:.3g}; validation {summary['finite_mean']:.4g} ({summary['failed']} of "
            f"{summary['n']} stopped), best {best.get('finite_mean', math.inf):.4g}; "
            f"{run.meta['wall_seconds']:.0f} s",
            flush=True,
        )


def train_dagger(opts: RunOptions) -> int:
    """One DAgger run (module docstring); returns the exit code (0, 3 diverged, 130 on Ctrl-C).

    Bad options and configs raise :class:`ConfigError` before anything in ``--out`` changes.
    """
    import torch
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(opts.threads)
    set_random_seed(opts.seed)
    run = start_dagger(opts)
    collector = ExpertCollector(run.cfg.train, run.cfg.imitation.expert, opts.seed)
    rng = np.random.default_rng(opts.seed)
    try:
        _iterate(run, collector, rng)
        run.save_policy(run.out)
    except KeyboardInterrupt:
        if run.normalizer is None:  # before the first fit: no policy to save
            said = "no policy was fitted yet, nothing was saved"
        elif not run.finite():  # Ctrl-C within a fit gone non-finite
            said = "the policy so far has non-finite parameters and was not saved"
        else:
            run.save_policy(run.out)
            said = f"the policy so far is saved in {run.out}"
        run.update(status="interrupted")
        print(f"\ninterrupted: {said}", flush=True)
        return EXIT_INTERRUPTED
    except TrainingDiverged as exc:
        return run.diverged(exc)
    finally:
        collector.close()
    run.update(status="finished", finished=_now())
    best = run.best or {}
    print(
        f"{run.out}: {run.model.num_timesteps} samples in {run.meta['wall_seconds']:.0f} s "
        f"({run.meta['cpu_seconds']:.0f} s CPU); best validation score {best.get('finite_mean', math.nan):.4g} "
        f"({best.get('failed')} of {run.cfg.train.ballbeam.eval.episodes} runs stopped) after iteration "
        f"{best.get('iteration', -1) + 1}",
        flush=True,
    )
    return EXIT_OK
