"""Plant backends: where the measurements come from and the voltage goes.

The env runs the EKF, the reference, the reward and ``info`` on top of a backend, so the
simulator and a real rig are interchangeable (``BallBeamEnv(backend=...)``).
"""

from ballbeam_env.backends.base import Backend, BackendError
from ballbeam_env.backends.sim import SimBackend

__all__ = ["Backend", "BackendError", "SimBackend"]
