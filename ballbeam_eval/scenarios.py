"""Evaluation scenarios: YAML files that fix everything about a run except the agent.

A scenario file (``configs/scenarios/NAME.yaml``) holds::

    description: The course's sine, 90 s from the servo's lower stop.
    tags: [course]            # groups: ``--scenarios course`` runs every scenario tagged so
    order: 10                 # position within its groups (lower first)
    seeds: [0]                # the seeds of the runs (``--seeds`` overrides)
    reference: sine           # a name, {kind: NAME, ...parameters} or {segments: [...]}
    x0: [0, 0, -55 deg, 0]    # initial true state; angles may be given as "<number> deg"
    duration: 90              # horizon, s
    plant: ideal              # "ideal" (eq. 1) or "friction" (eqs. 17-18)
    plant_params: {}          # fields of PlantParams (friction coefficients, K, tau, ...)
    hardware: {}              # fields of HardwareParams (sensor noise, encoder, input delay)
    ekf: {}                   # fields of EKFParams
    randomize: {}             # fields of RandomizationParams
    limits: {}                # fields of LimitParams
    weights: {}               # fields of ScoreParams (keep the course's for the leaderboard)
    dt: 0.01
    substeps: 2

Only ``reference`` is required. Files are read with :mod:`ballbeam_env.yaml_io` (``yaml.safe_load``
made strict: UTF-8 only, no key given twice); an unknown key, a wrong type or an out-of-range
value is a :class:`ScenarioError` naming the file, the line and the key.
The observation layout is not part of a scenario: it belongs to the agent (a learned agent
brings the layout it was trained with), so that every agent is scored on the same plant,
reference, noise and horizon.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ballbeam_configs import config_path
from ballbeam_env.config import DEFAULT_X0, EnvConfig
from ballbeam_env.params import (
    ConfigError,
    EKFParams,
    HardwareParams,
    LimitParams,
    PlantParams,
    RandomizationParams,
    ScoreParams,
    from_mapping,
)
from ballbeam_env.references import validate_reference_spec
from ballbeam_env.yaml_io import load_yaml

__all__ = [
    "Scenario",
    "ScenarioError",
    "scenario_dir",
    "available_scenarios",
    "load_scenario",
    "parse_scenario",
    "resolve_scenarios",
    "scenario_groups",
    "DEFAULT_SUITE",
    "MAX_SEEDS",
]

DEFAULT_SUITE = "course"  # the tag of the default leaderboard's scenarios

META_KEYS = ("description", "tags", "order", "seeds")
ENV_KEYS = (
    "reference",
    "x0",
    "duration",
    "dt",
    "plant",
    "plant_params",
    "hardware",
    "ekf",
    "randomize",
    "limits",
    "weights",
    "substeps",
)
_SECTIONS = {
    "plant_params": PlantParams,
    "hardware": HardwareParams,
    "ekf": EKFParams,
    "randomize": RandomizationParams,
    "limits": LimitParams,
    "weights": ScoreParams,
}


class ScenarioError(ConfigError):
    """A scenario is unknown, or its file is malformed or holds a bad value."""


@dataclass(frozen=True)
class Scenario:
    """One validated scenario.

    Attributes
    ----------
    name : str
        The file's stem (``sine`` for ``sine.yaml``).
    env : dict
        ``BallBeam-v0`` keyword arguments as plain YAML data (JSON-serialisable; angles in rad).
    seeds : tuple of int
        The seeds of its runs.
    """

    name: str
    env: Mapping[str, Any]
    seeds: tuple[int, ...] = (0,)
    description: str = ""
    tags: tuple[str, ...] = ()
    order: int = 100
    source: str = ""
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def duration(self) -> float:
        """The scenario's own horizon, s."""
        return float(self.env.get("duration", 90.0))

    def env_kwargs(self, duration: float | None = None) -> dict[str, Any]:
        """Keyword arguments for ``gym.make("BallBeam-v0", ...)`` (``duration`` overrides the horizon)."""
        kw = json.loads(json.dumps(dict(self.env)))  # a deep copy of plain data
        if duration is not None:
            kw["duration"] = duration
        if "x0" in kw:
            kw["x0"] = tuple(kw["x0"])
        return kw

    def to_dict(self) -> dict[str, Any]:
        """The scenario as stored with each run (name, seeds and env settings)."""
        return {
            "name": self.name,
            "description": self.description,
            "tags": list(self.tags),
            "order": self.order,
            "seeds": list(self.seeds),
            "env": json.loads(json.dumps(dict(self.env))),
        }

    @property
    def config_hash(self) -> str:
        """A short hash of the env settings (what decides the run, besides agent and seed)."""
        blob = json.dumps(dict(self.env), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------- files
def scenario_dir() -> Path:
    """The folder of scenarios: ``$BALLBEAM_CONFIGS/scenarios`` or the shipped ``configs/scenarios``."""
    return config_path("scenarios")


def available_scenarios() -> list[str]:
    """Names of the scenario files in :func:`scenario_dir`."""
    d = scenario_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def load_scenario(path: str | os.PathLike[str], name: str | None = None) -> Scenario:
    """Read and validate one scenario file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"scenario file {path} does not exist") from None
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc.strerror or exc}") from None
    return parse_scenario(raw, name or path.stem, str(path))


def _yaml_error(where: str, exc: yaml.YAMLError) -> ScenarioError:
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    context = getattr(exc, "context", None)
    loc = f"{where}:{mark.line + 1}:{mark.column + 1}" if mark is not None else where
    msg = f"{context}: {problem}" if context else problem
    return ScenarioError(f"{loc}: malformed YAML: {msg}")


def _key_lines(node: yaml.Node, prefix: tuple = ()) -> dict[tuple, int]:
    """Line (1-based) of every key and list item of a composed YAML document."""
    out: dict[tuple, int] = {}
    if isinstance(node, yaml.MappingNode):
        for knode, vnode in node.value:
            key = (*prefix, knode.value)
            out[key] = knode.start_mark.line + 1
            out.update(_key_lines(vnode, key))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            key = (*prefix, i)
            out[key] = item.start_mark.line + 1
            out.update(_key_lines(item, key))
    return out


def _locate(message: str, top: str, lines: Mapping[tuple, int]) -> tuple[tuple, int]:
    """The deepest key path under ``top`` that an error message names, and its line."""
    best: tuple = (top,)
    for path in lines:
        if path[0] != top or len(path) <= len(best):
            continue
        ok = True
        for part in path[1:]:
            pattern = rf"\[{part}\]" if isinstance(part, int) else rf"(?<![\w]){re.escape(str(part))}(?![\w])"
            if not re.search(pattern, message):
                ok = False
                break
        if ok:
            best = path
    return best, lines.get(best, lines.get((top,), 1))


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def parse_scenario(text: str | bytes, name: str, where: str = "<scenario>") -> Scenario:
    """Validate a scenario from YAML text or a file's bytes (``where`` names the file in messages)."""
    try:
        if isinstance(text, bytes):
            try:
                text = text.decode("utf-8-sig")
            except UnicodeDecodeError:
                load_yaml(text, where)  # raises the project's message naming the byte
                raise
        try:
            root = yaml.compose(text, Loader=yaml.SafeLoader)  # the line of every key, for messages
        except yaml.YAMLError as exc:
            raise _yaml_error(where, exc) from None
        data = load_yaml(text, where)  # strict: no key given twice
    except ScenarioError:
        raise
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None
    if not isinstance(data, Mapping):
        raise ScenarioError(
            f"{where}:1: a scenario must be a mapping of keys "
            f"{sorted(META_KEYS + ENV_KEYS)}, got {type(data).__name__}"
        )
    lines = _key_lines(root) if root is not None else {}

    def fail(key: str, msg: str) -> ScenarioError:
        path, line = _locate(msg, key, lines)
        return ScenarioError(f"{where}:{line}: key '{_dotted(path)}': {msg}")

    allowed = META_KEYS + ENV_KEYS
    for key in data:
        if key not in allowed:
            line = lines.get((key,), 1)
            raise ScenarioError(f"{where}:{line}: unknown key '{key}'; allowed: {sorted(allowed)}")
    if "reference" not in data:
        raise ScenarioError(
            f"{where}:1: key 'reference' is required (a name, {{kind: ...}} or {{segments: [...]}})"
        )

    env: dict[str, Any] = {}
    for key in ENV_KEYS:
        if key not in data:
            continue
        value = data[key]
        try:
            env[key] = _check_env_value(key, value)
        except ConfigError as exc:
            raise fail(key, str(exc)) from None
    env.setdefault("x0", list(DEFAULT_X0))
    env.setdefault("duration", 90.0)
    try:
        EnvConfig.from_kwargs(**{k: (tuple(v) if k == "x0" else v) for k, v in env.items()})
    except ConfigError as exc:
        msg = str(exc)
        key = next((k for k in ENV_KEYS if k in data and re.search(rf"\b{k}\b", msg)), "reference")
        raise fail(key, msg) from None

    description = data.get("description", "")
    if not isinstance(description, str):
        raise fail("description", f"description must be a string, got {description!r}")
    tags = data.get("tags", [])
    if isinstance(tags, str):
        tags = [tags]
    if not isinstance(tags, list) or not all(isinstance(t, str) and t for t in tags):
        raise fail("tags", f"tags must be a list of names, got {tags!r}")
    order = data.get("order", 100)
    if isinstance(order, bool) or not isinstance(order, int):
        raise fail("order", f"order must be an integer, got {order!r}")
    try:
        seeds = parse_seeds(data.get("seeds", [0]))
    except ConfigError as exc:
        raise fail("seeds", str(exc)) from None
    return Scenario(
        name=name,
        env=env,
        seeds=seeds,
        description=description.strip(),
        tags=tuple(tags),
        order=order,
        source=where,
        raw=dict(data),
    )


def _angle(value: Any, where: str) -> float:
    """A number, or a string ``"<number> deg"`` converted to radians."""
    if isinstance(value, str):
        m = re.fullmatch(r"\s*([-+]?\d*\.?\d+(?:[eE][-+]?\d+)?)\s*(deg|rad)?\s*", value)
        if not m:
            raise ConfigError(f"{where} = {value!r}; expected a number or '<number> deg'")
        v = float(m.group(1))
        return math.radians(v) if m.group(2) == "deg" else v
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    return float(value)


def _check_env_value(key: str, value: Any) -> Any:
    """Validate one env key of a scenario; return its plain-data form."""
    if key == "x0":
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 4:
            raise ConfigError(f"x0 must be four numbers [z (m), dz (m/s), theta, dtheta], got {value!r}")
        return [_angle(v, f"x0[{i}]") for i, v in enumerate(value)]
    if key == "reference":
        validate_reference_spec(value)
        return value
    if key in _SECTIONS:
        from_mapping(_SECTIONS[key], value, key)
        return dict(value or {})
    if key in ("duration", "dt"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number of seconds, got {value!r}")
        return float(value)
    return value  # plant, substeps: checked by EnvConfig.from_kwargs


MAX_SEEDS = 100_000  # seeds of one scenario in one evaluation (a run takes about a second)


def parse_seeds(value: Any) -> tuple[int, ...]:
    """Seeds from an int, a list of ints, or a string ``"0,1,2"`` / ``"0-4"`` (ranges inclusive).

    Seeds are integers in ``[0, 2**32)``, duplicates dropped (first one kept), at most
    :data:`MAX_SEEDS` of them; the count is checked before any list is built.
    """
    if isinstance(value, bool):
        raise ConfigError(f"seeds must be integers, got {value!r}")
    if isinstance(value, int):
        items: list[Any] = [value]
    elif isinstance(value, str):
        items = _seed_ranges(value)
    elif isinstance(value, Iterable) and not isinstance(value, (bytes, Mapping)):
        items = []
        for s in value:
            items.append(s)
            if len(items) > MAX_SEEDS:
                raise ConfigError(
                    f"seeds: more than {MAX_SEEDS} seeds; evaluate at most {MAX_SEEDS} at a time"
                )
    else:
        raise ConfigError(f"seeds must be a list of integers, got {value!r}")
    if not items:
        raise ConfigError("seeds must not be empty")
    for s in items:
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s < 2**32:
            raise ConfigError(f"seeds must be integers in [0, 2**32), got {s!r}")
    return tuple(dict.fromkeys(items))  # duplicates dropped in one pass, order kept


def _seed_ranges(value: str) -> list[int]:
    """``"0,1,5-9"`` -> ``[0, 1, 5, 6, 7, 8, 9]``, refusing more than :data:`MAX_SEEDS` seeds."""
    parts: list[tuple[int, int]] = []
    count = 0
    for part in value.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise ConfigError(f"seed range {part!r} is empty")
        elif re.fullmatch(r"\d+", part):
            lo = hi = int(part)
        else:
            raise ConfigError(f"seeds = {value!r}; expected integers like '0,1,2' or '0-4'")
        if hi >= 2**32:
            raise ConfigError(f"seeds must be integers in [0, 2**32), got {hi} in {part!r}")
        count += hi - lo + 1
        if count > MAX_SEEDS:
            raise ConfigError(
                f"seeds = {value!r} asks for more than {MAX_SEEDS} seeds; evaluate at most {MAX_SEEDS} at a time"
            )
        parts.append((lo, hi))
    return [s for lo, hi in parts for s in range(lo, hi + 1)]


ALL = "all"  # the group of every scenario in scenario_dir()


def _groups(known: Sequence[str], named: Any) -> dict[str, list[str]]:
    """Each tag of the scenarios ``known`` (loaded by ``named``) -> their names, in their
    ``order``; and :data:`ALL` -> every name."""
    tags: dict[str, list[str]] = {}
    for n in sorted(known, key=lambda n: (named(n).order, n)):  # the groups in their first scenario's order
        for t in named(n).tags:
            tags.setdefault(t, []).append(n)
    tags[ALL] = list(known)
    return {t: sorted(names, key=lambda n: (named(n).order, n)) for t, names in tags.items()}


def scenario_groups() -> dict[str, list[str]]:
    """The groups ``--scenarios`` accepts: every tag of the scenarios in :func:`scenario_dir`
    (``course``, ``hardware``, ``robust``, ...) -> its scenarios in order, then ``all``."""
    loaded: dict[str, Scenario] = {}

    def named(n: str) -> Scenario:
        if n not in loaded:
            loaded[n] = load_scenario(scenario_dir() / f"{n}.yaml", n)
        return loaded[n]

    return _groups(available_scenarios(), named)


def resolve_scenarios(specs: Sequence[str] | None) -> list[Scenario]:
    """Scenarios from names, groups (their tags, see :func:`scenario_groups`; ``all``) or YAML
    paths, in order.

    Raises
    ------
    ScenarioError
        For an unknown name (listing the known names and tags) or a bad file.
    """
    specs = list(specs) if specs else [DEFAULT_SUITE]
    known = available_scenarios()
    cache: dict[str, Scenario] = {}

    def named(n: str) -> Scenario:
        if n not in cache:
            cache[n] = load_scenario(scenario_dir() / f"{n}.yaml", n)
        return cache[n]

    out: list[Scenario] = []
    seen: set[tuple[str, str]] = set()

    def add(s: Scenario) -> None:
        if (s.name, s.source) not in seen:
            seen.add((s.name, s.source))
            out.append(s)

    tags: dict[str, list[str]] | None = None
    for spec in specs:
        spec = spec.strip()
        if not spec:
            continue
        if spec.endswith((".yaml", ".yml")) or os.sep in spec or "/" in spec:
            add(load_scenario(spec))
        elif spec in known:
            add(named(spec))
        else:
            if tags is None:
                tags = _groups(known, named)
            if spec not in tags:
                raise ScenarioError(
                    f"unknown scenario {spec!r}; known scenarios: {known}; groups: {sorted(tags)}; "
                    "or give a path to a YAML file"
                )
            for n in sorted(tags[spec], key=lambda n: (named(n).order, n)):
                add(named(n))
    if not out:
        raise ScenarioError("no scenarios given")
    return out
