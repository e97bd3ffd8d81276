"""Train a learned agent for BallBeam-v0 (stable-baselines3 PPO, SAC or TD3).

    python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0
    python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0 --resume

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--algo", choices=ALGOS, default="ppo", help="stable-baselines3 algorithm")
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ballbeam_env.params import ConfigError
    from ballbeam_train.run import RunOptions, train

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
