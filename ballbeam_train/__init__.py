"""Training of learned agents for BallBeam-v0 with stable-baselines3 (``train.py`` is its front end).

Modules: :mod:`~ballbeam_train.config` (YAML configs keyed like rl-baselines3-zoo's, validated),
:mod:`~ballbeam_train.envs` (training envs), :mod:`~ballbeam_train.vec` (their vector env:
subprocess, one process, or :mod:`~ballbeam_train.native` on the native vector env through the
SB3 adapter :mod:`~ballbeam_train.sb3`), :mod:`~ballbeam_train.evaluation` (course scores),
:mod:`~ballbeam_train.callbacks`, :mod:`~ballbeam_train.checkpoint` (resume files, no pickles),
:mod:`~ballbeam_train.run` (one run: plan, start, learn, report), :mod:`~ballbeam_train.export`
and :mod:`~ballbeam_train.cli` (``train.py``). What a trained agent needs at run time lives in
the agents layer, which this package imports and which never imports it: the policy interface
(:mod:`agents.features`), the run record (:mod:`agents.run_record`) and the model format
(:mod:`agents.model_file`).
"""

from ballbeam_train.config import ALGOS, TrainConfig, load_config, parse_config

__all__ = ["ALGOS", "TrainConfig", "load_config", "parse_config"]
