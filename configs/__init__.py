"""The shipped configs of BallBeam-v0, installed as the package ``ballbeam_configs``.

The folder ``configs/`` of the repository is this package (``pyproject.toml`` maps the name onto it),
so an editable install and a wheel read the same files::

    agents/NAME.yaml       agent presets (agents.available(), agents.make(NAME))
    scenarios/NAME.yaml    evaluation scenarios (ballbeam_eval.scenarios)
    ALGO.yaml              RL hyperparameters (train.py --algo ALGO)

Everything here is data read with ``yaml.safe_load``; this module holds only the lookup of the folder.
Setting ``$BALLBEAM_CONFIGS`` to a folder of the same layout replaces the shipped one; set to
anything but a folder, every lookup raises :class:`ConfigFolderError` (never an empty list of
presets or scenarios).
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

__all__ = ["ConfigFolderError", "config_path"]


class ConfigFolderError(ValueError):
    """``$BALLBEAM_CONFIGS`` is set but is not a folder."""


def config_path(*parts: str) -> Path:
    """A file or folder of the configs: ``config_path("agents")``, ``config_path("ppo.yaml")``.

    The root is ``$BALLBEAM_CONFIGS`` when set, else this package's folder (the repo's ``configs/``
    in a checkout, the installed copy in a wheel).

    Raises
    ------
    ConfigFolderError
        ``$BALLBEAM_CONFIGS`` is set to a path that is not a folder.
    """
    root = os.environ.get("BALLBEAM_CONFIGS")
    if root:
        base = Path(root)
        if not base.is_dir():
            what = "no such path" if not base.exists() else "not a folder"
            raise ConfigFolderError(
                f"$BALLBEAM_CONFIGS={root} is not a folder ({what}); set it to a folder of configs "
                "(agents/, scenarios/, ALGO.yaml) or unset it for the shipped ones"
            )
    else:
        found = resources.files(__name__)
        if not isinstance(found, Path):  # a zip import: the configs are not on a file system
            raise RuntimeError(f"the package {__name__} is not a folder on disk ({found!r})")
        base = found
    return base.joinpath(*parts)
