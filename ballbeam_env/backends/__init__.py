"""Plant backends: where the measurements come from and the voltage goes.

The env runs the EKF, the reference, the reward and ``info`` on top of a backend, so the
simulator and a real rig are interchangeable (``BallBeamEnv(backend=...)``).
"""

from __future__ import annotations

import warnings
from typing import Any

from ballbeam_env.backends.base import Backend, BackendError
from ballbeam_env.backends.sim import SimBackend
from ballbeam_env.validation import check_keys

__all__ = ["Backend", "BackendError", "SimBackend", "BACKENDS", "RIG_SPECS", "make_backend", "parse_rig_spec"]

BACKENDS = ("sim", "rig")
RIG_SPECS = ("emulator", "serial:PORT", "quanser:CARD")


def make_backend(name: str = "sim", config=None, **options: Any):
    """Build a backend by name for an env of ``config`` (an :class:`~ballbeam_env.EnvConfig`,
    required for a rig: its ``dt``, limits, plant parameters and sensor noise are used).

    ``"sim"`` returns None: the env builds its own simulator from its config.

    ``"rig"`` returns a :class:`~ballbeam_env.backends.rig.RigBackend` at the config's ``dt``;
    ``rig=`` says which rig:

    - ``"emulator"``: start the rig emulator in a subprocess on a free loopback port and connect
      to it (stopped by ``close()``). ``emulator={...}`` sets its options: ``latency`` (s),
      ``seed``, ``plant`` (``"friction"``), ``faults`` (``["malformed@100"]``), ``record`` (CSV
      path of the frames it receives), ``z_std``, ``z_std_servo_end``, ``encoder_counts``. The
      plant parameters are the config's; the sensor noise is the config's ``hardware`` if set,
      else 1 mm rising by 4 mm at the servo end with the 4096-count encoder.
    - ``"serial:PORT"``: a do-it-yourself rig speaking the BallBeam protocol on ``PORT``, a port
      name or any pyserial URL (``serial:/dev/ttyACM0``, ``serial:socket://127.0.0.1:5555``);
      ``baudrate=`` (115200).
    - ``"quanser:CARD"``: a Quanser BB01 + SRV02 through Quanser's HIL API, ``CARD`` being the
      board type and optional identifier (``quanser:q2_usb``, ``quanser:q8_usb:1``);
      ``quanser={...}`` sets :class:`~ballbeam_env.backends.quanser.QuanserConfig` fields.

    Every other keyword is a :class:`~ballbeam_env.backends.rig.RigConfig` field (``u_max``,
    ``log_dir``, ``z_max``, ``reset_mode``, ...); ``u_max`` defaults to the smaller of 5 V and
    the config's ``limits.u_max``.

    The same options can ride on the spec, comma-separated ``key=value`` pairs (values read as
    YAML scalars, ``emulator.`` / ``quanser.`` prefixes for the driver's), so that
    ``evaluate.py --rig`` reaches all of them::

        make_backend("rig", cfg, rig="quanser:q2_usb,u_max=1.5,ball_wait=30,quanser.ball_offset=0.004")
    """
    if name == "sim":
        if options:
            raise ValueError(f"the sim backend takes no options, got {sorted(options)}")
        return None
    if name == "rig":
        return _make_rig(config, dict(options))
    raise ValueError(f"unknown backend {name!r}; known: {list(BACKENDS)}")


def _make_rig(config, options: dict[str, Any]):
    from ballbeam_env.backends.rig import RigBackend, RigConfig

    if config is None:
        raise ValueError("the rig backend needs the env's config (make_backend('rig', config, rig=SPEC))")
    cfg = config
    spec = options.pop("rig", None)
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"the rig backend needs rig=SPEC, one of {list(RIG_SPECS)}; got {spec!r}")
    spec, spec_options = parse_rig_spec(spec)
    for key, value in spec_options.items():
        if isinstance(value, dict):
            if options.get(key) is not None and not isinstance(options[key], dict):
                raise ValueError(f"rig option {key!r} given twice")
            options[key] = {**value, **dict(options.get(key) or {})}
        elif key in options:
            raise ValueError(f"rig option {key!r} given both in the spec and as a keyword")
        else:
            options[key] = value
    emulator_opts = options.pop("emulator", None)
    quanser_opts = options.pop("quanser", None)
    baudrate = options.pop("baudrate", 115200)
    options.setdefault("u_max", min(RigConfig.u_max, cfg.limits.u_max))
    rig_cfg = RigConfig.from_options(options)
    if cfg.limits.u_max > rig_cfg.u_max:
        warnings.warn(
            f"the env's limits.u_max ({cfg.limits.u_max:g} V) exceeds the rig's u_max ({rig_cfg.u_max:g} V): the rig "
            "clips the agent's voltage (info['rig_voltage'] is what it sent) while the env's score and the agent's "
            f"context assume {cfg.limits.u_max:g} V; pass limits={{'u_max': {rig_cfg.u_max:g}}} to the env",
            stacklevel=3,
        )
    kind, _, arg = spec.partition(":")
    if kind != "emulator" and emulator_opts is not None:
        raise ValueError("emulator= options are only for rig='emulator'")
    if kind != "quanser" and quanser_opts is not None:
        raise ValueError("quanser= options are only for rig='quanser:CARD'")
    if kind == "emulator" and not arg:
        from ballbeam_env.backends.emulator import spawn_emulator
        from ballbeam_env.backends.serial_driver import SerialDriver

        # The emulator stands in for the rig's microcontroller, which answers in bounded time:
        # it asks for SCHED_FIFO priority 40 (and runs normally if that is refused).
        proc = spawn_emulator(_emulator_args(cfg, {"realtime_priority": 40, **(emulator_opts or {})}))
        try:
            driver = SerialDriver(proc.url, timeout=rig_cfg.read_timeout)
            backend = RigBackend(driver, cfg.dt, rig_cfg, on_close=proc.stop)
        except BaseException:
            proc.stop()
            raise
        backend.emulator = proc
        return backend
    if kind == "serial" and arg:
        from ballbeam_env.backends.serial_driver import SerialDriver

        return RigBackend(SerialDriver(arg, baudrate=baudrate, timeout=rig_cfg.read_timeout), cfg.dt, rig_cfg)
    if kind == "quanser" and arg:
        from ballbeam_env.backends.quanser import QuanserConfig, QuanserDriver

        board, _, ident = arg.partition(":")
        qcfg = QuanserConfig.from_options(quanser_opts)
        driver = QuanserDriver(board, ident or "0", qcfg, L=cfg.plant_params.L, lower_stop=rig_cfg.lower_stop)
        return RigBackend(driver, cfg.dt, rig_cfg)
    raise ValueError(f"unknown rig {spec!r}; known: {list(RIG_SPECS)}")


def parse_rig_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Split ``"KIND[:ARG][,key=value,...]"`` into the rig and its options.

    >>> parse_rig_spec("emulator,u_max=3,emulator.latency=0.01")
    ('emulator', {'u_max': 3, 'emulator': {'latency': 0.01}})
    """
    import yaml

    rig, *pairs = [p.strip() for p in spec.split(",")]
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"rig option {pair!r} in {spec!r} must be key=value")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError:
            value = text
        if isinstance(value, (dict, list)):
            raise ValueError(f"rig option {key}={text!r} must be a single value")
        group, dot, sub = key.partition(".")
        if dot:
            if group not in ("emulator", "quanser"):
                raise ValueError(f"rig option {key!r}: only emulator. and quanser. options are nested")
            options.setdefault(group, {})[sub] = value
        else:
            options[key] = value
    return rig, options


_EMULATOR_KEYS = (
    "latency",
    "seed",
    "plant",
    "faults",
    "record",
    "z_std",
    "z_std_servo_end",
    "encoder_counts",
    "u_limit",
    "theta_stop",
    "realtime_priority",
)


def _emulator_args(cfg, opts: dict[str, Any]) -> list[str]:
    check_keys("emulator options", opts, _EMULATOR_KEYS, ValueError)
    p = cfg.plant_params
    hw = cfg.hardware
    noise = (
        {"z_std": hw.z_std, "z_std_servo_end": hw.z_std_servo_end, "encoder_counts": hw.encoder_counts}
        if (hw.z_std or hw.z_std_servo_end or hw.encoder_counts)
        else {}
    )
    args = ["--K", repr(p.K), "--tau", repr(p.tau), "--mu-s", repr(p.mu_s), "--mu-r", repr(p.mu_r)]
    for key, value in {**noise, **opts}.items():
        if key == "faults":
            for f in [value] if isinstance(value, str) else value:
                args += ["--fault", str(f)]
        else:
            args += ["--" + key.replace("_", "-"), str(value)]
    return args
