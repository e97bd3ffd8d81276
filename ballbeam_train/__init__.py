"""Training of learned agents for BallBeam-v0 with stable-baselines3 (``train.py`` is its front end).

Modules: :mod:`~ballbeam_train.config` (YAML configs keyed like rl-baselines3-zoo's, validated),
:mod:`~agents.features` (observation features, action scaling, normalisation),
:mod:`~ballbeam_train.envs` (training envs), :mod:`~ballbeam_train.evaluation` (course scores),
:mod:`~ballbeam_train.callbacks` and :mod:`~ballbeam_train.run` (one run: resume, checkpoints).
"""

from ballbeam_train.config import ALGOS, TrainConfig, load_config, parse_config

__all__ = ["ALGOS", "TrainConfig", "load_config", "parse_config"]
