"""``gym.make_vec("BallBeam-v0", num_envs=N)``: N ball-and-beam envs stepped as one compiled batch.

The vector env runs the single env's simulation path (:mod:`ballbeam_env.core`) on ``N`` envs:
the same voltage parsing and the model's functions compiled into :mod:`ballbeam_env.kernels`.
A step is one kernel call, :func:`~ballbeam_env.kernels.vector_step` (plant, measurement, EKF,
reference lookup, observation, info and score of every env: the integrator
:func:`ballbeam_env.dynamics.step_scalar`, the EKF :func:`~ballbeam_env.observer.ekf_step_row`,
the score :func:`~ballbeam_env.scoring.score_sample`), on a state block with one row per env; the
resets draw from each env's generator in NumPy and run the rest compiled
(:meth:`~ballbeam_env.reference_grid.ReferenceGrid.assign_random`,
:func:`~ballbeam_env.kernels.vector_start`). The sensors' noise and the input delay come from
:mod:`ballbeam_env.sensors`, the references from :class:`ballbeam_env.reference_grid.ReferenceGrid`
(one row of tables per env in aligned windows, or one row for a reference shared by all).
``compiled=False`` runs the NumPy functions themselves (:func:`~ballbeam_env.dynamics.step_components`,
:func:`~ballbeam_env.observer.ekf_step_components`, :class:`~ballbeam_env.scoring.StepScore`, the
reference objects) on arrays of shape ``(N,)`` instead: the readable reference the kernels are
tested against (``tests/test_kernels.py``).
Env ``i`` of ``reset(seed=s)`` is therefore the single env after ``reset(seed=s + i)``:
``tests/test_vector_env.py`` checks 1e-12; both run the same model functions, so here they agree
bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import types
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env import kernels as kn
from ballbeam_env.config import EnvConfig, check_start_states
from ballbeam_env.core import fill_observation, reference_plan, reference_rows, reset_options, voltages
from ballbeam_env.kernels import (
    PLANT_ROWS,
    ended_costs,
    observation_layout,
    plant_batch,
    plant_rows,
    score_row,
    vector_start,
    vector_step,
    vector_write,
)
from ballbeam_env.observer import ekf_constants, ekf_start_components, ekf_step_components, sigmoid_terms
from ballbeam_env.params import ConfigError
from ballbeam_env.reference_grid import ReferenceGrid
from ballbeam_env.references import (
    make_reference,
    make_references,
    random_segment_draws,
    random_spec_limits,
    reference_is_random,
)
from ballbeam_env.sensors import RANDOMIZED_FIELDS, delay_line, delay_push, measure_rows, randomize_rows
from ballbeam_env.start_states import StartStateSampler, start_state_rng

__all__ = ["BallBeamVectorEnv"]

INFO_KEYS = ("time", "reference", "voltage", "estimate", "measurement", "state", "safe")

# Samples per reference evaluation window of the envs' random references. The windows are
# aligned (every env reads the same table column at each step, and all move to the next window
# together); an env reset in the middle of a window only evaluates the rest of it.
_WINDOW = 256


class BallBeamVectorEnv(VectorEnv):
    """
    ``num_envs`` independent copies of :class:`~ballbeam_env.env.BallBeamEnv`, stepped together.

    Observations, actions, rewards, episode ends and info keys are the single env's, batched:
    observation ``(N, obs_dim)`` float64, action ``(N, 1)`` volts (``(N,)`` is accepted too),
    reward ``(N,)``. Every keyword of ``gym.make("BallBeam-v0", ...)`` is accepted (an
    :class:`~ballbeam_env.config.EnvConfig` field) except ``backend``: a rig is one plant.

    Like Gymnasium's ``CartPoleVectorEnv``, each env has its own step counter, is truncated at
    ``max_episode_steps`` (if given; the registration sets none) or at the end of its horizon, and is
    reset automatically:

    - ``autoreset_mode=AutoresetMode.NEXT_STEP`` (Gymnasium's default): the step that ends an
      episode returns its last observation; the next ``step`` resets that env, ignores its
      action and returns the first observation with reward 0 and both flags False.
    - ``AutoresetMode.SAME_STEP``: the ending step already returns the first observation of the
      next episode; the last one is in ``info["final_obs"]`` and its info in
      ``info["final_info"]`` (masks ``info["_final_obs"]``, ``info["_final_info"]``). The SB3
      adapter (:mod:`ballbeam_train.sb3`) uses this mode.

    Seeding: ``reset(seed=s)`` gives env ``i`` the generator of a single env reset with seed
    ``s + i`` (a list seeds each env); the random references, plant randomisation and sensor
    noise of env ``i`` are drawn from it, so the batch reproduces N single envs.

    Start states: ``reset(options={"x0": x0})`` sets the initial state of every env reset, shape
    ``(4,)`` for all or ``(N, 4)`` one per env (rows of envs not reset are ignored); autoresets
    use the config's ``x0``. ``start_states=`` (a
    :class:`~ballbeam_env.start_states.StartStateSampler`) draws every reset's and autoreset's
    initial state instead, env ``i`` from its own stream
    (:func:`~ballbeam_env.start_states.start_state_rng` of its seed), as a single env reset with
    ``options={"x0": sampler.draw(rng)}`` would.

    ``compiled=False`` steps through the NumPy reference functions instead of the compiled kernels
    (the same numbers, to rounding; several times slower; for tests and for reading).

    Info (dict of arrays, each key with its boolean mask ``"_" + key``, as Gymnasium's vector
    envs): ``time``, ``reference``, ``voltage``, ``estimate`` ``(N, 4)``, ``measurement``
    ``(N, 2)``, ``state`` ``(N, 4)``, ``safe``; at the end of an episode ``episode_cost`` (a dict
    of arrays ``tracking``, ``energy``, ``safety``, ``total``) and, for a run that stopped early,
    ``stop_reason``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        ekf_impl: str = "fast",
        start_states: StartStateSampler | None = None,
        compiled: bool = True,
        **kwargs: Any,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ConfigError(f"num_envs must be a positive integer, got {num_envs!r}")
        if "backend" in kwargs:
            raise ConfigError("the vector env simulates its plants; a backend (a rig) needs BallBeamEnv")
        if start_states is not None and not isinstance(start_states, StartStateSampler):
            raise ConfigError(f"start_states must be a StartStateSampler or None, got {start_states!r}")
        if ekf_impl != "fast":
            raise ConfigError(
                f"ekf_impl = {ekf_impl!r}: the vector env runs the batch EKF equations ('fast'); "
                "filterpy's EKF, the reference, is available in BallBeamEnv(ekf_impl='filterpy')"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode = {render_mode!r}; allowed: None or {self.metadata['render_modes']}"
            )
        try:
            autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ConfigError(
                f"autoreset_mode = {autoreset_mode!r}; allowed: 'NextStep', 'SameStep'"
            ) from None
        if autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ConfigError(f"autoreset_mode = {autoreset_mode!r}; allowed: NEXT_STEP or SAME_STEP")
        self.config = cfg = EnvConfig.from_kwargs(**kwargs)
        self.num_envs = n = int(num_envs)
        cfg.check_reference_size(n)
        self.start_states = start_states
        self.render_mode = render_mode
        self.autoreset_mode = autoreset_mode
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.obs_spec = spec = cfg.observation
        self.dt = cfg.dt
        self.n_steps = cfg.n_steps
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer))
        ):
            raise ConfigError(f"max_episode_steps must be an integer or None, got {max_episode_steps!r}")
        self.max_episode_steps = max_episode_steps
        self.score = cfg.step_score()

        u_max = self._u_max = cfg.limits.u_max
        self.single_action_space = spaces.Box(-u_max, u_max, shape=(1,), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, n)
        low, high = spec.bounds(u_max, cfg.duration)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float64)
        self.observation_space = batch_space(self.single_observation_space, n)

        self._init_references()

        self._layout = (spec.n_state, spec.preview, spec.u_prev, spec.time)
        self.compiled = bool(compiled)
        self._nominal = cfg.plant_params
        self._plant: Any = cfg.plant_params
        self._init_kernels()
        self._delay = delay_line(cfg.hardware.input_delay_steps, n)
        self._delay_head = 0
        self._rngs: list[np.random.Generator] | None = None
        self._start_rngs: list[np.random.Generator] | None = None
        self._rows = np.arange(n)
        self._all_true = np.ones(n, dtype=bool)
        self._all_true.setflags(write=False)
        self._k: NDArray | None = None  # None: reset() not called yet
        self._renderer = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset all envs (or those of ``options["reset_mask"]``, a bool array of shape (N,));
        ``options["x0"]`` sets the initial state of the envs reset (shape (4,) or (N, 4))."""
        n = self.num_envs
        options = reset_options(options, ("x0", "reset_mask"))
        mask = options.get("reset_mask")
        x0 = (
            check_start_states(options["x0"], n, "options['x0']", self.config.limits)
            if "x0" in options
            else None
        )
        seeds = self._seeds(seed)
        if mask is None:
            rows = self._rows
        else:
            mask = np.asarray(mask)
            if mask.shape != (n,) or mask.dtype != np.bool_:
                raise ConfigError(f"options['reset_mask'] must be a bool array of shape ({n},), got {mask!r}")
            if self._k is None and not mask.all():
                raise ConfigError("the first reset must reset every env")
            rows = np.flatnonzero(mask)
        if self._rngs is None:
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
            self._start_rngs = [start_state_rng(s) for s in seeds]
            self._allocate()
        else:
            for i in rows:
                if seeds[i] is not None:
                    self._rngs[i] = seeding.np_random(seeds[i])[0]
                    self._start_rngs[i] = start_state_rng(seeds[i])
        x0 = None if x0 is None else x0[rows]
        if not self.compiled:
            self._reset_rows(rows, x0)
            self._done[rows] = False
            return self._observation(), self._info()
        obs, block = np.empty((n, self._obs_size)), np.empty((kn.INFO_ROWS, self._info_cols))
        self._safe = self._safe.copy()  # (the last step's info holds the old one)
        self._start_rows(rows, x0, obs, block, self._safe)
        vector_write(self._B, self._k, *self._kernel_args, obs, block)
        self._done[rows] = False
        self._n_done = int(self._done.sum())
        return obs, self._info_block(block, self._safe.copy())

    def _seeds(self, seed: Any) -> list[int | None]:
        """Each env's seed: ``seed + i`` (also seeding ``np_random``), a list's entries, or None."""
        n = self.num_envs
        if seed is None or isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            if seed is not None:
                self._np_random, self._np_random_seed = seeding.np_random(int(seed))
            return [None if seed is None else int(seed) + i for i in range(n)]
        if not isinstance(seed, (list, tuple, np.ndarray)):
            raise ConfigError(f"reset(seed=...) must be an integer, a list of {n} or None, got {seed!r}")
        seeds = list(seed)
        if len(seeds) != n:
            raise ConfigError(f"reset(seed=...) got {len(seeds)} seeds for {n} envs")
        return seeds

    def step(self, actions: Any):
        if self._k is None:
            raise RuntimeError("call reset() before step()")
        u = voltages(actions, self.num_envs, self._u_max)
        if self.compiled:
            return self._step_compiled(u)
        return self._step_numpy(u)

    def _step_compiled(self, u: NDArray) -> tuple:
        """One control interval of every env through :func:`~ballbeam_env.kernels.vector_step`
        (plant, EKF, reference, observation, info and score in one call), then the autoresets
        (:func:`~ballbeam_env.kernels.vector_start`)."""
        n = self.num_envs
        ua = u
        if self._delay.shape[0]:  # the voltage applied is the one commanded input_delay_steps ago
            ua, self._delay_head = delay_push(self._delay, self._delay_head, u)
        resetting = self._done
        if self._aligned:  # every env reads the next column; at the window's end, the next window
            grid = self._grid
            c = grid.column + 1
            if c >= grid.limit[0]:
                grid._fill(grid._rows, grid.j0 + c, grid.window)
                c = 0
            grid.column = c
        if self._sigmoid:
            sigmoid_terms(self._XH[:, 0], self.config.ekf, self._e_sig)
        if self._noisy:  # the plant, then each env's own noise draws
            cfg = self.config
            plant_batch(
                self._X, ua, self._table, self._nodes, self._decay, self.dt, cfg.substeps,
                self._friction, self._Y, self._quantum,
            )  # fmt: skip
            self._measure_noisy(resetting if self._n_done and self._next_step else None)
        if self._grid is None:
            self._given_references(self._k + 1, self._rows)
        obs, reward = np.empty((n, self._obs_size)), np.empty(n)
        flags, block, done = (
            np.empty((4, n), dtype=bool),
            np.empty((kn.INFO_ROWS, self._info_cols)),
            np.empty(n, dtype=bool),
        )
        n_done, n_term, n_ended = vector_step(
            self._B,
            self._k,
            self._unsafe,
            resetting,
            done,
            u,
            ua,
            *self._kernel_args,
            obs,
            reward,
            flags,
            block,
        )
        self._safe = safe = flags[0]
        info = self._info_block(block, safe)
        terminated, truncated = flags[1], flags[2]
        if n_ended:
            costs = np.empty((4, n))
            ended_costs(
                self._B, self._unsafe, flags, self.score.wt, self.score.we, self.score.weights.safety, costs
            )
            info["episode_cost"] = dict(zip(("tracking", "energy", "safety", "total"), costs, strict=True))
            info["_episode_cost"] = flags[3]
        if n_term:
            self._add_stop_reasons(info, terminated)
        if self._next_step:
            if self._n_done:
                self._start_rows(np.flatnonzero(resetting), None, obs, block, safe)
            self._n_done = n_done
        elif n_done:
            rows = np.flatnonzero(done)
            final_obs = np.empty(n, dtype=object)
            for i in rows.tolist():
                final_obs[i] = obs[i].copy()
            final_info = {
                key: (value.copy() if isinstance(value, np.ndarray) else value) for key, value in info.items()
            }
            self._start_rows(rows, None, obs, block, safe)
            for key in ("episode_cost", "stop_reason"):
                info.pop(key, None)
                info.pop("_" + key, None)
            info["final_obs"], info["_final_obs"] = final_obs, done.copy()
            info["final_info"], info["_final_info"] = final_info, done.copy()
            done[:] = False
        self._done = done
        return obs, reward, terminated, truncated, info

    def _info_block(self, block: NDArray, safe: NDArray) -> dict[str, Any]:
        """The info dict as views of a fresh info block (rows :data:`~ballbeam_env.kernels.INFO_ROWS`)."""
        n, every = self.num_envs, self._all_true
        info: dict[str, Any] = {
            "time": block[0, :n],
            "_time": every,
            "reference": block[1, :n],
            "_reference": every,
            "voltage": block[2, :n],
            "_voltage": every,
            "estimate": block[3:7, :n].T,
            "_estimate": every,
            "measurement": block[7:9, :n].T,
            "_measurement": every,
            "state": block[9:13, :n].T,
            "_state": every,
            "safe": safe,
            "_safe": every,
        }
        return info

    def _add_stop_reasons(self, info: dict[str, Any], terminated: NDArray) -> None:
        reason = np.full(self.num_envs, None, dtype=object)
        for i in np.flatnonzero(terminated).tolist():
            reason[i] = self.score.stop_reason(self._X[i, 0])
        info["stop_reason"] = reason
        info["_stop_reason"] = terminated.copy()

    def _step_numpy(self, u: NDArray) -> tuple:
        """One control interval through the NumPy reference functions (``compiled=False``)."""
        resetting = self._done.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else None

        # One control interval for every env: plant, measurement, EKF, reference, score.
        u_applied = u
        if self._delay.shape[0]:  # the voltage applied is the one commanded input_delay_steps ago
            u_applied, self._delay_head = delay_push(self._delay, self._delay_head, u)
        obs, reward, terminated, truncated_env = self._interval_numpy(u, u_applied, resetting)
        truncated = truncated_env
        if self.max_episode_steps is not None:
            truncated = truncated | (~terminated & (self._k >= self.max_episode_steps))
        any_reset = resetting is not None and bool(resetting.any())
        if any_reset:
            reward[resetting] = 0.0
            terminated[resetting] = False
            truncated[resetting] = False
            truncated_env = truncated_env & ~resetting
        done = terminated | truncated
        any_done = bool(done.any())
        info = self._info()
        if any_done:
            self._add_episode_info(info, terminated | truncated_env, terminated)

        if any_reset:
            rows = np.flatnonzero(resetting)
            self._reset_rows(rows, None)
            self._observation(rows, obs)
            self._info(rows, info)
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and any_done:
            rows = np.flatnonzero(done)
            final_obs = np.empty(self.num_envs, dtype=object)
            for i in rows:
                final_obs[i] = obs[i].copy()
            final_info = {
                key: (value.copy() if isinstance(value, np.ndarray) else value) for key, value in info.items()
            }
            self._reset_rows(rows, None)
            self._observation(rows, obs)
            self._info(rows, info)
            for key in ("episode_cost", "stop_reason"):
                info.pop(key, None)
                info.pop("_" + key, None)
            info["final_obs"], info["_final_obs"] = final_obs, done.copy()
            info["final_info"], info["_final_info"] = final_info, done.copy()
            done = np.zeros(self.num_envs, dtype=bool)
        self._done = done
        return obs, reward, terminated, truncated, info

    def _interval_numpy(self, u: NDArray, u_applied: NDArray, resetting: NDArray | None) -> tuple:
        """One interval through the NumPy reference functions on arrays of shape ``(N,)`` (the
        readable reference of the compiled kernels: ``compiled=False``)."""
        cfg = self.config
        x = dynamics.step_components(*self._x, u_applied, self.dt, self._plant, cfg.plant, cfg.substeps)
        for comp, v in zip(self._x, x, strict=True):
            comp[...] = v
        if self._noisy:
            self._measure_noisy(resetting)
        else:
            for comp, v in zip(self._y, self._measure(self._rows), strict=True):
                comp[...] = v
        xh, Ph = ekf_step_components(
            self._xh, self._Ph, u, self._y[0], self._y[1], self.dt, self._nominal, cfg.ekf
        )
        for comp, v in zip(self._xh + self._Ph, xh + Ph, strict=True):
            comp[...] = v
        self._k += 1
        k = self._k
        t = k * self.dt
        self._u[...] = u
        self._ref = self._lookup(k if self._per_env_ref else np.minimum(k, self.n_steps), None)
        self._B[:, kn.B_ZR] = self._ref[0]
        z, th = self._x[0], self._x[2]
        reward, self._safe, terminated, truncated_env, tsum, esum, unsafe = self.score.step(
            k, t, z, th, self._ref[0], u, self._e0, self._tsum, self._esum, self._unsafe
        )
        self._tsum[...] = tsum
        self._esum[...] = esum
        self._unsafe[...] = unsafe
        return self._observation(), reward, terminated, truncated_env

    def _measure_noisy(self, resetting: NDArray | None) -> None:
        """The noisy measurements into ``Y``, each env drawing from its own generator; an env
        about to be reset draws no sensor noise in its discarded step (its ``Y`` is the state)."""
        Y = self._Y
        if resetting is not None and resetting.any():
            live = np.flatnonzero(~resetting)
            Y[:, 0], Y[:, 1] = self._x[0], self._x[2]
            if live.size:  # (all of them may be resetting: the common end at a fixed horizon)
                Y[live, 0], Y[live, 1] = self._measure(live)
        else:
            Y[:, 0], Y[:, 1] = self._measure(self._rows)

    def render(self) -> tuple[NDArray, ...] | None:
        """One ``rgb_array`` frame per env."""
        if self.render_mode is None:
            return None
        if self._k is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from ballbeam_env.render import Renderer

            self._renderer = Renderer(self.config.plant_params, self.render_mode, self.metadata["render_fps"])
        states, z_ref = self._X, self._B[:, kn.B_ZR]
        return tuple(
            self._renderer.draw(states[i], float(z_ref[i]), float(self._u[i])) for i in range(self.num_envs)
        )

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def episode_cost(
        self, rows: NDArray | None = None, completed: NDArray | bool = True
    ) -> dict[str, NDArray]:
        """The score so far of the envs ``rows`` (default all): arrays ``tracking``, ``energy``,
        ``safety`` and ``total`` (inf where not ``completed``)."""
        rows = self._rows if rows is None else rows
        return self.score.episode_cost(self._tsum[rows], self._esum[rows], self._unsafe[rows], completed)

    # ------------------------------------------------------------------ internals
    def _allocate(self) -> None:
        """The per-env arrays besides the state block (which :meth:`_init_kernels` made)."""
        n = self.num_envs
        self._k = np.zeros(n, dtype=np.int64)
        self._unsafe = np.zeros(n, dtype=bool)
        self._safe = np.zeros(n, dtype=bool)
        self._done = np.zeros(n, dtype=bool)
        self._n_done = 0
        self._ref = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros((n, self.obs_spec.preview_points)))
        grid = self._grid
        given = grid is None
        dummy_grid = (np.zeros((1, 1, 1)), np.zeros((1, 1, 2)), np.zeros(1, dtype=np.int64))
        zp, dd, j0 = dummy_grid if given else (grid.zp, grid.dd, grid.j0)
        self._R = np.zeros((n if given else 1, 3 + self.obs_spec.preview_points))
        self._kernel_args = (self._C, self._L, zp, dd, j0, self._grid_rows, self._R)

    def _init_kernels(self) -> None:
        """The state block the kernels work on (one row per env: columns ``kernels.B_*``; the
        NumPy path reads its columns as the component arrays ``_x``, ``_y``, ``_xh``, ``_Ph``),
        with the plant table (randomised columns shared with ``self._plant``) and the servo's decay
        at the RK4 nodes, and the kernels' constants."""
        cfg, n = self.config, self.num_envs
        nodes, decay = dynamics._servo_nodes(cfg.dt, cfg.substeps, cfg.plant_params.tau)
        self._nodes = np.array(nodes)
        self._B = B = np.zeros((n, kn.B_DEC + len(nodes)))
        self._X, self._Y = B[:, kn.B_X : kn.B_Y], B[:, kn.B_Y : kn.B_XH]
        self._XH, self._PH = B[:, kn.B_XH : kn.B_PH], B[:, kn.B_PH : kn.B_P]
        self._x, self._y, self._xh, self._Ph = (
            tuple(self._X.T),
            tuple(self._Y.T),
            tuple(self._XH.T),
            tuple(self._PH.T),
        )
        self._table = B[:, kn.B_P : kn.B_E0]
        self._table[:] = plant_rows(cfg.plant_params, n)
        self._decay = B[:, kn.B_DEC :]
        self._decay[:] = np.array(decay)
        self._e0, self._tsum, self._esum = B[:, kn.B_E0], B[:, kn.B_TS], B[:, kn.B_ES]
        self._u, self._e_sig = B[:, kn.B_U], B[:, kn.B_SIG]
        if cfg.randomize.active:  # per-env K, tau, mu_s, mu_r in a PlantParams-like record
            fields = dataclasses.asdict(cfg.plant_params)
            cols = {f: self._table[:, PLANT_ROWS.index(f)] for f in RANDOMIZED_FIELDS}
            self._plant = types.SimpleNamespace(**{**fields, **cols})
        self._friction = cfg.plant == "friction"
        self._E = ekf_constants(cfg.plant_params, cfg.ekf)
        self._sigmoid = cfg.ekf.R_model == "sigmoid"
        self._score_row, self._obs_layout = score_row(self.score), observation_layout(self.obs_spec)
        self._obs_size = self.obs_spec.size
        # The info block's rows are padded so that they are not a multiple of 4 KiB apart.
        self._info_cols = n + 8 if n >= 64 else n
        hw = cfg.hardware
        self._quantum = 2.0 * math.pi / hw.encoder_counts if hw.encoder_counts else 0.0
        self._noisy = bool(hw.z_std or hw.z_std_servo_end or hw.theta_std)
        self._next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        self._C = np.concatenate(([cfg.dt, self._quantum, cfg.ekf.P0], self._score_row, self._E, self._nodes))
        L = np.zeros(15, dtype=np.int64)
        L[: kn.L_SUB] = self._obs_layout
        L[kn.L_SUB], L[kn.L_FRICTION] = cfg.substeps, self._friction
        L[kn.L_PLANT], L[kn.L_EKF] = not self._noisy, 1
        L[kn.L_GIVEN] = self._grid is None
        L[kn.L_KCAP] = 2**62 if self._per_env_ref else self.n_steps
        L[kn.L_MAXSTEPS] = -1 if self.max_episode_steps is None else self.max_episode_steps
        L[kn.L_NEXT] = self._next_step
        L[kn.L_POINTS] = self.obs_spec.preview_points
        L[kn.L_STRIDE] = 1 if self._grid is None else self._grid.stride
        self._L = L

    def _init_references(self) -> None:
        """The envs' references: a random one per env, drawn at each reset, or one shared by all;
        on the sample grid one row per env in aligned windows (random, or a long episode), or
        one row for the whole episode."""
        cfg = self.config
        spec = cfg.observation
        n = self.num_envs
        stride, self._per_env_ref = reference_plan(cfg)
        self._random_ref = reference_is_random(cfg.reference)
        self._horizon = cfg.duration + spec.preview_horizon
        self._times = np.concatenate(([0.0], spec.preview_offsets))
        self._refs: list = [None] * n
        self._grid: ReferenceGrid | None = None
        self._grid_rows = np.arange(n) if self._per_env_ref else np.zeros(n, dtype=np.intp)
        if stride is not None:
            rows, window = (n, min(self.n_steps + 2, _WINDOW)) if self._per_env_ref else (1, self.n_steps + 1)
            self._grid = ReferenceGrid(
                rows, cfg.dt, stride, spec.preview_points, window, aligned=self._per_env_ref
            )
        self._aligned = self._grid is not None and self._per_env_ref
        # The random references' limits, when the compiled resets build their tables from the
        # draws (on the grid; off it, reference objects are evaluated every step).
        self._limits = random_spec_limits(cfg.reference, cfg.reference_params) if self._random_ref else None
        if not self._random_ref:
            ref = make_reference(cfg.reference, np.random.default_rng(0), self._horizon, cfg.reference_params)
            self._refs = [ref] * n
            if self._grid is not None and not self._per_env_ref:
                self._grid.assign([0], [ref])

    def _start(self, rows: NDArray, x0: NDArray | None) -> NDArray:
        """The initial states ``(len(rows), 4)`` of new episodes in ``rows``: ``x0``, else drawn
        by the start-state sampler from each env's stream, else the config's ``x0``."""
        if x0 is not None:
            return x0
        if self.start_states is not None:
            draw = self.start_states.draw
            return np.array([draw(self._start_rngs[i]) for i in rows], dtype=float).reshape(len(rows), 4)
        return np.broadcast_to(np.asarray(self.config.x0, dtype=float), (len(rows), 4))

    def _start_rows(
        self, rows: NDArray, x0: NDArray | None, obs: NDArray, block: NDArray, safe: NDArray
    ) -> None:
        """The compiled :meth:`_reset_rows`: new episodes in ``rows`` (their observations and info
        columns into ``obs`` and ``block``, the score's first ``safe`` flags into ``safe``).

        The random draws stay in NumPy, from each env's generator in the single env's order (the
        reference, the plant randomisation, the first measurement's noise); everything after them
        is compiled: the random references' segment tables and windows
        (:meth:`~ballbeam_env.reference_grid.ReferenceGrid.assign_random`), and the state, EKF,
        counters and score starts (:func:`~ballbeam_env.kernels.vector_start`)."""
        cfg = self.config
        rows = np.asarray(rows, dtype=np.int64)
        x0 = np.ascontiguousarray(self._start(rows, x0), dtype=float)
        rngs = self._rngs
        if self._limits is not None and self._grid is not None:
            u, counts = random_segment_draws(
                [rngs[i] for i in rows.tolist()], self._horizon, *self._limits[2:]
            )
            self._grid.assign_random(rows, u, counts, np.array(self._limits))
        elif self._random_ref or self._per_env_ref:
            self._assign_references(rows)
        if cfg.randomize.active:
            randomize_rows(self._plant, self._nominal, cfg.randomize, rngs, rows)
            _, decay = dynamics._servo_nodes(self.dt, cfg.substeps, self._plant.tau[rows])
            self._decay[rows] = np.stack(decay, axis=1)
        if self._delay.shape[0]:
            self._delay[:, rows] = 0.0
        if self._noisy:
            y = measure_rows(x0[:, 0], x0[:, 2], cfg.hardware, [rngs[i] for i in rows.tolist()])
            self._Y[rows, 0], self._Y[rows, 1] = y
        if self._grid is None:
            self._given_references(np.zeros(len(rows), dtype=np.int64), rows)
        vector_start(
            rows, x0, self._noisy, self._B, self._k, self._unsafe, safe, *self._kernel_args, obs, block
        )

    def _assign_references(self, rows: NDArray) -> None:
        """New reference objects for ``rows`` (random ones drawn from their generators) and, on
        the grid with one row per env, their windows."""
        cfg = self.config
        if self._random_ref:
            refs = make_references(
                cfg.reference, [self._rngs[i] for i in rows], self._horizon, cfg.reference_params
            )
            for i, ref in zip(rows, refs, strict=True):
                self._refs[i] = ref
        if self._per_env_ref and self._grid is not None:
            self._grid.assign(rows, [self._refs[i] for i in rows])

    def _given_references(self, k: NDArray, rows: NDArray) -> None:
        """The references of ``rows`` at samples ``k`` into the kernels' table ``R`` (the
        preview off the sample grid: the reference objects are evaluated every step)."""
        k = k if self._per_env_ref else np.minimum(k, self.n_steps)
        zr, dzr, ddzr, ahead = reference_rows([self._refs[i] for i in rows], k * self.dt, self._times)
        R = self._R
        R[rows, 0], R[rows, 1], R[rows, 2] = zr, dzr, ddzr
        R[rows, 3:] = ahead

    def _reset_rows(self, rows: NDArray, x0: NDArray | None) -> None:
        """Start new episodes in ``rows`` from ``x0`` (shape ``(len(rows), 4)``, None: see
        :meth:`_start`), drawing from each env's generator in the single env's order: the
        reference, the plant randomisation, then the first measurement's noise."""
        cfg = self.config
        rows = np.asarray(rows, dtype=np.intp)
        x0 = self._start(rows, x0)
        self._assign_references(rows)
        if cfg.randomize.active:
            randomize_rows(self._plant, self._nominal, cfg.randomize, self._rngs, rows)
            _, decay = dynamics._servo_nodes(self.dt, cfg.substeps, self._plant.tau[rows])
            self._decay[rows] = np.stack(decay, axis=1)
        for j, comp in enumerate(self._x):
            comp[rows] = x0[:, j]
        self._delay[:, rows] = 0.0
        y = self._measure(rows)
        for comp, v in zip(self._y, y, strict=True):
            comp[rows] = v
        xs, Ps = ekf_start_components(y[0], y[1], cfg.ekf.P0)
        for comp, v in zip(self._xh + self._Ph, xs + Ps, strict=True):
            comp[rows] = v
        self._k[rows] = 0
        self._u[rows] = 0.0
        self._tsum[rows] = 0.0
        self._esum[rows] = 0.0
        self._unsafe[rows] = False
        if self._per_env_ref and self._grid is not None:
            # Aligned windows: the new episodes start at the column every env reads now, so a
            # lookup of every env gives the references of all of them (views of the tables).
            self._ref = self._lookup(self._k, None)
            ref = tuple(comp[rows] for comp in self._ref)
        else:
            ref = self._lookup(self._k[rows], rows)
            self._ref = tuple(np.array(comp) for comp in self._ref)  # (they may be views of the tables)
            for comp, v in zip(self._ref, ref, strict=True):
                comp[rows] = v
        self._B[rows, kn.B_ZR] = ref[0]
        z, th = self._x[0][rows], self._x[2][rows]
        self._e0[rows], self._safe[rows] = self.score.start(z, th, ref[0])

    def _lookup(self, k: NDArray, rows: NDArray | None) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """The reference now and the preview at samples ``k`` of ``rows`` (None: every env)."""
        if self._grid is not None:
            if rows is None and self._per_env_ref:
                return self._grid.lookup(k)  # one row per env, all in step: views of the tables
            return self._grid.lookup(k, self._grid_rows[self._rows if rows is None else rows])
        rows = self._rows if rows is None else rows
        return reference_rows([self._refs[i] for i in rows], k * self.dt, self._times)

    def _measure(self, rows: NDArray) -> tuple[NDArray, NDArray]:
        """The measurements ``(z, theta)`` of ``rows``, with each env's own noise draws."""
        rngs = [self._rngs[i] for i in rows] if self._noisy else [None] * len(rows)
        return measure_rows(self._x[0][rows], self._x[2][rows], self.config.hardware, rngs)

    def _observation(self, rows: NDArray | None = None, out: NDArray | None = None) -> NDArray:
        """The observations from the current state (of ``rows`` into ``out``, or all, new)."""
        kind = self.obs_spec.kind
        first = self._xh if kind == "estimate" else self._y if kind == "measurement" else self._x
        zr, dzr, ddzr, preview = self._ref
        if rows is None:
            out = np.empty((self.num_envs, self.obs_spec.size))
            ref = (zr, dzr, ddzr, preview.T)
            fill_observation(out.T, self._layout, first, ref, self._u, self._k * self.dt)
            return out
        block = np.empty((len(rows), self.obs_spec.size))
        ref = (zr[rows], dzr[rows], ddzr[rows], preview[rows].T)
        first = [c[rows] for c in first]
        fill_observation(block.T, self._layout, first, ref, self._u[rows], self._k[rows] * self.dt)
        out[rows] = block
        return out

    def _info(self, rows: NDArray | None = None, into: dict[str, Any] | None = None) -> dict[str, Any]:
        """The per-step info (of ``rows`` written into ``into``, or all, new)."""
        if into is None:
            # The (N, 4) and (N, 2) arrays are transposed views of fresh (4, N) and (2, N) blocks
            # (one contiguous copy per component instead of a strided one).
            every = self._all_true
            info: dict[str, Any] = {
                "time": self._k * self.dt,
                "reference": self._ref[0].copy(),
                "voltage": self._u.copy(),
                "estimate": self._XH.copy(),
                "measurement": self._Y.copy(),
                "state": self._X.copy(),
                "safe": self._safe.copy(),
            }
            for key in INFO_KEYS:
                info["_" + key] = every  # every env has these keys (one read-only mask)
            return info
        sel = rows
        into["time"][sel] = self._k[sel] * self.dt
        into["reference"][sel] = self._ref[0][sel]
        into["voltage"][sel] = self._u[sel]
        for key, comps in (("estimate", self._xh), ("measurement", self._y), ("state", self._x)):
            block = into[key]
            for j, c in enumerate(comps):
                block[sel, j] = c[sel]
        into["safe"][sel] = self._safe[sel]
        return into

    def _add_episode_info(self, info: dict[str, Any], ended: NDArray, terminated: NDArray) -> None:
        """``episode_cost`` where an episode reached its end, ``stop_reason`` where it stopped early."""
        if ended.any():
            cost = self.episode_cost(completed=~terminated)
            info["episode_cost"] = {key: np.where(ended, v, 0.0) for key, v in cost.items()}
            info["_episode_cost"] = ended.copy()
        if terminated.any():
            self._add_stop_reasons(info, terminated)
