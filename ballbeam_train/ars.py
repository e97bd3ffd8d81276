"""Augmented Random Search (ARS) of a linear (or small tanh MLP) residual on a classical agent.

    python train.py --algo ars --config configs/ars_vc_hw.yaml --seed 0 --out runs/ars-vc-hw-0

The policy is a bounded linear correction of a classical agent (``ballbeam.residual``,
``preview_vc_hw`` in the shipped config, run without its safety filter)::

    u = clip(u_agent + scale * clip(w . x + c, -1, 1), -u_max, u_max),
    x = clip((f(obs) - mu) / sqrt(var + eps), -10, 10)

with ``f`` the residual policies' features (:class:`agents.features.PolicyInterface`: the state
estimate, the tracking error, the reference's derivatives, the preview, the last voltage and the
agent's own voltage, and optionally features with memory, ``ballbeam.features.history``) and
``(mu, var)`` their running statistics. ``theta = (w, c)`` starts at zero: iteration 0 *is* the
classical agent. With ``ballbeam.residual.acts_on: command`` the correction is added to the
agent's command before its voltage stage (the hardware trackers' deadzone band and inversion):
``u = clip(stage(u_cmd + scale * a), -u_max, u_max)``. With ``ars.hidden`` the correction is a
tanh MLP, ``a = clip(w . h(x) + c, -1, 1)``, its hidden weights drawn ``N(0, 1 / inputs)`` and
its output layer zero at the start (:class:`PolicyShape`), so that iteration 0 is still the agent. The policy is deterministic throughout; the search explores
in parameter space (Mania, Guy and Recht 2018, "Simple random search provides a competitive
approach to reinforcement learning", algorithm V2-t). Each iteration:

1. draw ``N`` directions ``delta_k ~ N(0, I)`` (``ars.directions``);
2. run ``theta + nu delta_k`` and ``theta - nu delta_k`` (``ars.noise`` = nu) on the same
   episodes (common random numbers: the same plants, references and sensor noise for both signs
   and for every direction), on every hardware configuration of ``ars.hardware`` (one native
   vector env each), ``ars.episodes`` episodes per configuration; the return of a run is minus
   its course score ``J_total`` (an episode that stops early scores ``ars.stop_penalty``);
3. keep the ``b`` directions with the best ``max(r+, r-)`` (``ars.top``) and step
   ``theta += alpha / (b sigma_R) sum_k (r+_k - r-_k) delta_k`` (``ars.step_size`` = alpha,
   ``sigma_R`` the standard deviation of the ``2 b`` returns kept);
4. add the features visited this iteration to the running statistics (V2: the states normalised
   by them; the statistics used by an iteration are fixed during it).

Every ``ars.eval_every`` iterations (and at iteration 0) the current policy is scored on the
validation runs (``ballbeam.eval``: seeds 9000-9999 only, on every configuration, from the
training start ``x0``); the best (fewest early stops, then lowest mean score) is kept in ``best/``,
which ``agents.load`` prefers (a better one whose parameters are not finite is refused:
:meth:`~ballbeam_train.run.TrainerRun.keep_if_best`).

The policy is saved as PPO's ``MlpPolicy`` with no hidden layer (``net_arch: {pi: [], vf: []}``;
``pi: ars.hidden`` for an MLP), whose deterministic action is exactly the search's; the run
record says ``algo: ppo, trainer: ars``, as DAgger's does, so that ``agents.load`` and ``evaluate.py --agents
ppo:RUN`` read it like any other run (the safe format of :mod:`agents.model_file`: JSON and
tensors loaded with ``weights_only``). The run folder holds ``run.json``, ``config.yaml``,
``model.json`` + ``model.pt`` + ``normalization.json`` (the last validated policy, rewritten at
every validation), ``best/``, ``evaluations.csv`` (one row per validation; ``best`` 1 where it
was saved in ``best/``) and ``iterations.csv`` (one row per iteration), all written as the run
goes. A run is not resumable. An update that makes ``theta`` or the feature statistics
non-finite stops the run as diverged, before that policy is validated or written
(:meth:`~ballbeam_train.run.TrainerRun.diverged`: exit code 3, ``status: diverged`` in
``run.json``, ``best/`` kept and the last validated policy removed: no final model, as PPO's).

The config is a residual PPO config (:mod:`ballbeam_train.config`: env, features, residual,
validation) without PPO's hyperparameters, ``policy_kwargs``, ``n_timesteps``, ``n_envs`` and
``ballbeam.start`` (episodes start at ``env_kwargs.x0``), plus an ``ars:`` section
(:class:`ARSSettings`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import ballbeam_env
from agents.features import Normalizer, PolicyInterface
from agents.learned import LearnedAgent, make_base_agent, split_voltage_stage
from ballbeam_env.params import ConfigError
from ballbeam_env.vector_env import BallBeamVectorEnv
from ballbeam_env.yaml_io import read_yaml
from ballbeam_train import jsonio
from ballbeam_train.callbacks import TrainingDiverged
from ballbeam_train.config import (
    ENV_ID,
    TrainConfig,
    config_digest,
    parse_config,
    section_mapping,
    section_number,
)
from ballbeam_train.envs import TRAIN_SEED_OFFSET, agent_env_kwargs, make_interface
from ballbeam_train.run import (
    EXIT_DIVERGED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    RunOptions,
    TrainerRun,
    _clear_run,
    _now,
    check_fresh_folder,
    check_options,
    fresh_record_fields,
    policy_holder,
    run_argv,
    train_command,
    write_run_config,
)

__all__ = [
    "ARSSettings",
    "ARSConfig",
    "parse_ars_config",
    "load_ars_config",
    "RunningStats",
    "ars_step",
    "ResidualRollout",
    "ARSRun",
    "run_ars",
    "train_ars",
    "TRAINER",
    "LINEAR_POLICY",
    "PolicyShape",
    "VALIDATION_SEEDS",
]

TRAINER = "ars"
_OWNER = "ars"
LINEAR_POLICY = {"net_arch": {"pi": [], "vf": []}}  # PPO's MlpPolicy without hidden layers
VALIDATION_SEEDS = (9000, 9999)  # model selection uses these seeds only
VAR_FLOOR = 1e-6  # the normalisation's variance floor (a constant feature stays finite)
MAX_HIDDEN = 256  # units per hidden layer


# ---------------------------------------------------------------------------- the config
@dataclass(frozen=True)
class ARSSettings:
    """The ``ars:`` section of an ARS config (module docstring).

    ``hardware`` lists the hardware configurations mixed in every iteration, each a
    ``BallBeam-v0`` ``hardware`` mapping replacing ``env_kwargs.hardware`` (sensor noise,
    encoder, input delay); empty: ``env_kwargs`` alone.
    """

    iterations: int = 100
    directions: int = 8  # N
    top: int = 4  # b, the directions kept
    step_size: float = 0.02  # alpha
    noise: float = 0.03  # nu, in units of the normalised features
    episodes: int = 2  # per direction, sign and hardware configuration
    eval_every: int = 5  # iterations between validations
    stop_penalty: float = 10.0  # the score of an episode that stops early
    hardware: tuple[Mapping[str, Any], ...] = ()
    hidden: tuple[int, ...] = ()  # tanh hidden layers of the policy; () = linear

    @classmethod
    def from_mapping(cls, data: Any) -> ARSSettings:
        kw: dict[str, Any] = {k: _check_setting(k, v) for k, v in section_mapping(_OWNER, data, cls).items()}
        s = cls(**kw)
        if s.top > s.directions:
            raise ConfigError(f"{_OWNER}.top = {s.top} exceeds {_OWNER}.directions = {s.directions}")
        return s


_INT_RANGES = {
    "iterations": (0, 100_000),
    "directions": (1, 1024),
    "top": (1, 1024),
    "episodes": (1, 256),
    "eval_every": (1, 100_000),
}
_FLOAT_RANGES = {  # (lo, hi, lo_open)
    "step_size": (0.0, 100.0, True),
    "noise": (0.0, 100.0, True),
    "stop_penalty": (0.0, 1e9, True),
}


def _check_setting(key: str, value: Any) -> Any:
    if key == "hidden":
        if not isinstance(value, list) or not all(
            isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= MAX_HIDDEN for h in value
        ):
            raise ConfigError(
                f"{_OWNER}.hidden must be a list of layer sizes, integers in [1, {MAX_HIDDEN}]; got {value!r}"
            )
        return tuple(value)
    if key == "hardware":
        if not isinstance(value, list) or not all(isinstance(h, Mapping) for h in value):
            raise ConfigError(f"{_OWNER}.hardware must be a list of hardware mappings, got {value!r}")
        return tuple(dict(h) for h in value)
    return section_number(_OWNER, key, value, _INT_RANGES, _FLOAT_RANGES)


@dataclass(frozen=True)
class ARSConfig:
    """A validated ARS config: the env, features, residual and validation of a PPO config, and the search."""

    train: TrainConfig
    ars: ARSSettings

    def to_yaml_dict(self) -> dict[str, Any]:
        out = self.train.to_yaml_dict()
        body = out[ENV_ID]
        for key in ("n_timesteps", "n_envs", "policy_kwargs"):
            body.pop(key, None)
        body["ballbeam"].pop("start", None)
        s = dataclasses.asdict(self.ars)
        s["hardware"] = [dict(h) for h in self.ars.hardware]
        if self.ars.hidden:  # written only when set, so that older configs keep their digest
            s["hidden"] = list(self.ars.hidden)
        else:
            del s["hidden"]
        body["ars"] = s
        return out

    def digest(self) -> str:
        return config_digest(TRAINER, self.to_yaml_dict())

    def configurations(self) -> list[dict[str, Any]]:
        """The env settings of each hardware configuration (``env_kwargs`` with its ``hardware``)."""
        base = dict(self.train.env_kwargs)
        return [{**base, "hardware": dict(h)} for h in self.ars.hardware] or [base]

    def n_evaluations(self) -> int:
        return self.ars.iterations // self.ars.eval_every + 1


_REFUSED = {
    "n_timesteps": "the budget is ars.iterations",
    "n_envs": "the envs are 2 x ars.directions x ars.episodes per hardware configuration",
    "policy_kwargs": "the policy is linear (PPO's MlpPolicy without hidden layers)",
}


def parse_ars_config(data: Any, source: str = "config") -> ARSConfig:
    """Validate a loaded ARS YAML document (``{"BallBeam-v0": {..., "ars": {...}}}``)."""
    if not isinstance(data, Mapping) or not isinstance(data.get(ENV_ID), Mapping):
        raise ConfigError(f"{source}: expected a mapping with the key {ENV_ID!r} holding a mapping")
    body = dict(data[ENV_ID])
    for key, why in _REFUSED.items():
        if key in body:
            raise ConfigError(f"{source}: {key} is not an ARS setting ({why})")
    if isinstance(body.get("ballbeam"), Mapping) and "start" in body["ballbeam"]:
        raise ConfigError(f"{source}: ballbeam.start is not an ARS setting (episodes start at env_kwargs.x0)")
    settings = ARSSettings.from_mapping(body.pop("ars", None))
    train = parse_config({ENV_ID: body}, "ppo", source)
    if train.hyperparams:
        raise ConfigError(
            f"{source}: {sorted(train.hyperparams)} are PPO's hyperparameters; an ARS config takes "
            "none (its search settings are in the ars section)"
        )
    if train.ballbeam.residual is None:
        raise ConfigError(f"{source}: ballbeam.residual is required (ARS searches a residual policy)")
    if not train.normalize.get("norm_obs", True):
        raise ConfigError(f"{source}: normalize.norm_obs: false; ARS (V2) always normalises the features")
    ev = train.ballbeam.eval
    lo, hi = VALIDATION_SEEDS
    if ev.seed < lo or ev.seed + ev.episodes - 1 > hi:
        raise ConfigError(
            f"{source}: ballbeam.eval seeds {ev.seed}..{ev.seed + ev.episodes - 1}; model selection "
            f"uses the validation seeds {lo}-{hi} only"
        )
    from agents.presets import available

    if train.ballbeam.residual.agent not in available():
        raise ConfigError(
            f"{source}: ballbeam.residual.agent = {train.ballbeam.residual.agent!r} is not a classical "
            f"agent preset; available: {available()}"
        )
    cfg = ARSConfig(train, settings)
    for i, kw in enumerate(cfg.configurations()):
        try:
            ballbeam_env.EnvConfig.from_kwargs(**kw)
        except ConfigError as exc:
            raise ConfigError(f"{source}: ars.hardware[{i}]: {exc}") from None
    return cfg


def load_ars_config(path: str | Path) -> ARSConfig:
    """Read and validate an ARS config file (strict ``safe_load``; never ``eval``)."""
    return parse_ars_config(read_yaml(path), str(path))


# ---------------------------------------------------------------------------- the search
class RunningStats:
    """Running mean and variance of the features (ARS V2's state normalisation)."""

    def __init__(self, size: int):
        self.count = 0
        self.sum = np.zeros(size)
        self.sumsq = np.zeros(size)

    def add(self, x: NDArray) -> None:
        """Add a (n, size) batch of features."""
        x = np.asarray(x, dtype=np.float64)
        self.count += x.shape[0]
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)

    def normalizer(self) -> Normalizer:
        """The :class:`~agents.features.Normalizer` of the statistics so far (identity before any)."""
        if self.count == 0:
            return Normalizer(np.zeros_like(self.sum), np.ones_like(self.sum))
        mean = self.sum / self.count
        var = np.maximum(self.sumsq / self.count - np.square(mean), VAR_FLOOR)
        return Normalizer(mean, var)


def ars_step(
    theta: NDArray, deltas: NDArray, r_plus: NDArray, r_minus: NDArray, top: int, step_size: float
) -> tuple[NDArray, float]:
    """One ARS V2-t update.

    Parameters
    ----------
    theta : ndarray, shape (p,)
        Current parameters.
    deltas : ndarray, shape (N, p)
        The directions tried, in units of the exploration noise (``theta +- nu delta_k``).
    r_plus, r_minus : ndarray, shape (N,)
        The returns (higher is better) of ``theta + nu delta_k`` and ``theta - nu delta_k``.
    top : int
        ``b``: only the ``b`` directions with the best ``max(r+, r-)`` enter the step.
    step_size : float
        ``alpha``.

    Returns
    -------
    theta : ndarray, shape (p,)
        ``theta + alpha / (b sigma_R) sum_k (r+_k - r-_k) delta_k`` over the kept directions.
    sigma_R : float
        The standard deviation of the ``2 b`` returns kept (the step is 0 if it is 0).
    """
    best = np.argsort(-np.maximum(r_plus, r_minus), kind="stable")[:top]
    kept = np.concatenate((r_plus[best], r_minus[best]))
    sigma = float(kept.std())
    if not sigma > 0.0:
        return theta.copy(), sigma
    step = (r_plus[best] - r_minus[best]) @ deltas[best]
    return theta + step_size / (top * sigma) * step, sigma


@dataclass(frozen=True)
class PolicyShape:
    """The policy's layers: ``size`` features, ``hidden`` tanh layers, one output, clipped to
    [-1, 1]. ``theta`` holds each layer's weights (row-major, output by input) then its biases."""

    size: int
    hidden: tuple[int, ...] = ()

    @property
    def layers(self) -> list[tuple[int, int]]:
        """(outputs, inputs) of every layer, the output layer last."""
        dims = [self.size, *self.hidden, 1]
        return [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]

    @property
    def n_params(self) -> int:
        return sum(o * i + o for o, i in self.layers)

    def unpack(self, thetas: NDArray) -> list[tuple[NDArray, NDArray]]:
        """The layers' (weights (n, out, in), biases (n, out)) of a batch of parameters (n, p)."""
        out, k = [], 0
        for o, i in self.layers:
            w = thetas[:, k : k + o * i].reshape(-1, o, i)
            k += o * i
            out.append((w, thetas[:, k : k + o]))
            k += o
        return out

    def initial(self, rng: np.random.Generator) -> NDArray:
        """Starting parameters: output layer 0 (the policy is its classical agent), hidden weights
        drawn ``N(0, 1 / inputs)`` so that the output layer's directions see distinct features."""
        theta = np.zeros(self.n_params)
        k = 0
        for o, i in self.layers[:-1]:
            theta[k : k + o * i] = rng.standard_normal(o * i) / math.sqrt(i)
            k += o * i + o
        return theta

    def actions(self, x: NDArray, thetas: NDArray) -> NDArray:
        """Actions (n,) of features ``x`` (n, size), env ``i`` under ``thetas[i]``."""
        if not self.hidden:
            return linear_actions(x, thetas)
        h = np.asarray(x, dtype=np.float64)
        layers = self.unpack(thetas)
        for w, b in layers[:-1]:
            h = np.tanh(np.einsum("noi,ni->no", w, h) + b)
        w, b = layers[-1]
        return np.clip(np.einsum("noi,ni->no", w, h)[:, 0] + b[:, 0], -1.0, 1.0)

    def policy_kwargs(self) -> dict[str, Any]:
        """PPO's ``MlpPolicy`` of this shape (tanh, PPO's default activation)."""
        return {"net_arch": {"pi": list(self.hidden), "vf": []}}


def linear_actions(x: NDArray, thetas: NDArray) -> NDArray:
    """``clip(w . x + c, -1, 1)`` row by row: features ``x`` (n, d), parameters ``thetas`` (n, d + 1)."""
    a = np.einsum("nd,nd->n", np.asarray(x, dtype=np.float64), thetas[:, :-1]) + thetas[:, -1]
    return np.clip(a, -1.0, 1.0)


class ResidualRollout:
    """``n_envs`` course runs of the residual policy (one parameter vector per env), stepped as
    one native vector env of ``env_kwargs`` with the classical agent beside it.

    Parameters
    ----------
    env_kwargs : Mapping
        ``BallBeam-v0`` settings of the runs (their ``duration`` and ``x0`` too).
    n_envs : int
        Runs stepped together.
    iface : agents.features.PolicyInterface
        The policy's features and action scaling (residual).
    agent : str
        The classical agent preset under the residual.
    stop_penalty : float
        The score given to a run that stops early.
    """

    def __init__(
        self,
        env_kwargs: Mapping[str, Any],
        n_envs: int,
        iface: PolicyInterface,
        agent: str,
        stop_penalty: float,
        shape: PolicyShape | None = None,
    ):
        kw = dict(env_kwargs)
        self.shape = shape or PolicyShape(iface.size)
        cfg = ballbeam_env.EnvConfig.from_kwargs(**kw)
        self.n = int(n_envs)
        self.n_steps = cfg.n_steps
        self.iface = iface
        self.stop_penalty = float(stop_penalty)
        self.venv = BallBeamVectorEnv(num_envs=self.n, max_episode_steps=self.n_steps, **kw)
        self.agent = make_base_agent(agent, cfg)
        self.stage = split_voltage_stage(self.agent) if iface.residual_on == "command" else None

    def run(
        self,
        thetas: NDArray,
        normalizer: Normalizer,
        seeds: Sequence[int],
        stats: RunningStats | None = None,
    ) -> tuple[NDArray, NDArray]:
        """Scores (n,) of one run per env (env ``i`` with ``thetas[i]``, from seed ``seeds[i]``) and
        whether each stopped early; ``stats`` collects the features visited."""
        n = self.n
        obs, _ = self.venv.reset(seed=[int(s) for s in seeds])
        self.agent.reset()
        history = self.iface.new_history(n)
        start = np.ones(n, bool)
        scores = np.full(n, np.nan)
        stopped = np.zeros(n, bool)
        for _ in range(self.n_steps):
            u_agent, _ = self.agent.predict(obs, episode_start=start, deterministic=True)
            u_agent = np.asarray(u_agent, dtype=np.float64).reshape(n)
            feats = self.iface.features(obs, u_agent, history, start)
            if stats is not None:
                stats.add(feats[np.isnan(scores)])
            a = self.shape.actions(normalizer(feats), thetas)
            u = self.iface.volts(a[:, None], u_agent, self.stage)
            obs, _, term, trunc, info = self.venv.step(u.reshape(n, 1))
            start = np.logical_or(term, trunc)
            ended = start & np.isnan(scores)
            if ended.any():
                total = np.asarray(info["episode_cost"]["total"], dtype=np.float64)
                scores[ended] = np.where(np.isfinite(total[ended]), total[ended], self.stop_penalty)
                stopped[ended] = np.asarray(term, bool)[ended]
            if not np.isnan(scores).any():
                break
        return scores, stopped

    def close(self) -> None:
        self.venv.close()


# ---------------------------------------------------------------------------- the run
def set_policy(policy: Any, theta: NDArray, shape: PolicyShape | None = None) -> None:
    """Write ``theta`` into a PPO policy's layers (hidden layers of its ``mlp_extractor``, then its
    action layer); without ``shape``, ``theta = (w, c)`` of a linear policy."""
    import torch

    shape = shape or PolicyShape(theta.size - 1)
    hidden = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for layer, (w, b) in zip([*hidden, policy.action_net], shape.unpack(theta[None, :]), strict=True):
            layer.weight.copy_(torch.as_tensor(w[0], dtype=torch.float32))
            layer.bias.copy_(torch.as_tensor(b[0], dtype=torch.float32))


@dataclass
class ARSRun(TrainerRun):
    """One ARS run's folder, model, search state and bookkeeping."""

    opts: RunOptions
    cfg: ARSConfig
    out: Path
    model: Any
    meta: dict[str, Any]
    theta: NDArray
    stats: RunningStats
    best: dict[str, Any] | None = None
    iteration: int = 0
    episodes: int = 0
    wall0: float = dataclasses.field(default_factory=time.perf_counter)
    cpu0: float = dataclasses.field(default_factory=time.process_time)

    @property
    def normalizer(self) -> Normalizer:
        return self.stats.normalizer()

    @property
    def shape(self) -> PolicyShape:
        return PolicyShape(self.stats.sum.size, self.cfg.ars.hidden)

    def agent(self) -> LearnedAgent:
        """The current policy as an agent (the same one the saved files load as)."""
        set_policy(self.model.policy, self.theta, self.shape)
        env_kwargs = self.meta["env_kwargs"]
        base = make_base_agent(self.meta["residual"], ballbeam_env.EnvConfig.from_kwargs(**env_kwargs))
        return LearnedAgent(
            self.model.policy, "ppo", self.iface, self.normalizer, base, env_kwargs, self.meta["name"]
        )

    def progress(self) -> dict[str, Any]:
        return {"iterations_done": self.iteration, "episodes": self.episodes}

    def finite(self) -> bool:
        """Whether the search's parameters and the feature statistics are all finite."""
        nz = self.normalizer
        return all(bool(np.isfinite(a).all()) for a in (self.theta, nz.mean, nz.var))

    def save_policy(self, folder: Path) -> None:
        set_policy(self.model.policy, self.theta, self.shape)
        super().save_policy(folder)

    def validate(self, rollouts: Sequence[ResidualRollout]) -> dict[str, Any]:
        """Score the current policy on the validation runs; keep it in ``best/`` if it is the best."""
        ev = self.cfg.train.ballbeam.eval
        seeds = [ev.seed + i for i in range(ev.episodes)]
        t0 = time.perf_counter()
        nz = self.normalizer
        totals: list[float] = []
        failed = 0
        for ro in rollouts:
            scores, stopped = ro.run(np.tile(self.theta, (ro.n, 1)), nz, seeds)
            totals += [math.inf if s else float(v) for v, s in zip(scores, stopped, strict=True)]
            failed += int(stopped.sum())
        finite = [t for t in totals if math.isfinite(t)]
        s: dict[str, Any] = {
            "iteration": self.iteration,
            "timesteps": int(self.model.num_timesteps),
            "mean": float(np.mean(totals)) if failed == 0 else math.inf,
            "std": float(np.std(totals)) if failed == 0 else math.inf,
            "finite_mean": float(np.mean(finite)) if finite else math.inf,
            "failed": failed,
            "n": len(totals),
            "totals": totals,
            "theta_norm": float(np.linalg.norm(self.theta)),
            "seconds": time.perf_counter() - t0,
        }
        kept = self.keep_if_best(s, finite=self.finite())
        self.save_policy(self.out)  # the latest validated policy: what an interrupted run keeps
        _csv_row(self.out / "evaluations.csv", {**s, "best": int(kept), "totals": jsonio.dumps(totals)})
        return s


def _csv_row(path: Path, row: Mapping[str, Any]) -> None:
    """Append ``row`` to the CSV file ``path`` (its header first, when the file is new)."""
    first = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if first:
            w.writeheader()
        w.writerow(row)


def _new_record(opts: RunOptions, cfg: ARSConfig, out: Path, identity: dict[str, Any]) -> dict[str, Any]:
    argv = run_argv(opts)
    train = cfg.train
    res = train.ballbeam.residual
    return {
        **identity,
        "algo": "ppo",  # the policy's class (a linear MlpPolicy): agents.load reads it as PPO's
        "trainer": TRAINER,
        "name": f"{TRAINER}:{out.name}",
        "command": train_command(argv),
        "argv": argv,
        "config_file": str(opts.config),
        "iterations": cfg.ars.iterations,
        "vec": "native",
        "threads": opts.threads,
        "interface": make_interface(train).describe(),
        "env_kwargs": agent_env_kwargs(dict(train.env_kwargs)),
        "train_env_kwargs": cfg.configurations(),
        "residual": res.agent,
        "normalize_obs": True,
        **fresh_record_fields(),
    }


def _refuse_options(opts: RunOptions) -> None:
    for flag, value in (
        ("--n-envs", opts.n_envs),
        ("--timesteps", opts.timesteps),
        ("--residual", opts.residual),
        ("--residual-scale", opts.residual_scale),
        ("--eval-freq", opts.eval_freq),
        ("--eval-episodes", opts.eval_episodes),
    ):
        if value is not None:
            raise ConfigError(f"{flag}: not an option of --algo ars (its settings are in the config)")
    if opts.resume:
        raise ConfigError("--resume: an ARS run is not resumable; start it again (--force)")
    if opts.vec not in ("auto", "native"):
        raise ConfigError(f"--vec {opts.vec}: ARS runs on the native vector env only")


def start_ars(opts: RunOptions) -> ARSRun:
    """Check everything, then create the run folder and the model (nothing is written on bad input)."""
    check_options(opts)
    _refuse_options(opts)
    cfg = load_ars_config(opts.config)
    out = Path(opts.out)
    identity = {"trainer": TRAINER, "seed": opts.seed, "config_digest": cfg.digest()}
    check_fresh_folder(out, identity, opts.force)
    size = make_interface(cfg.train).size
    shape = PolicyShape(size, cfg.ars.hidden)
    model = policy_holder(cfg.train, opts.seed, opts.device, shape.policy_kwargs())  # the search's parameters
    if opts.force:
        _clear_run(out)
        for name in ("iterations.csv",):
            if (out / name).is_file():
                (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_run_config(out, "ars", opts.seed, cfg.to_yaml_dict())
    # the hidden layers' draws have a stream of their own (the directions' is the seed's)
    theta = shape.initial(np.random.default_rng([opts.seed, 1]))
    run = ARSRun(opts, cfg, out, model, _new_record(opts, cfg, out, identity), theta, RunningStats(size))
    run.update()
    return run


def _rollouts(cfg: ARSConfig, iface: PolicyInterface) -> tuple[list[ResidualRollout], list[ResidualRollout]]:
    """The training and validation vector envs, one of each per hardware configuration."""
    s, ev = cfg.ars, cfg.train.ballbeam.eval
    agent = cfg.train.ballbeam.residual.agent
    train, val = [], []
    for kw in cfg.configurations():
        shape = PolicyShape(iface.size, s.hidden)
        n = 2 * s.directions * s.episodes
        train.append(ResidualRollout(kw, n, iface, agent, s.stop_penalty, shape))
        val.append(
            ResidualRollout({**kw, "duration": ev.duration}, ev.episodes, iface, agent, s.stop_penalty, shape)
        )
    return train, val


def _iteration(run: ARSRun, rollouts: Sequence[ResidualRollout], rng: np.random.Generator) -> dict[str, Any]:
    """One ARS iteration (module docstring, steps 1-4); returns its summary. Raises
    :class:`~ballbeam_train.callbacks.TrainingDiverged` if its update made the parameters or the
    statistics non-finite (before anything is written)."""
    s = run.cfg.ars
    N, m, p = s.directions, s.episodes, run.theta.size
    deltas = rng.standard_normal((N, p))
    # rows: direction k, sign (+, -), episode j; the same seeds for both signs and every direction
    signs = np.repeat(np.tile([1.0, -1.0], N), m)
    dirs = np.repeat(np.arange(N), 2 * m)
    thetas = run.theta[None, :] + s.noise * signs[:, None] * deltas[dirs]
    nz = run.normalizer
    new_stats = RunningStats(run.stats.sum.size)
    returns = np.zeros((N, 2))
    stops = 0
    for c, ro in enumerate(rollouts):
        first = TRAIN_SEED_OFFSET + 100_000 * run.opts.seed + len(rollouts) * m * run.iteration + c * m
        seeds = np.tile(first + np.arange(m), 2 * N)
        scores, stopped = ro.run(thetas, nz, seeds, new_stats)
        returns -= scores.reshape(N, 2, m).mean(axis=2) / len(rollouts)
        stops += int(stopped.sum())
        run.model.num_timesteps += ro.n * ro.n_steps
        run.episodes += ro.n
    run.theta, sigma = ars_step(run.theta, deltas, returns[:, 0], returns[:, 1], s.top, s.step_size)
    run.stats.count += new_stats.count
    run.stats.sum += new_stats.sum
    run.stats.sumsq += new_stats.sumsq
    run.iteration += 1
    run.check_finite(f"after the update of iteration {run.iteration} (timestep {run.model.num_timesteps})")
    return {
        "iteration": run.iteration,
        "mean_return": float(returns.mean()),
        "best_return": float(returns.max()),
        "sigma_r": sigma,
        "stopped": stops,
        "theta_norm": float(np.linalg.norm(run.theta)),
    }


def _progress(run: ARSRun, it: dict[str, Any] | None, val: dict[str, Any] | None) -> None:
    s = run.cfg.ars
    best = (run.best or {}).get("finite_mean", math.inf)
    head = f"ars {run.iteration}/{s.iterations}"
    if it is not None:
        head += (
            f": mean training score {-it['mean_return']:.4g} (sigma {it['sigma_r']:.3g}, "
            f"{it['stopped']} stopped), |theta| {it['theta_norm']:.3g}"
        )
    if val is not None:
        head += f"; validation {val['finite_mean']:.4g} ({val['failed']} of {val['n']} stopped)"
    print(f"{head}; best {best:.4g}; {time.perf_counter() - run.wall0:.0f} s", flush=True)


def _iterate(run: ARSRun, train: Sequence[ResidualRollout], val: Sequence[ResidualRollout]) -> None:
    """Iterations, validated every ``eval_every`` (and at 0); every one a row of ``iterations.csv``."""
    s = run.cfg.ars
    rng = np.random.default_rng(run.opts.seed)
    if run.iteration == 0:
        # iteration 0 is the classical agent: validate it with statistics of its own states
        _iteration_stats_only(run, train)
        _progress(run, None, run.validate(val))
        run.update()
    while run.iteration < s.iterations:
        t0 = time.perf_counter()
        it = _iteration(run, train, rng)
        it["seconds"] = round(time.perf_counter() - t0, 2)
        _csv_row(run.out / "iterations.csv", it)
        summary = (
            run.validate(val) if run.iteration % s.eval_every == 0 or run.iteration == s.iterations else None
        )
        run.update()
        _progress(run, it, summary)


def _iteration_stats_only(run: ARSRun, rollouts: Sequence[ResidualRollout]) -> None:
    """Fill the feature statistics from the classical agent's own runs (``theta = 0``) on the
    first iteration's training seeds, so that the first directions are scaled sensibly."""
    m = run.cfg.ars.episodes
    for c, ro in enumerate(rollouts):
        first = TRAIN_SEED_OFFSET + 100_000 * run.opts.seed + c * m
        seeds = np.resize(first + np.arange(m), ro.n)
        ro.run(np.tile(run.theta, (ro.n, 1)), run.normalizer, seeds, run.stats)


def run_ars(opts: RunOptions) -> ARSRun:
    """One ARS run (module docstring); returns it finished, interrupted (its last validated policy
    kept) or diverged (``status`` in ``run.meta``; :meth:`~ballbeam_train.run.TrainerRun.diverged`).

    Bad options and configs raise :class:`ConfigError` before anything in ``--out`` changes.
    """
    import torch

    torch.set_num_threads(opts.threads)
    run = start_ars(opts)
    train, val = _rollouts(run.cfg, run.iface)
    try:
        _iterate(run, train, val)
        run.save_policy(run.out)
    except KeyboardInterrupt:
        run.update(status="interrupted")
        print(f"\ninterrupted: the last validated policy is in {run.out}, the best in {run.out / 'best'}")
        return run
    except TrainingDiverged as exc:
        run.diverged(exc)
        return run
    finally:
        for ro in (*train, *val):
            ro.close()
    run.update(status="finished", finished=_now())
    return run


def train_ars(opts: RunOptions) -> int:
    """``train.py --algo ars``: :func:`run_ars`; returns the exit code (0, 3 diverged, 130 on Ctrl-C)."""
    run = run_ars(opts)
    if run.meta["status"] == "interrupted":
        return EXIT_INTERRUPTED
    if run.meta["status"] == "diverged":
        return EXIT_DIVERGED
    best = run.best or {}
    print(
        f"{run.out}: {run.iteration} iterations, {run.episodes} episodes, {run.model.num_timesteps} steps "
        f"in {run.meta['wall_seconds']:.0f} s ({run.meta['cpu_seconds']:.0f} s CPU); best validation "
        f"score {best.get('finite_mean', math.nan):.4g} ({best.get('failed')} of "
        f"{len(best.get('totals', []))} runs stopped) after iteration {best.get('iteration', -1)}",
        flush=True,
    )
    return EXIT_OK
