"""Train a learned agent for BallBeam-v0 (stable-baselines3 PPO, SAC or TD3).

    python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0
    python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0 --resume
    python train.py --algo dagger --config configs/dagger.yaml --seed 0 --out runs/dagger-0
    python train.py --algo ars --config configs/ars_vc_hw.yaml --seed 0 --out runs/ars-vc-hw-0

    python train.py optimize --algo ppo --n-trials 30 --out studies/ppo --n-workers 2

The run folder then works as an agent: ``agents.load("runs/ppo-0")`` or
``python evaluate.py --agents ppo:runs/ppo-0``. See ``ballbeam_train.run`` for its files.
The same command is installed as ``ballbeam-train``; ``train.py`` at the top of the repo is a thin
wrapper of :func:`main`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.run_record import ALGOS
from ballbeam_configs import config_path


class _DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default in its help, except where there is none to show (``None``: the
    help says what applies) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        flag = action.nargs == 0  # an on/off flag: its default (off) needs no word
        if action.default is None or flag or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=_DefaultsHelp,
    )
    p.add_argument(
        "--algo",
        choices=(*ALGOS, "dagger", "ars"),
        default="ppo",
        help="stable-baselines3 algorithm, or dagger: imitation of a classical agent (ballbeam_train.imitation), "
        "or ars: random search of a linear residual on a classical agent (ballbeam_train.ars)",
    )
    p.add_argument(
        "--config", type=Path, default=None, help="hyperparameter YAML (default configs/ALGO.yaml)"
    )
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--n-envs", type=int, default=None, help="parallel training envs (overrides the config)")
    p.add_argument("--timesteps", type=int, default=None, help="training budget (overrides n_timesteps)")
    p.add_argument(
        "--vec",
        choices=("auto", "subproc", "dummy", "native"),
        default="auto",
        help="vector env: subprocess envs (auto for n_envs > 1), one process, or the native vector env",
    )
    p.add_argument(
        "--residual",
        default=None,
        metavar="AGENT",
        help="learn a bounded correction on top of this classical agent preset",
    )
    p.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        metavar="VOLTS",
        help="largest correction of a residual policy",
    )
    p.add_argument("--eval-freq", type=int, default=None, help="timesteps between course evaluations")
    p.add_argument("--eval-episodes", type=int, default=None, help="validation runs per evaluation")
    p.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    p.add_argument("--force", action="store_true", help="overwrite a different run in --out")
    p.add_argument(
        "--trust-model",
        action="store_true",
        help="resume a checkpoint saved as stable-baselines3 pickles (model.zip, vecnormalize.pkl): "
        "unpickling runs any code the files hold, so only for checkpoints you made or trust",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads of the learner")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def build_optimize_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train.py optimize",
        description="Tune an algorithm's hyperparameters with Optuna (ballbeam_train.study): one run "
        "folder per trial in --out, the best config written to OUT/best.yaml",
        formatter_class=_DefaultsHelp,
    )
    p.add_argument("--algo", choices=ALGOS, default="ppo", help="stable-baselines3 algorithm")
    p.add_argument(
        "--n-trials", type=int, default=10, help="finished (complete or pruned) trials of the study"
    )
    p.add_argument(
        "--storage",
        default=None,
        help="sqlite:///PATH, postgresql://USER:PASS@HOST/NAME or a journal file (.log/.journal); "
        "default OUT/study.db",
    )
    p.add_argument("--study-name", default=None, help="study name in the storage (default ALGO-study)")
    p.add_argument("--out", type=Path, required=True, help="study folder: trial run folders, best.yaml")
    p.add_argument(
        "--search", type=Path, default=None, help="search space YAML (default configs/search/ALGO.yaml)"
    )
    p.add_argument("--config", type=Path, default=None, help="base config (replaces the search space's base)")
    p.add_argument("--timesteps", type=int, default=None, help="training budget of each trial")
    p.add_argument("--n-workers", type=int, default=1, help="worker processes on this machine")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="trial n trains with seed SEED + n; the sampler draws trial n from (SEED, n)",
    )
    p.add_argument("--vec", choices=("auto", "subproc", "dummy", "native"), default="auto", help="vector env")
    p.add_argument("--threads", type=int, default=1, help="torch threads of each worker")
    p.add_argument(
        "--n-evaluations",
        type=int,
        default=None,
        help="validations per trial, evenly over its budget (the pruner's reports; default: the "
        "config's ballbeam.eval.freq)",
    )
    p.add_argument(
        "--heartbeat",
        type=int,
        default=10,
        help="seconds between a running trial's heartbeats (SQL storages); a trial silent for 3 "
        "heartbeats (a killed worker's) is marked failed and retried once",
    )
    return p


def optimize_main(argv: list[str]) -> int:
    args = build_optimize_parser().parse_args(argv)
    from ballbeam_env.params import ConfigError
    from ballbeam_train.study import StudyOptions, optimize

    opts = StudyOptions(
        algo=args.algo,
        out=args.out,
        n_trials=args.n_trials,
        storage=args.storage,
        study_name=args.study_name,
        search=args.search,
        config=args.config,
        timesteps=args.timesteps,
        n_workers=args.n_workers,
        seed=args.seed,
        vec=args.vec,
        threads=args.threads,
        heartbeat=args.heartbeat,
        n_evaluations=args.n_evaluations,
    )
    try:
        return optimize(opts)
    except ConfigError as exc:
        print(f"train.py optimize: error: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    """``train.py``'s entry point; returns the exit code (0, 2 bad input, 3 diverged, 130
    interrupted).

    SIGTERM is handled as Ctrl-C while the command runs: a run in progress is checkpointed (and
    continues with ``--resume``), a study's workers are stopped and its finished trials kept.
    """
    from ballbeam_configs import ConfigFolderError
    from ballbeam_env.processes import sigterm_as_interrupt

    with sigterm_as_interrupt():
        try:
            return _main(argv)
        except ConfigFolderError as exc:  # $BALLBEAM_CONFIGS is not a folder
            print(f"train.py: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:  # before a run started (imports, checks, building the envs)
            print("\ninterrupted", file=sys.stderr)
            return 130


def _main(argv: list[str] | None) -> int:
    rest = list(argv) if argv is not None else sys.argv[1:]
    if rest[:1] == ["optimize"]:
        return optimize_main(rest[1:])
    args = build_parser().parse_args(argv)
    from ballbeam_env.params import ConfigError
    from ballbeam_train.run import RunOptions, train

    if args.algo == "dagger":
        from ballbeam_train.imitation import train_dagger as train
    elif args.algo == "ars":
        from ballbeam_train.ars import train_ars as train
    config = args.config or config_path(f"{args.algo}.yaml")
    opts = RunOptions(
        algo=args.algo,
        config=config,
        out=args.out,
        seed=args.seed,
        n_envs=args.n_envs,
        timesteps=args.timesteps,
        vec=args.vec,
        residual=args.residual,
        residual_scale=args.residual_scale,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        resume=args.resume,
        force=args.force,
        progress=not args.no_progress,
        threads=args.threads,
        device=args.device,
        trust_model=args.trust_model,
        argv=list(argv) if argv is not None else sys.argv[1:],
    )
    try:
        return train(opts)
    except ConfigError as exc:
        print(f"train.py: error: {exc}", file=sys.stderr)
        return 2
