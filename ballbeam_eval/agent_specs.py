"""What ``--agents`` accepts, and how each kind of agent is built for a run.

============================ ===========================================================
spec                         agent
============================ ===========================================================
``pid_lqr``                  a preset of ``agents.available()`` (``configs/agents/*.yaml``)
``ppo:PATH``, ``sac:PATH``   a trained model, loaded by ``agents.load(PATH)``; the env is
(also ``td3:PATH``)          built with the observation layout it was trained with
``module:callable``          ``callable(context: AgentContext)`` returns an object with
``path/to/file.py:callable`` ``predict`` (stable-baselines3's signature); imported, never eval'd
============================ ===========================================================
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import inspect
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.run_record import ALGOS
from ballbeam_env.params import ConfigError

__all__ = [
    "AgentSpec",
    "AgentError",
    "parse_agent",
    "parse_agents",
    "build_agent",
    "default_agents",
    "pretrained_dir",
    "LAYOUT_KEYS",
    "LEARNED",
]

LEARNED = ALGOS  # the one list, agents.run_record.ALGOS
# The env settings a learned agent brings: its observation layout. Everything else (plant,
# reference, noise, horizon, EKF, limits, weights) is the scenario's, the same for every agent.
LAYOUT_KEYS = ("observation", "preview_horizon", "preview_points")


class AgentError(ConfigError):
    """An agent spec is unknown, or its model file or factory cannot be used."""


@dataclass(frozen=True)
class AgentSpec:
    """A validated ``--agents`` entry.

    Attributes
    ----------
    name : str
        As shown on the leaderboard (the preset name, ``ppo:PATH``, ``module:callable``).
    kind : str
        ``"preset"``, ``"ppo"`` / ``"sac"`` / ``"td3"`` or ``"callable"``.
    target : str
        The preset name, the model path or the ``module:callable``.
    config : dict
        What identifies the agent (the preset's file content, the model's file hash, ...),
        stored with each run; :attr:`config_hash` hashes it.
    """

    name: str
    kind: str
    target: str
    config: Mapping[str, Any] = field(default_factory=dict)
    trusted: bool = False  # --trust-model: a plain SB3 zip may be loaded (SB3 unpickles it)

    @property
    def config_hash(self) -> str:
        blob = json.dumps(self.config, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------- parsing
def _model_files(path: Path) -> list[Path]:
    """The files that make a trained agent: the model ``agents.load`` picks (a run folder's
    ``best/`` model if there is one, else its final ``model.json`` + ``model.pt`` or SB3
    ``model.zip``), the files beside it (normalisation statistics) and the run's record
    (``run.json``). Logs and checkpoints are left out."""
    if path.is_file():
        folder = path.parent
        run = folder if (folder / "run.json").is_file() else folder.parent
        files = [path] + [p for p in folder.glob("*.json")]
        if path.suffix in (".json", ".pt"):  # a safe model: its record and its weights
            files.append(folder / "model.pt")
    else:
        run = path
        best = path / "best"
        folder = best if (best / "model.json").is_file() or (best / "model.zip").is_file() else path
        files = [p for p in folder.iterdir() if p.is_file() and p.suffix in (".pt", ".zip", ".json", ".pkl")]
    files.append(run / "run.json")
    return sorted({p for p in files if p.is_file()})


def _file_digest(path: Path) -> str:
    """sha256 over the names and contents of a trained agent's files (:func:`_model_files`)."""
    h = hashlib.sha256()
    root = path if path.is_dir() else path.parent
    for p in _model_files(path):
        h.update(str(p.relative_to(root) if p.is_relative_to(root) else p.name).encode())
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


RL_INSTALL = "pip install torch==2.13.0 && pip install -e '.[rl]'"  # the CPU torch build first


def rl_stack_missing() -> str | None:
    """Why the RL stack (torch, stable-baselines3) cannot be imported, or None if it can."""
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        return f"the RL stack is not installed ({exc})"
    return None


def _load_learned(kind: str, path: str, trusted: bool = False) -> Any:
    """``agents.load(path)``, with the errors a user can act on turned into :class:`AgentError`.

    ``trusted`` (``--trust-model``) lets it load a plain stable-baselines3 zip, which unpickles."""
    import agents

    loader = getattr(agents, "load", None)
    if loader is None:
        try:
            from agents.learned import load as loader  # type: ignore[no-redef]
        except ImportError as exc:
            raise AgentError(
                f"cannot load {kind}:{path}: learned agents are not available in this installation "
                f"(agents.load is missing: {exc}); install the RL extra: pip install -e '.[rl]'"
            ) from None
    p = Path(path)
    if not p.exists():
        raise AgentError(f"{kind}:{path}: no such model file or run folder")
    try:
        kwargs: dict[str, Any] = {}
        params = inspect.signature(loader).parameters
        if "algo" in params:
            kwargs["algo"] = kind
        if trusted and "trusted" in params:
            kwargs["trusted"] = True
        return loader(path, **kwargs)
    except (ConfigError, FileNotFoundError) as exc:
        raise AgentError(f"cannot load {kind}:{path}: {exc}") from None
    except ImportError as exc:  # not the file's fault: a missing package, said as such
        missing = rl_stack_missing()
        if missing is not None:
            raise AgentError(
                f"cannot load {kind}:{path}: learned agents need the RL extra: {missing}; {RL_INSTALL}"
            ) from None
        raise AgentError(f"cannot load {kind}:{path}: an import failed: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt model raises anything (zip, pickle, torch)
        raise AgentError(
            f"cannot load {kind}:{path}: the model file is unreadable or corrupt "
            f"({type(exc).__name__}: {exc})"
        ) from None


def _import_callable(target: str) -> Any:
    module, _, attr = target.rpartition(":")
    try:
        if module.endswith(".py"):
            path = Path(module)
            if not path.is_file():
                raise AgentError(f"agent {target!r}: no such file {module}")
            name = f"_ballbeam_user_agent_{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:8]}"
            if name in sys.modules:
                mod = sys.modules[name]
            else:
                spec = importlib.util.spec_from_file_location(name, path)
                mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
                sys.modules[name] = mod
                spec.loader.exec_module(mod)  # type: ignore[union-attr]
        else:
            if os.getcwd() not in sys.path and "" not in sys.path:
                sys.path.append(os.getcwd())  # a module in the current folder, as `python -m` would find it
            mod = importlib.import_module(module)
    except AgentError:
        raise
    except ModuleNotFoundError as exc:
        raise AgentError(f"agent {target!r}: cannot import module {module!r} ({exc})") from None
    except SystemExit as exc:  # the user's module called sys.exit while importing
        raise AgentError(f"agent {target!r}: importing {module!r} called sys.exit({exc.code!r})") from None
    except Exception as exc:  # noqa: BLE001 - the user's module failed while importing
        raise AgentError(
            f"agent {target!r}: importing {module!r} failed: {type(exc).__name__}: {exc}"
        ) from None
    fn = mod
    for part in attr.split("."):
        if not part.isidentifier() or not hasattr(fn, part):
            raise AgentError(f"agent {target!r}: module {module!r} has no attribute {attr!r}")
        fn = getattr(fn, part)
    if not callable(fn):
        raise AgentError(f"agent {target!r}: {attr!r} is not callable")
    return fn


def _check_preset(name: str) -> dict[str, Any]:
    """The content of preset ``name``, its parameters and safety settings validated as
    ``agents.make`` builds them (without building the agent): a bad preset is an error before
    any run, naming the file and the key."""
    from agents.presets import config_dir, preset_config
    from agents.safety import SafetyConfig

    try:
        preset, _, _ = preset_config(name)
        safety = preset.get("safety", {})
        if safety is not False:
            if not isinstance(safety, Mapping) and safety is not None:
                raise ConfigError(f"safety must be a mapping of filter settings or false, got {safety!r}")
            SafetyConfig.from_options(dict(safety or {}))
    except ConfigError as exc:
        where = config_dir() / f"{name}.yaml"
        message = str(exc)
        raise AgentError(message if message.startswith(str(where)) else f"{where}: {message}") from None
    return preset


def _model_path_text(path: str) -> str:
    """A model path written one way: relative to the working folder when inside it, else
    absolute; no trailing separator (``ppo:runs/x/``, ``ppo:./runs/x`` and ``ppo:/abs/runs/x`` run
    from the folder above ``runs`` are all ``runs/x``)."""
    full = Path(os.path.abspath(os.path.expanduser(path)))
    try:
        return full.relative_to(Path.cwd()).as_posix() or "."
    except ValueError:
        return str(full)


def parse_agent(spec: str, known: list[str] | None = None, trusted: bool = False) -> AgentSpec:
    """Validate one ``--agents`` entry (see the module docstring); raise :class:`AgentError`."""
    spec = spec.strip()
    if known is None:
        import agents

        known = agents.available()
    kind, sep, rest = spec.partition(":")
    if sep and kind in LEARNED:
        if not rest:
            raise AgentError(f"agent {spec!r}: give the model path, e.g. {kind}:runs/{kind}-0")
        rest = _model_path_text(rest)
        spec = f"{kind}:{rest}"  # one name (and row) however the path was spelled
        agent = _load_learned(kind, rest, trusted)
        env_kwargs = dict(getattr(agent, "env_kwargs", None) or {})
        config = {
            "kind": kind,
            "path": rest,
            "sha256": _file_digest(Path(rest)),
            "env_kwargs": _jsonable(env_kwargs),
        }
        return AgentSpec(name=spec, kind=kind, target=rest, config=config, trusted=trusted)
    if sep:
        if not rest:
            raise AgentError(f"agent {spec!r}: expected module:callable")
        fn = _import_callable(spec)
        try:
            src = inspect.getsourcefile(fn)
        except TypeError:
            src = None
        config: dict[str, Any] = {"kind": "callable", "target": spec}
        if src and Path(src).is_file():
            config["source_sha256"] = hashlib.sha256(Path(src).read_bytes()).hexdigest()
        return AgentSpec(name=spec, kind="callable", target=spec, config=config)
    if spec in known:
        return AgentSpec(
            name=spec,
            kind="preset",
            target=spec,
            config={"kind": "preset", "preset": _jsonable(_check_preset(spec))},
        )
    raise AgentError(
        f"unknown agent {spec!r}; available presets: {known}; or a trained model as ppo:PATH / sac:PATH, "
        "or your own factory as module:callable"
    )


def parse_agents(specs: list[str] | None, trusted: bool = False) -> list[AgentSpec]:
    """Validate the ``--agents`` list (default: every preset)."""
    import agents

    known = agents.available()
    if not specs:
        if not known:
            raise AgentError("no agent presets found in configs/agents/; name agents with --agents")
        specs = known
    out: list[AgentSpec] = []
    for s in specs:
        if s.strip():
            a = parse_agent(s, known, trusted)
            if a.name not in [o.name for o in out]:
                out.append(a)
    if not out:
        raise AgentError("no agents given")
    return out


def pretrained_dir() -> Path:
    """The repository's ``pretrained/`` folder (beside the packages in a checkout; a wheel has none)."""
    return Path(__file__).resolve().parents[1] / "pretrained"


def _shipped_models(folder: Path) -> list[str]:
    """``ALGO:PATH`` of every trained agent in ``folder`` (a subfolder with ``run.json`` and
    ``model.json``), sorted by name; the algorithm is read from the run record as JSON."""
    specs = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        if not ((sub / "run.json").is_file() and (sub / "model.json").is_file()):
            continue
        try:
            algo = json.loads((sub / "run.json").read_text()).get("algo")
        except (OSError, ValueError, AttributeError):
            continue
        if algo in LEARNED:
            try:
                path = sub.relative_to(Path.cwd())
            except ValueError:
                path = sub
            specs.append(f"{algo}:{path}")
    return specs


def default_agents() -> tuple[list[str], str | None]:
    """The agents of the default leaderboard: every preset, then the shipped pretrained agents
    (``pretrained/*``) when they and the RL stack are there; and, when they are missing, one line
    saying why (``None`` when nothing is missing)."""
    import agents

    specs = list(agents.available())
    folder = pretrained_dir()
    learned = _shipped_models(folder)
    if not learned:
        if folder.is_dir():
            why = f"no models in {folder}"
        else:
            why = "no pretrained/ folder (a wheel ships none; run from a clone of the repository)"
        return specs, f"note: no learned agents on this leaderboard: {why}"
    missing = rl_stack_missing()
    if missing is not None:
        return specs, f"note: the learned agents ({', '.join(learned)}) are left out: {missing}; {RL_INSTALL}"
    return specs + learned, None


def _jsonable(obj: Any) -> Any:
    """Plain JSON data from dataclasses, tuples and numpy scalars (for storing configs)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if hasattr(obj, "item"):
        try:
            return obj.item()
        except (TypeError, ValueError):
            pass
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return repr(obj)


# ---------------------------------------------------------------------------- building
def env_kwargs_for(spec: AgentSpec, scenario_kwargs: Mapping[str, Any]) -> tuple[dict[str, Any], Any]:
    """The env settings of a run of ``spec``, and the loaded learned agent (or None).

    A learned agent's observation layout (:data:`LAYOUT_KEYS` of its ``env_kwargs``) is kept;
    everything else comes from the scenario. A different control period is an error.
    """
    kwargs = dict(scenario_kwargs)
    if spec.kind not in LEARNED:
        return kwargs, None
    agent = _load_learned(spec.kind, spec.target, spec.trusted)
    trained = dict(getattr(agent, "env_kwargs", None) or {})
    for key in LAYOUT_KEYS:
        if key in trained:
            kwargs[key] = trained[key]
    dt_trained = trained.get("dt", 0.01)
    if abs(float(dt_trained) - float(kwargs.get("dt", 0.01))) > 1e-12:
        raise AgentError(
            f"{spec.name} was trained with dt = {dt_trained} s, the scenario runs at "
            f"dt = {kwargs.get('dt', 0.01)} s"
        )
    return kwargs, agent


def build_agent(spec: AgentSpec, env_config: Any, safety: bool, loaded: Any = None) -> Any:
    """The agent of ``spec`` for an env of ``env_config``, behind the CBF filter if ``safety``."""
    import agents
    from agents.base import AgentContext

    ctx = AgentContext.from_env_config(env_config)
    if spec.kind == "preset":
        try:
            return agents.make(spec.target, context=ctx, safety=safety)
        except ImportError as exc:
            raise AgentError(f"agent {spec.name!r} cannot be built: {exc}") from None
    if spec.kind in LEARNED:
        agent = loaded if loaded is not None else _load_learned(spec.kind, spec.target, spec.trusted)
    else:
        agent = _import_callable(spec.target)(ctx)
        if not callable(getattr(agent, "predict", None)):
            raise AgentError(
                f"agent {spec.name!r}: the factory returned {type(agent).__name__}, "
                "which has no predict(observation, state, episode_start, deterministic)"
            )
    if safety:
        try:
            from agents.safety import SafetyFilter
        except ImportError as exc:
            raise AgentError(
                f"--safety-filter on needs agents.safety ({exc}); use --safety-filter off"
            ) from None
        # A factory that returns an agent already behind the filter chose its settings: a second,
        # default filter around it would override them (the outer one decides the voltage).
        if not isinstance(agent, SafetyFilter):  # (a learned residual: its base preset's settings)
            agent = SafetyFilter(agent, ctx, **dict(getattr(agent, "safety_options", None) or {}))
    return agent
