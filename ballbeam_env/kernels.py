"""The compiled simulation core: one control interval of a batch of envs, in numba kernels.

:func:`plant_batch` advances the true states of ``N`` plants over one interval (the model's own
integrator :func:`ballbeam_env.dynamics.step_scalar`, with the friction branches, the servo
deadzone, the beam offset and per-env randomised parameters) and takes their exact or
encoder-quantised measurement; :func:`observe_batch` runs what follows the measurement: the EKF
step (:func:`ballbeam_env.observer.ekf_step_row`), the observation of
:func:`ballbeam_env.core.fill_observation` and the sample's score of
:meth:`ballbeam_env.scoring.StepScore.step`. The single env runs them on a batch of one (the
plant inside ``SimBackend``, so a rig backend replaces only the plant).

The vector env runs one fused kernel per step, :func:`vector_step` (plant, EKF, reference lookup,
observation, info and score of every env, on a state block with one row per env), and compiled
resets, :func:`vector_start` (after the random draws, which stay in NumPy).

One model: the kernels call the model's own functions (``dynamics.step_scalar``,
``observer.ekf_step_row``, ``observer.ekf_start_components``, ...), which numba compiles from the
same source the NumPy reference runs (``_jit.jitable``), and ``scoring.score_sample``, the
score's tests; what the kernels write themselves is the batch loops and the layout of the
observation. ``tests/test_kernels.py`` checks every kernel against the NumPy reference to 1e-12
on random states and every plant option (on the machine of ``docs/benchmark.md`` they agree bit
for bit).

Left to NumPy, outside the kernels: ``exp`` (NumPy's SIMD ``exp`` and the C library's differ in
the last bit), so the servo's decay at the RK4 nodes and the EKF's eq. (16) sigmoid are evaluated
by the reference's own NumPy expressions and passed in; and the random draws (sensor noise, the
references and the plant randomisation come from each env's NumPy generator).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import _jit, dynamics, observer, scoring
from ballbeam_env._jit import njit, refresh_caches
from ballbeam_env.params import PlantParams

__all__ = [
    "PLANT_ROWS",
    "plant_rows",
    "score_row",
    "observation_layout",
    "plant_batch",
    "observe_batch",
    "vector_step",
    "vector_start",
    "vector_write",
    "ended_costs",
    "saturate",
]

PLANT_ROWS = ("g", "r_g", "L", "K", "tau", "mu_s", "mu_r", "u_deadzone", "theta_offset")
"""The columns of a plant-parameter table ``(N, len(PLANT_ROWS))``: one row per env."""

# The vector env's state block ``B`` (N, B_DEC + nodes): one row per env, so that an env's state,
# estimate, covariance, plant parameters and score sums share a few cache lines (component-major
# arrays put them 8 N bytes apart, a multiple of 4 KiB for N = 512, 1024, ...: the loads then
# alias the stores of the other components).
B_X, B_Y, B_XH, B_PH, B_P = 0, 4, 6, 10, 20  # state (4), measurement (2), estimate (4), P (10), plant
B_E0, B_TS, B_ES, B_U, B_SIG, B_ZR, B_DEC = 29, 30, 31, 32, 33, 34, 35
"""Columns of ``B``: sample 0's squared error, the tracking and energy sums, the last voltage,
eq. (16)'s ``exp`` term, the reference now, then the servo's decay at the RK4 nodes."""

# Constants of the vector kernels: ``C`` (floats) and ``L`` (integers).
C_DT, C_Q, C_P0, C_S, C_E, C_NODES = 0, 1, 2, 3, 13, 28
L_KIND, L_NS, L_P0, L_IU, L_IT, L_SUB, L_FRICTION, L_PLANT, L_EKF = 0, 1, 2, 3, 4, 5, 6, 7, 8
L_GIVEN, L_KCAP, L_MAXSTEPS, L_NEXT, L_POINTS, L_STRIDE = 9, 10, 11, 12, 13, 14
INFO_ROWS = 13
"""Rows of the vector env's info block: time, reference, voltage, estimate (4), measurement (2),
state (4)."""


def plant_rows(p: PlantParams, n: int) -> NDArray:
    """The plant-parameter table of ``n`` envs sharing ``p`` (columns :data:`PLANT_ROWS`)."""
    return np.array([[float(getattr(p, f)) for f in PLANT_ROWS]] * n).reshape(n, len(PLANT_ROWS))


def score_row(score) -> NDArray:
    """A :class:`~ballbeam_env.scoring.StepScore`'s constants as one array (its ``row``)."""
    return score.row


def observation_layout(spec) -> NDArray:
    """An :class:`~ballbeam_env.config.ObservationSpec` as integers: ``(kind, n_state, preview
    start, u_prev index, time index)``, kind 0 estimate, 1 measurement, 2 state."""
    kind = {"estimate": 0, "measurement": 1, "state": 2}[spec.kind]
    return np.array([kind, spec.n_state, spec.preview.start, spec.u_prev, spec.time], dtype=np.int64)


# ---------------------------------------------------------------------------------------- input
@njit
def saturate(a, u_max, out):
    """``out = min(max(a, -u_max), u_max)`` (as float64) where ``a`` is finite; returns how many
    entries of ``a`` are not finite (the caller raises, naming them)."""
    bad = 0
    for i in range(a.shape[0]):
        v = float(a[i])
        if not math.isfinite(v):
            bad += 1
        v = v if v >= -u_max else -u_max
        out[i] = v if v <= u_max else u_max
    return bad


# ---------------------------------------------------------------------------------------- plant
@njit(inline="always")
def _record(P, i):
    """Env ``i``'s row of a plant table as the model's :class:`~ballbeam_env.dynamics.PlantRecord`."""
    return dynamics.PlantRecord(
        P[i, 0], P[i, 1], P[i, 2], P[i, 3], P[i, 4], 0.0, P[i, 5], P[i, 6], P[i, 7], P[i, 8]
    )


@njit(inline="always")
def _quantise(th, quantum):
    """The encoder's reading of ``th`` (:func:`ballbeam_env.sensors.measure`); exact if ``quantum`` is 0."""
    return np.round(th / quantum) * quantum if quantum > 0.0 else th


@njit
def plant_batch(X, u, P, nodes, dec, dt, substeps, friction, Y, quantum):
    """Advance the states ``X`` (shape ``(N, 4)``, in place) over ``dt`` with the inputs ``u``
    held, and write the measurements into ``Y`` (``(N, 2)``; the servo angle rounded to
    multiples of ``quantum`` when it is > 0). ``P``: the plant table (columns :data:`PLANT_ROWS`);
    ``nodes``: the RK4 node times; ``dec``: ``exp(-node / tau)`` per env and node. Each env is
    the model's own :func:`ballbeam_env.dynamics.step_scalar`."""
    for i in range(X.shape[0]):
        z, dz, th, dth = dynamics.step_scalar(
            X[i, 0], X[i, 1], X[i, 2], X[i, 3], u[i], dt, _record(P, i), friction, substeps, nodes, dec[i]
        )
        X[i, 0] = z
        X[i, 1] = dz
        X[i, 2] = th
        X[i, 3] = dth
        Y[i, 0] = z
        Y[i, 1] = _quantise(th, quantum)


# ---------------------------------------------------------------------------------------- step
@njit
def observe_batch(
    XH,
    PH,
    X,
    Y,
    u,
    K,
    dt,
    E,
    e_sig,
    do_ekf,
    zr,
    dzr,
    ddzr,
    preview,
    layout,
    obs,
    zs,
    ths,
    S,
    E0,
    T,
    U,
    rew,
    flags,
):
    """After the measurement ``Y``: the EKF step (when ``do_ekf``), the observation into ``obs``
    (``(N, size)``) and the score of the sample ``K`` (already advanced), for every env (the
    single env's kernel, a batch of one; the vector env runs :func:`vector_step`).

    Arrays have one row per env: ``XH`` ``(N, 4)``, ``PH`` ``(N, 10)``, ``X`` ``(N, 4)``, ``Y``
    ``(N, 2)``. ``zr``, ``dzr``, ``ddzr`` are the reference and its derivatives now, ``preview``
    ``(N, points)`` the preview; ``zs``, ``ths`` are the scored ball position and servo angle.
    ``E0``, ``T`` and ``U`` are the score's sample-0 error, its sums ``(N, 2)`` and the unsafe
    flags (in place); ``rew`` gets the rewards and ``flags`` ``(3, N)`` safe, terminated and
    truncated.
    """
    kind, s, p0, i_u, i_t = layout[0], layout[1], layout[2], layout[3], layout[4]
    m = preview.shape[1]
    for i in range(XH.shape[0]):
        if do_ekf:
            observer.ekf_step_row(XH[i], PH[i], u[i], Y[i, 0], Y[i, 1], E, e_sig[i], dt)
        k = K[i]
        t = k * dt
        row = obs[i]
        for j in range(s):
            row[j] = XH[i, j] if kind == 0 else (Y[i, j] if kind == 1 else X[i, j])
        row[s] = zr[i]
        row[s + 1] = dzr[i]
        row[s + 2] = ddzr[i]
        for j in range(m):
            row[p0 + j] = preview[i, j]
        row[i_u] = u[i]
        row[i_t] = t
        r, safe, term, trunc, tsum, esum, unsafe = scoring.score_sample(
            k, t, zs[i], ths[i], zr[i], u[i], E0[i], T[i, 0], T[i, 1], U[i], S
        )
        rew[i] = r
        flags[0, i] = safe
        flags[1, i] = term
        flags[2, i] = trunc
        T[i, 0] = tsum
        T[i, 1] = esum
        U[i] = unsafe


# ---------------------------------------------------------------------------------- vector env
@njit(inline="always")
def _constants(C, L):
    """The vector kernels' constants as locals (read once per call, not per env)."""
    kind = L[L_KIND]
    first = B_XH if kind == 0 else (B_Y if kind == 1 else B_X)
    layout = (first, L[L_NS], L[L_P0], L[L_IU], L[L_IT], L[L_POINTS], L[L_GIVEN] != 0)
    grid = (L[L_KCAP], L[L_STRIDE])
    return C[C_DT], layout, grid


@njit(inline="always")
def _write_row(row, INFO, i, b, t, u, zr, dzr, ddzr, ahead, m, layout):
    """Env ``i``'s observation (:func:`ballbeam_env.core.fill_observation`) into ``row`` and its
    info column of ``INFO``; ``b`` is its row of the state block, the preview is
    ``ahead[m + 1 : m + 1 + points]``."""
    first, s, p0, i_u, i_t, points, given = layout
    for j in range(s):
        row[j] = b[first + j]
    row[s] = zr
    row[s + 1] = dzr
    row[s + 2] = ddzr
    for j in range(points):
        row[p0 + j] = ahead[m + 1 + j]
    row[i_u] = u
    row[i_t] = t
    INFO[0, i] = t
    INFO[1, i] = zr
    INFO[2, i] = u
    for j in range(4):
        INFO[3 + j, i] = b[B_XH + j]
        INFO[9 + j, i] = b[B_X + j]
    INFO[7, i] = b[B_Y]
    INFO[8, i] = b[B_Y + 1]


@njit
def vector_step(B, K, U, resetting, done, u, ua, C, L, zp, dd, j0, grows, R, obs, rew, flags, INFO):
    """One control interval of every env of the vector env, in one call: the plant
    (:func:`ballbeam_env.dynamics.step_scalar` with the input ``ua``, unless ``L_PLANT`` is 0
    because the measurements are already in ``B``), the EKF (:func:`ballbeam_env.observer.ekf_step_row`),
    the reference, the observation into ``obs``, the info block ``INFO`` and the score
    (:meth:`ballbeam_env.scoring.StepScore.step`, truncation at ``L_MAXSTEPS`` if >= 0).

    ``B``: the state block (columns ``B_*``); ``K``, ``U``: the step counters and unsafe flags;
    ``resetting``: the envs that ended at the last step (with ``L_NEXT``, Gymnasium's next-step
    autoreset: they are not stepped, get reward 0 and no flags, and are reset by the caller);
    ``done`` gets terminated or truncated; ``rew`` the rewards; ``flags`` ``(4, N)`` safe,
    terminated, truncated and ended (terminated, or truncated at the horizon). Returns the
    numbers of envs done, terminated and ended.

    The reference of env ``i`` at sample ``k`` is read from row ``g = grows[i]`` of the grid
    (:class:`~ballbeam_env.reference_grid.ReferenceGrid`) at column ``c = min(k, kcap) - j0[g]``:
    ``z_ref`` and the preview in the phase plane ``zp[g, c % stride]`` from its column
    ``c // stride`` on, ``dz_ref`` and ``ddz_ref`` at ``dd[g, c]``; off the sample grid, from
    ``R[i]`` (``z, dz, ddz``, then the preview). Envs in step share ``c`` (one division).
    """
    dt, layout, (kcap, stride) = _constants(C, L)
    given = layout[6]
    quantum = C[C_Q]
    S, E, nodes = C[C_S:C_E], C[C_E:C_NODES], C[C_NODES:]
    substeps, friction = L[L_SUB], L[L_FRICTION] != 0
    do_plant, do_ekf, next_step, max_steps = L[L_PLANT] != 0, L[L_EKF] != 0, L[L_NEXT] != 0, L[L_MAXSTEPS]
    n_done, n_term, n_ended = 0, 0, 0
    last_c, a, m = -1, 0, 0
    for i in range(B.shape[0]):
        if next_step and resetting[i]:
            rew[i] = 0.0
            flags[0, i] = flags[1, i] = flags[2, i] = flags[3, i] = False
            done[i] = False
            continue
        b = B[i]
        if do_plant:
            p = dynamics.PlantRecord(
                b[B_P], b[B_P + 1], b[B_P + 2], b[B_P + 3], b[B_P + 4], 0.0,
                b[B_P + 5], b[B_P + 6], b[B_P + 7], b[B_P + 8],
            )  # fmt: skip
            z, dz, th, dth = dynamics.step_scalar(
                b[B_X], b[B_X + 1], b[B_X + 2], b[B_X + 3], ua[i], dt, p, friction, substeps, nodes, b[B_DEC:]
            )
            b[B_X] = z
            b[B_X + 1] = dz
            b[B_X + 2] = th
            b[B_X + 3] = dth
            b[B_Y] = z
            b[B_Y + 1] = _quantise(th, quantum)
        ui = u[i]
        if do_ekf:
            observer.ekf_step_row(b[B_XH:B_PH], b[B_PH:B_P], ui, b[B_Y], b[B_Y + 1], E, b[B_SIG], dt)
        k = K[i] + 1
        K[i] = k
        if given:
            zr, dzr, ddzr, ahead, m = R[i, 0], R[i, 1], R[i, 2], R[i, 2:], 0
        else:
            g = grows[i]
            c = min(k, kcap) - j0[g]
            if c != last_c:
                a, m, last_c = c % stride, c // stride, c
            ahead = zp[g, a]
            zr, dzr, ddzr = ahead[m], dd[g, c, 0], dd[g, c, 1]
        t = k * dt
        b[B_U] = ui
        b[B_ZR] = zr
        _write_row(obs[i], INFO, i, b, t, ui, zr, dzr, ddzr, ahead, m, layout)
        r, safe, term, trunc_env, tsum, esum, unsafe = scoring.score_sample(
            k, t, b[B_X], b[B_X + 2], zr, ui, b[B_E0], b[B_TS], b[B_ES], U[i], S
        )
        trunc = trunc_env or (max_steps >= 0 and not term and k >= max_steps)
        b[B_TS] = tsum
        b[B_ES] = esum
        U[i] = unsafe
        rew[i] = r
        flags[0, i] = safe
        flags[1, i] = term
        flags[2, i] = trunc
        flags[3, i] = term or trunc_env
        done[i] = term or trunc
        n_done += term or trunc
        n_term += term
        n_ended += term or trunc_env
    return n_done, n_term, n_ended


@njit
def vector_start(rows, X0, measured, B, K, U, safe, C, L, zp, dd, j0, grows, R, obs, INFO):
    """Start new episodes in ``rows`` from the states ``X0`` (one row each): the measurement
    (exact or quantised, unless ``measured``: the noisy one is already in ``B``), the EKF's
    start (:func:`ballbeam_env.observer.ekf_start_components`), the counters and sums, the
    score's sample 0 (:meth:`ballbeam_env.scoring.StepScore.start`, into ``B_E0`` and ``safe``)
    and their observation and info columns. The references are in the tables already."""
    dt, layout, (kcap, stride) = _constants(C, L)
    P0, S, quantum = C[C_P0], C[C_S:C_E], C[C_Q]
    for n in range(rows.shape[0]):
        i = rows[n]
        b = B[i]
        for j in range(4):
            b[B_X + j] = X0[n, j]
        if not measured:
            b[B_Y] = X0[n, 0]
            b[B_Y + 1] = _quantise(X0[n, 2], quantum)
        xs, Ps = observer.ekf_start_components(b[B_Y], b[B_Y + 1], P0)
        for j in range(4):
            b[B_XH + j] = xs[j]
        for j in range(10):
            b[B_PH + j] = Ps[j]
        K[i] = 0
        U[i] = False
        b[B_U] = b[B_TS] = b[B_ES] = 0.0
        if layout[6]:
            zr, dzr, ddzr, ahead, m = R[i, 0], R[i, 1], R[i, 2], R[i, 2:], 0
        else:
            g = grows[i]
            c = min(0, kcap) - j0[g]
            m = c // stride
            ahead = zp[g, c % stride]
            zr, dzr, ddzr = ahead[m], dd[g, c, 0], dd[g, c, 1]
        b[B_ZR] = zr
        z, th = b[B_X], b[B_X + 2]
        e = z - zr
        b[B_E0] = e * e
        safe[i] = (abs(z) < S[4]) & (abs(th) < S[5])
        _write_row(obs[i], INFO, i, b, 0.0, 0.0, zr, dzr, ddzr, ahead, m, layout)


@njit
def vector_write(B, K, C, L, zp, dd, j0, grows, R, obs, INFO):
    """The observation and info columns of every env from its current state (``reset()``)."""
    dt, layout, (kcap, stride) = _constants(C, L)
    for i in range(B.shape[0]):
        k = K[i]
        if layout[6]:
            zr, dzr, ddzr, ahead, m = R[i, 0], R[i, 1], R[i, 2], R[i, 2:], 0
        else:
            g = grows[i]
            c = min(k, kcap) - j0[g]
            m = c // stride
            ahead = zp[g, c % stride]
            zr, dzr, ddzr = ahead[m], dd[g, c, 0], dd[g, c, 1]
        _write_row(obs[i], INFO, i, B[i], k * dt, B[i, B_U], zr, dzr, ddzr, ahead, m, layout)


@njit
def ended_costs(B, U, flags, wt, we, ws, out):
    """``episode_cost`` (:meth:`ballbeam_env.scoring.StepScore.episode_cost`) of the envs whose
    episode ended (``flags[3]``; the total inf where terminated, ``flags[1]``) into ``out``
    ``(4, N)``: tracking, energy, safety, total; 0 for the others."""
    for i in range(B.shape[0]):
        if flags[3, i]:
            tracking = wt * B[i, B_TS]
            energy = we * B[i, B_ES]
            safety = ws * U[i]
            total = tracking + energy + safety
            out[0, i], out[1, i], out[2, i] = tracking, energy, safety
            out[3, i] = math.inf if flags[1, i] else total
        else:
            out[0, i] = out[1, i] = out[2, i] = out[3, i] = 0.0


# numba's cache notices a change of this file only; the model's files are compiled in too.
refresh_caches(
    (saturate, _record, _quantise, plant_batch, observe_batch, _constants, _write_row,
     vector_step, vector_start, vector_write, ended_costs),
    (__file__, dynamics.__file__, observer.__file__, scoring.__file__, _jit.__file__),
)  # fmt: skip
