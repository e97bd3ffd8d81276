"""``BallBeam-v0``: the ball and beam of the course benchmark as a Gymnasium environment."""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ballbeam_env.backends.base import Backend
from ballbeam_env.backends.sim import SimBackend
from ballbeam_env.config import EnvConfig, check_x0
from ballbeam_env.core import fill_observation, reference_plan, reference_rows, reset_options, voltages
from ballbeam_env.kernels import observation_layout, observe_batch, score_row
from ballbeam_env.observer import EKF, ekf_constants, sigmoid_terms
from ballbeam_env.params import ConfigError
from ballbeam_env.reference_grid import ReferenceGrid
from ballbeam_env.references import Reference, make_reference, reference_is_random
from ballbeam_env.viability import start_viability

__all__ = ["BallBeamEnv", "make_env"]


class BallBeamEnv(gym.Env[NDArray[np.float64], NDArray[np.float32]]):
    """
    ## Description

    A steel ball rolls on a beam that a servo tilts through a lever arm (Quanser BB01 on an SRV02).
    The agent sets the servo's motor voltage so that the ball follows a reference trajectory
    ``z_ref(t)``, with little energy and without leaving the safe region. This is the benchmark of
    a university nonlinear-control course; the plant is eq. (1) of the course report::

        ddz      = (5 g / 7)(r_g / L) sin(theta) - (5/7)(L/2 - z)(r_g / L)^2 dtheta^2 cos^2(theta)
        ddtheta  = -dtheta / tau + (K / tau) u

    with g = 9.81 m/s^2, r_g = 0.0254 m, L = 0.4255 m, K = 1.5 rad/(s V), tau = 0.025 s,
    integrated over each dt = 10 ms with the input held. As on the rig, only the ball position
    and the servo angle are measured: the agent sees the estimate of the report's Extended
    Kalman Filter, not the true state.

    ## Action Space

    ``Box(-10, 10, (1,), float32)``: the motor voltage in volts. Values outside are clipped (the
    course saturates at 10 V). A NaN or infinite action raises ``ValueError``.

    ## Observation Space

    ``Box(low, high, (9 + n,), float64)`` (generous finite bounds, ``ObservationSpec.bounds``) with ``n = preview_points`` (default 40, so 49):

    | index      | unit                   | entry                                                     |
    |------------|------------------------|-----------------------------------------------------------|
    | 0          | m                      | EKF estimate of the ball position z                       |
    | 1          | m/s                    | EKF estimate of the ball velocity                         |
    | 2          | rad                    | EKF estimate of the servo angle theta                     |
    | 3          | rad/s                  | EKF estimate of the servo rate                            |
    | 4, 5, 6    | m, m/s, m/s^2          | z_ref(t) and its first two derivatives                    |
    | 7 .. 6+n   | m                      | preview z_ref(t + i h / n), i = 1..n (h = preview_horizon, default 2 s) |
    | 7+n        | V                      | voltage applied over the last interval (0 at reset)       |
    | 8+n        | s                      | time since the start of the episode                       |

    ``observation="measurement"`` replaces entries 0-3 by the measured ``[z, theta]`` (the vector is
    two shorter); ``observation="state"`` by the true state. :class:`ObservationSpec` (in
    ``env.unwrapped.obs_spec``) gives the slices by name.

    ## Rewards

    The reward is the negative of each sample's share of the course score
    ``J_total = 1800 J_tracking + 5 J_energy + 10 J_safety``::

        r_k = -(1800 (z_{k+1} - zr_{k+1})^2 + 5 u_k^2) dt / T  -  10 [first unsafe sample]

    where a sample with t > 1 s is unsafe if |z| >= 0.19 m or |theta| >= 60 deg. The first step
    also carries the tracking share of sample 0, the last one the energy of sample N (the held
    input, u_N = u_{N-1}), so the rewards of a complete episode sum to
    ``-info["episode_cost"]["total"]``. A run that stops early scores infinity in the course;
    its last reward carries a finite ``termination_penalty`` (default 100) instead, so that
    learning still works.

    ## Starting State

    ``x0 = [0, 0, -55 deg, 0]``: the ball at rest at the centre, the servo at its lower stop
    (``x0=`` or ``reset(options={"x0": ...})`` change it; the course's tester starts at
    ``[-0.19, 0, 0, 0]``). The EKF starts at the first measurement with zero rates and
    ``P0 = 0.1 I``.

    ## Episode End

    - Termination: the ball leaves the beam (|z| > 0.25 m) or the servo passes its range
      (|theta| > pi/2 - 0.01 rad), where the course simulator stops.
    - Truncation: at the horizon, ``duration`` / ``dt`` steps (90 s = 9000 steps by default).

    At the end, ``info["episode_cost"]`` holds ``tracking`` (1800 J_tracking), ``energy``
    (5 J_energy), ``safety`` (10 J_safety) and ``total`` (``inf`` for a run that stopped early).

    ## Information

    At every step and at reset: ``state`` (true state, absent on a rig), ``time`` (s),
    ``reference`` (z_ref, m), ``voltage`` (the input applied, after saturation, V; 0 at reset),
    ``estimate`` (EKF state), ``measurement`` (``[z, theta]``) and ``safe`` (the sample is inside
    |z| < 0.19 m and |theta| < 60 deg). At reset also ``viability``: ``"viable"``, ``"unviable"``
    (no input within the voltage limit keeps |z| < 0.19 m after 1 s from this start, proved for
    eq. 1) or ``"undetermined"`` (:func:`ballbeam_env.viability.start_viability`). At the step that
    terminates an episode, ``stop_reason`` (``"ball off the beam"`` or ``"servo past its range"``);
    at the end of an episode (terminated, or truncated at the horizon) ``episode_cost``.

    ## Arguments

    ``gym.make("BallBeam-v0", reference="sine", amplitude=0.1)`` and so on; every option is a field
    of :class:`~ballbeam_env.config.EnvConfig`: ``reference`` (``"random"`` by default, or
    ``"sine"``, ``"square"``, ``"tester"``, ``"constant"``, a mapping, a callable), ``amplitude``,
    ``period``, ``level``, ``duration``, ``dt``, ``x0``, ``plant`` (``"ideal"``/``"friction"``),
    ``plant_params``, ``ekf``, ``weights``, ``limits``, ``hardware`` (sensor noise, encoder,
    input delay), ``randomize`` (per-episode K, tau, friction), ``observation``,
    ``preview_horizon``, ``preview_points``, ``termination_penalty``, ``substeps``; and
    ``backend`` (a :class:`~ballbeam_env.backends.Backend`, the simulator by default) and
    ``ekf_impl`` (``"fast"``, the default: the compiled batch EKF on one env; ``"filterpy"``: the
    same filter through filterpy's ``ExtendedKalmanFilter``, the reference, about 10x slower).

    Errors: a bad option (an unknown key, a value out of range, ``x0`` with the ball off the
    beam, an unknown ``backend`` or ``render_mode``, ``reset(options=...)`` that is not a
    mapping) raises :class:`~ballbeam_env.ConfigError` (a ``ValueError``) naming it. An action
    that is not numeric (a string, a bool, None) raises ``TypeError``; one of the wrong shape, NaN
    or infinite ``ValueError``. Sizes are bounded so that an env fits in memory: at most
    ``1e8`` steps per episode (``duration / dt``) and ``2**22`` segments of a random reference
    (``(duration + preview_horizon) / period_min``); a fixed reference of more than ``2**17``
    samples is evaluated in windows rather than for the whole episode.

    ## Version History

    - v0: initial release. The registration sets no ``max_episode_steps``: the env truncates
      itself at its horizon (it first set 9000, whose ``TimeLimit`` cut a horizon longer than 90 s
      short, without ``info["episode_cost"]``; the default 90 s episode is the same either way).
      ``gym.make(..., max_episode_steps=N)`` still adds a ``TimeLimit`` that truncates at ``N``
      steps, without a score if that is before the horizon.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        render_mode: str | None = None,
        backend: Backend | str | None = None,
        ekf_impl: str = "fast",
        **kwargs: Any,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode = {render_mode!r}; allowed: None or {self.metadata['render_modes']}"
            )
        if not (
            backend is None
            or isinstance(backend, (str, Backend))
            and (backend == "sim" or isinstance(backend, Backend))
        ):
            raise ConfigError(
                f"backend = {backend!r}; allowed: None or 'sim' (the simulator) or a Backend instance "
                "(a rig: ballbeam_env.backends.make_backend('rig', config, rig=SPEC))"
            )
        self.config = cfg = EnvConfig.from_kwargs(**kwargs)
        self.render_mode = render_mode
        self.obs_spec = spec = cfg.observation
        self.dt = cfg.dt
        self.n_steps = cfg.n_steps
        self.backend = (
            backend
            if isinstance(backend, Backend)
            else SimBackend(cfg.plant_params, cfg.plant, cfg.dt, cfg.hardware, cfg.randomize, cfg.substeps)
        )
        if cfg.observation.kind == "state" and not self.backend.provides_state:
            raise ConfigError(
                f"observation = 'state'; allowed with this backend ({type(self.backend).__name__}, which has "
                "no true state: a rig measures z and theta only): 'estimate' or 'measurement'"
            )
        self.ekf = EKF(cfg.plant_params, cfg.ekf, cfg.dt, impl=ekf_impl)
        u_max = self._u_max = cfg.limits.u_max
        self.action_space = spaces.Box(-u_max, u_max, shape=(1,), dtype=np.float32)
        low, high = spec.bounds(u_max, cfg.duration)
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self.score = cfg.step_score()
        self._kind = spec.kind
        self._layout = (spec.n_state, spec.preview, spec.u_prev, spec.time)
        self._times = np.concatenate(([0.0], spec.preview_offsets))
        # The reference on the sample grid (None: preview points between samples, evaluated at
        # their exact times every step). A fixed reference of a not too long episode is
        # evaluated once and kept; any other (a random one, drawn at every reset) is evaluated
        # in windows from each reset (many episodes end early).
        stride, self._windowed = reference_plan(cfg)
        self._random_ref = reference_is_random(cfg.reference)
        window = min(self.n_steps + 1, 1024) if self._windowed else self.n_steps + 1
        self._grid = None if stride is None else ReferenceGrid(1, cfg.dt, stride, spec.preview_points, window)
        self._obs = np.zeros(spec.size)
        self._init_kernel_buffers()
        self._k = -1  # -1: reset() not called yet
        self._done = False
        self.reference: Reference | None = None
        self._renderer = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; ``options={"x0": [z, dz, theta, dtheta]}`` sets its initial state."""
        options = reset_options(options, ("x0",))
        super().reset(seed=seed)
        cfg = self.config
        x0 = check_x0(options["x0"], "options['x0']", cfg.limits) if "x0" in options else cfg.x0
        new_reference = self.reference is None or self._random_ref
        if new_reference:
            horizon = cfg.duration + cfg.observation.preview_horizon
            self.reference = make_reference(cfg.reference, self.np_random, horizon, cfg.reference_params)
        if self._grid is not None and (new_reference or self._windowed):
            self._grid.assign([0], [self.reference], first=128 if self._windowed else None)
        y = np.asarray(self.backend.reset(np.asarray(x0, dtype=float), self.np_random), dtype=float)
        self._check_measurement(y)
        x_hat = self.ekf.reset(y)
        self._k = 0
        self._done = False
        self._u = 0.0
        self._sums[:] = 0.0
        self._unsafe[0] = False
        x = self.backend.state if self.backend.provides_state else None
        z_ref = self._fill_obs(x_hat, y, 0.0, x)
        z, th = self._scored(y, x)
        self._e0[0], safe = self.score.start(z, th, z_ref)
        info = self._info(x_hat, y, z_ref, x, safe)
        info["viability"] = start_viability(x0, cfg.plant_params, cfg.limits, cfg.weights)
        return self._obs.copy(), info

    def step(self, action: Any) -> tuple[NDArray[np.float64], SupportsFloat, bool, bool, dict[str, Any]]:
        if self._k < 0:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended; call reset() before step()")
        u = voltages(action, None, self._u_max)
        y = np.asarray(self.backend.apply(u), dtype=float)
        self._check_measurement(y)
        self._k = k = self._k + 1
        x = self.backend.state if self.backend.provides_state else None  # the true state, once
        self._u = u
        z_ref = self._observe(u, y, x, k)
        flags = self._flags
        reward, safe = float(self._reward[0]), bool(flags[0, 0])
        terminated, truncated = bool(flags[1, 0]), bool(flags[2, 0])
        x_hat = self._XH[0].copy()
        info = self._info(x_hat, y, z_ref, x, safe)
        if terminated:
            info["stop_reason"] = self.score.stop_reason(self._scored(y, x)[0])
        if terminated or truncated:
            self._done = True
            info["episode_cost"] = self.episode_cost(completed=not terminated)
        if self.render_mode == "human":
            self.render()
        return self._obs.copy(), reward, terminated, truncated, info

    def episode_cost(self, completed: bool = True) -> dict[str, float]:
        """The score of the episode so far: tracking, energy, safety and total (inf if not completed)."""
        sums = self._sums
        return self.score.episode_cost(float(sums[0, 0]), float(sums[0, 1]), bool(self._unsafe[0]), completed)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                'You can specify the render_mode at initialization, e.g. gym.make("BallBeam-v0", render_mode="rgb_array")'
            )
            return None
        if self._renderer is None:
            from ballbeam_env.render import Renderer

            self._renderer = Renderer(self.config.plant_params, self.render_mode, self.metadata["render_fps"])
        state = self.backend.state if self.backend.provides_state else None
        if state is None:
            state = self.ekf.x
        z_ref = float(self._obs[self.obs_spec.ref][0]) if self._k >= 0 else 0.0
        return self._renderer.draw(state, z_ref, self._u if self._k > 0 else 0.0)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.backend.close()

    # ------------------------------------------------------------------ helpers
    def _init_kernel_buffers(self) -> None:
        """The arrays of one env, shaped as a batch of one, that :func:`~ballbeam_env.kernels.observe_batch`
        reads and writes (the EKF's own component columns with the fast EKF)."""
        cfg, ekf = self.config, self.ekf
        self._fast_ekf = ekf.impl == "fast"
        self._XH = ekf.xc if self._fast_ekf else np.zeros((1, 4))
        self._PH = ekf.Pc if self._fast_ekf else np.zeros((1, 10))
        self._E = ekf.constants if self._fast_ekf else ekf_constants(cfg.plant_params, cfg.ekf)
        self._e_sig = ekf.e_sig if self._fast_ekf else np.zeros(1)
        self._X1, self._Y1 = np.zeros((1, 4)), np.zeros((1, 2))
        self._u1, self._k1 = np.zeros(1), np.zeros(1, dtype=np.int64)
        self._ref3 = np.zeros((3, 1))
        self._zr1, self._dzr1, self._ddzr1 = self._ref3
        self._preview1 = np.zeros((1, self.obs_spec.preview_points))
        self._obs1 = self._obs.reshape(1, -1)
        self._scored1 = (self._X1[:, 0], self._X1[:, 2]) if self.backend.provides_state else self._Y1.T
        self._score_row, self._obs_layout = score_row(self.score), observation_layout(self.obs_spec)
        self._e0, self._sums, self._unsafe = np.zeros(1), np.zeros((1, 2)), np.zeros(1, dtype=bool)
        self._reward, self._flags = np.zeros(1), np.zeros((3, 1), dtype=bool)

    def _observe(self, u: float, y: NDArray, x: NDArray | None, k: int) -> float:
        """EKF (the fast one inside the kernel), observation and score of sample ``k``, as a batch
        of one through :func:`~ballbeam_env.kernels.observe_batch`; returns ``z_ref``."""
        if self._fast_ekf:
            sigmoid_terms(self._XH[:, 0], self.config.ekf, self._e_sig)
        else:
            self._XH[0] = self.ekf.step(u, y)
        self._Y1[0] = y
        if x is not None:
            self._X1[0] = x
        self._u1[0] = u
        self._k1[0] = k
        if self._grid is not None:
            zr, dzr, ddzr, ahead = self._grid.lookup_one(k)
        else:
            zr, dzr, ddzr, ahead = (
                v[0] for v in reference_rows([self.reference], np.array([k * self.dt]), self._times)
            )
        ref = self._ref3
        ref[0, 0], ref[1, 0], ref[2, 0] = zr, dzr, ddzr
        self._preview1[0] = ahead
        zs, ths = self._scored1
        observe_batch(
            self._XH, self._PH, self._X1, self._Y1, self._u1, self._k1, self.dt, self._E, self._e_sig,
            self._fast_ekf, self._zr1, self._dzr1, self._ddzr1, self._preview1, self._obs_layout,
            self._obs1, zs, ths, self._score_row, self._e0, self._sums, self._unsafe, self._reward, self._flags,
        )  # fmt: skip
        return float(zr)

    def _check_measurement(self, y: NDArray) -> None:
        if y.shape != (2,) or not (math.isfinite(y[0]) and math.isfinite(y[1])):
            raise RuntimeError(
                f"the backend returned an invalid measurement {y!r}; expected finite [z, theta]"
            )

    def _scored(self, y: NDArray, x: NDArray | None) -> tuple[float, float]:
        """Ball position and servo angle the score uses: the true ones (``x``, from a backend that
        provides its state), or the measured ones on a rig."""
        if x is not None:
            return float(x[0]), float(x[2])
        return float(y[0]), float(y[1])

    def _fill_obs(self, x_hat: NDArray, y: NDArray, t: float, x: NDArray | None) -> float:
        kind = self._kind
        first = x_hat if kind == "estimate" else y if kind == "measurement" else x
        if self._grid is not None:
            ref = self._grid.lookup_one(self._k)
        else:
            ref = tuple(v[0] for v in reference_rows([self.reference], np.array([t]), self._times))
        fill_observation(self._obs, self._layout, first, ref, self._u, t)
        return ref[0]

    def _info(self, x_hat, y, z_ref, x, safe) -> dict[str, Any]:
        info = {
            "time": self._k * self.dt,
            "reference": z_ref,
            "voltage": self._u if self._k > 0 else 0.0,
            "estimate": x_hat,  # (a fresh array from the EKF at every step)
            "measurement": y.copy(),
            "safe": bool(safe),
        }
        if x is not None:
            info["state"] = x
        extra = self.backend.info()
        if extra:
            info.update(extra)
        return info


def make_env(render_mode: Any = None, **kwargs: Any) -> gym.Env:
    """``gym.make("BallBeam-v0", ...)``'s entry point: ``BallBeamEnv(render_mode, **kwargs)``,
    in :class:`gymnasium.wrappers.RenderCollection` for ``"rgb_array_list"``.

    (A function rather than the class, so that Gymnasium leaves the check of ``render_mode`` to
    the env, which raises :class:`~ballbeam_env.ConfigError` for any other value; Gymnasium's own
    check fails with an ``AttributeError`` on a value that is not a string.)
    """
    modes = BallBeamEnv.metadata["render_modes"]
    if (
        isinstance(render_mode, str)
        and render_mode.endswith("_list")
        and render_mode[: -len("_list")] in modes
    ):
        from gymnasium.wrappers import RenderCollection

        return RenderCollection(BallBeamEnv(render_mode=render_mode[: -len("_list")], **kwargs))
    return BallBeamEnv(render_mode=render_mode, **kwargs)
