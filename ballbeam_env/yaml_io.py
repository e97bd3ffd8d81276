"""Strict YAML for every config, preset and scenario file: UTF-8, no duplicate keys, no code.

``yaml.safe_load`` builds only plain data (never objects or code), but it reads a mapping with a
key given twice by keeping the last value, silently, and a file in another encoding fails with a
``UnicodeDecodeError`` traceback. :func:`read_yaml` and :func:`load_yaml` are ``safe_load`` with
both turned into a :class:`~ballbeam_env.params.ConfigError` naming the file, the line and the
key. They also read the numbers YAML 1.2 writes without a dot or an exponent sign (``3e-4``,
``1e-2``, ``1e0``, ``1.5e3``) as floats, where PyYAML's YAML 1.1 rules make them strings;
every other scalar resolves as with ``safe_load``::

    from ballbeam_env.yaml_io import read_yaml
    data = read_yaml("configs/ppo.yaml")   # ConfigError: ...: duplicate key 'n_steps' (line 9; first on line 4)
"""

from __future__ import annotations

import re
from collections.abc import Hashable
from pathlib import Path
from typing import Any

import yaml

from ballbeam_env.params import ConfigError

__all__ = ["read_yaml", "load_yaml", "StrictLoader"]


# The YAML 1.2 (core schema) floats with an exponent: ``1e-2``, ``3e-4``, ``1e0``, ``1.5e3``, ``.5E+3``.
# PyYAML resolves floats by YAML 1.1, which needs a dot and a signed exponent (``1.0e-2``), and
# reads the rest as strings. The 1.1 float and int resolvers come first, so this one only sees
# what they leave: numbers without an exponent (``09``, ``1``) are not matched and stay as before.
_YAML12_EXP_FLOAT = re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)[eE][-+]?[0-9]+$")


class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that rejects a key given twice in one mapping (merge keys ``<<`` may
    still be overridden, as YAML defines) and reads YAML 1.2 floats with an exponent
    (``3e-4``) as floats."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, Hashable):
                continue  # the base class reports unhashable keys
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"duplicate key {key!r} (line {key_node.start_mark.line + 1}; first on line {seen[key] + 1})",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep)


StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_EXP_FLOAT, list("-+0123456789."))


def load_yaml(text: str | bytes, source: str = "YAML") -> Any:
    """The plain data of a YAML document; :class:`ConfigError` naming ``source`` on bad input."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise ConfigError(
                f"{source} is not UTF-8 text (byte 0x{text[exc.start]:02x} at position {exc.start}); "
                "save it as UTF-8"
            ) from None
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ConfigError(
            f"{source}: malformed YAML{where}: {getattr(exc, 'problem', None) or exc}"
        ) from None


def read_yaml(path: str | Path) -> Any:
    """:func:`load_yaml` of a file; :class:`ConfigError` if it cannot be read."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None
    return load_yaml(raw, str(path))
