"""Plant backends: where the measurements come from and the voltage goes.

The env runs the EKF, the reference, the reward and ``info`` on top of a backend, so the
simulator and a real rig are interchangeable (``BallBeamEnv(backend=...)``).
"""

from ballbeam_env.backends.base import Backend, BackendError
from ballbeam_env.backends.sim import SimBackend

__all__ = ["Backend", "BackendError", "SimBackend", "BACKENDS", "make_backend"]

BACKENDS = ("sim",)


def make_backend(name: str = "sim", config=None, **options):
    """Build a backend by name for an env of ``config`` (an :class:`~ballbeam_env.EnvConfig`).

    ``"sim"`` returns None: the env builds its own simulator from its config. Other names are
    added by the rig drivers.
    """
    if name == "sim":
        if options:
            raise ValueError(f"the sim backend takes no options, got {sorted(options)}")
        return None
    raise ValueError(f"unknown backend {name!r}; known: {list(BACKENDS)}")
