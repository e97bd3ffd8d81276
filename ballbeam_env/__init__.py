"""BallBeam-v0: the nonlinear ball-and-beam control benchmark as a Gymnasium environment.

>>> import gymnasium as gym, ballbeam_env
>>> env = gym.make("BallBeam-v0")
"""

from gymnasium.envs.registration import register, registry

from ballbeam_env.config import DEFAULT_X0, EnvConfig, ObservationSpec
from ballbeam_env.env import BallBeamEnv
from ballbeam_env.params import (
    ConfigError,
    EKFParams,
    HardwareParams,
    LimitParams,
    PlantParams,
    RandomizationParams,
    ScoreParams,
)
from ballbeam_env.provenance import __version__
from ballbeam_env.scoring import episode_cost

__all__ = [
    "BallBeamEnv",
    "EnvConfig",
    "ObservationSpec",
    "DEFAULT_X0",
    "ConfigError",
    "PlantParams",
    "EKFParams",
    "ScoreParams",
    "LimitParams",
    "HardwareParams",
    "RandomizationParams",
    "episode_cost",
    "__version__",
]

if "BallBeam-v0" not in registry:
    register(
        id="BallBeam-v0",
        entry_point="ballbeam_env.env:make_env",
        vector_entry_point="ballbeam_env.vector_env:BallBeamVectorEnv",
        # No TimeLimit: the env truncates itself at its horizon, duration / dt steps, with the
        # episode's score (a fixed 9000 cut a longer horizon short, without a score).
        max_episode_steps=None,
    )
