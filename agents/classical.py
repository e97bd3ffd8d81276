"""The built-in classical agents; importing this module registers every class.

========== ============================ ==============================================
kind       class                        presets (``configs/agents``)
========== ============================ ==============================================
pid_lqr    :class:`PIDLQRAgent`         ``pid_lqr`` (Table II), ``pid_lqr_hw`` (Table IV)
fl         :class:`FLAgent`             ``fl``, ``fl_worse``, ``fl_hw``
lqr        :class:`LQRAgent`            ``lqr``
preview_lqr :class:`PreviewLQRAgent`    ``preview_lqr``, ``preview_lqr_hw``
preview_hw :class:`PreviewHWAgent`      ``preview_hw`` (delay, friction, integral action)
preview_vc :class:`PreviewVCAgent`      ``preview_vc_hw`` (preview_hw on a bias-corrected velocity)
zero       :class:`ZeroAgent`           ``zero``
========== ============================ ==============================================
"""

from agents.feedback_linearization import FLAgent, FLConfig
from agents.lqr import LQRAgent, LQRConfig
from agents.pid_lqr import PIDLQRAgent, PIDLQRConfig
from agents.preview import PreviewLQRAgent, PreviewLQRConfig
from agents.preview_hw import PreviewHWAgent, PreviewHWConfig
from agents.preview_vc import PreviewVCAgent, PreviewVCConfig
from agents.zero import ZeroAgent, ZeroConfig

__all__ = [
    "FLAgent",
    "FLConfig",
    "LQRAgent",
    "LQRConfig",
    "PIDLQRAgent",
    "PIDLQRConfig",
    "PreviewLQRAgent",
    "PreviewLQRConfig",
    "PreviewHWAgent",
    "PreviewHWConfig",
    "PreviewVCAgent",
    "PreviewVCConfig",
    "ZeroAgent",
    "ZeroConfig",
]
