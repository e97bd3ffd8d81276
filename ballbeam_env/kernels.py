"""The compiled simulation core: one control interval of a batch of envs, in two numba kernels.

:func:`plant_batch` advances the true states of ``N`` plants over one interval (the integrator of
:func:`ballbeam_env.dynamics.step_components`, with the friction branches, the servo deadzone, the
beam offset and per-env randomised parameters) and takes their exact or encoder-quantised
measurement; :func:`observe_batch` runs what follows the measurement: the EKF step of
:func:`ballbeam_env.observer.ekf_step_components`, the observation of
:func:`ballbeam_env.core.fill_observation` and the sample's score of
:meth:`ballbeam_env.scoring.StepScore.step`. The simulator backend and the vector env call
:func:`plant_batch` (one env is a batch of one), the single env and the vector env
:func:`observe_batch`; a rig backend replaces only the plant.

One model: the kernels call the model's own formula functions (``dynamics.accel_terms``,
``dynamics._servo_at``, ``observer.ekf_predict_terms``, ``observer.ekf_update_components``, ...),
which numba compiles from the same source the NumPy reference runs (``register_jitable``). What
the kernels write themselves is the per-env control flow of those references (the RK4 stages,
the friction branches, the score's tests), on floats; ``tests/test_kernels.py`` checks every
kernel against the NumPy reference to 1e-12 on random states and every plant option.

Left to NumPy, outside the kernels: ``exp`` (NumPy's SIMD ``exp`` and the C library's differ in
the last bit), so the servo's decay at the RK4 nodes and the EKF's eq. (16) sigmoid are evaluated
by the reference's own NumPy expressions and passed in; the random draws (sensor noise, the
references and the plant randomisation come from each env's NumPy generator); and the reference
tables (:class:`~ballbeam_env.reference_grid.ReferenceGrid`), which the kernels read.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import _jit, dynamics, observer
from ballbeam_env._jit import njit, refresh_caches
from ballbeam_env.params import PlantParams

__all__ = [
    "PLANT_ROWS",
    "plant_rows",
    "score_row",
    "observation_layout",
    "plant_batch",
    "observe_batch",
    "saturate",
]

PLANT_ROWS = ("g", "r_g", "L", "K", "tau", "mu_s", "mu_r", "u_deadzone", "theta_offset")
"""The rows of a plant-parameter table ``(len(PLANT_ROWS), N)``: one column per env."""

_V_STICK = 1e-6  # dynamics.friction_direction's default: a ball slower than this is stationary


def plant_rows(p: PlantParams, n: int) -> NDArray:
    """The plant-parameter table of ``n`` envs sharing ``p`` (rows :data:`PLANT_ROWS`)."""
    return np.array([[float(getattr(p, f))] * n for f in PLANT_ROWS]).reshape(len(PLANT_ROWS), n)


def score_row(score) -> NDArray:
    """A :class:`~ballbeam_env.scoring.StepScore`'s constants as one array."""
    w, lim = score.weights, score.limits
    return np.array(
        [
            score.n_steps,
            score.wt,
            score.we,
            w.safety,
            w.z_unsafe,
            w.theta_unsafe,
            w.safety_after,
            lim.z_stop,
            lim.theta_stop,
            score.penalty,
        ],
        dtype=float,
    )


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
@njit
def _sign(v):
    return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)


@njit
def _friction(a, n, direction, mu_s, mu_r):
    """dynamics.friction_acceleration on floats."""
    if direction == 0:
        excess = abs(a) - mu_s * n
        return _sign(a) * (0.0 if 0.0 >= excess else excess)
    return a - direction * mu_r * n


@njit
def _node(th, w, d, dtau, s, e, offset, p):
    """The exact servo at an RK4 node and eq. (1)'s G, C there (with cos^2 for friction)."""
    th_j, dth_j = dynamics._servo_at(th, w, d, dtau, s, e)
    sn = math.sin(th_j + offset)
    c2 = 1.0 - sn * sn
    G, C = dynamics.accel_terms(sn, c2, dth_j, p)
    return G, C, c2, th_j, dth_j


@njit
def _plant_one(z, dz, th, dth, u, p, width, offset, mu_s, mu_r, nodes, dec, i, h, substeps, friction):
    """dynamics.step_components for one env (floats); ``dec[:, i]`` its servo decay at the nodes."""
    if width > 0.0:
        excess = abs(u) - width
        u = _sign(u) * (excess if excess >= 0.0 else 0.0)
    hh = 0.5 * h
    h6 = h / 6.0
    w = p.K * u
    d = dth - w
    dtau = d * p.tau
    half_L = 0.5 * p.L
    fs = dynamics._FIVE_SEVENTHS * p.g * (p.r_g / p.L)
    G0, C0, c20, th_e, dth_e = _node(th, w, d, dtau, nodes[0], dec[0, i], offset, p)
    for k in range(substeps):
        j = 2 * k
        G1, C1, c21, th_e, dth_e = _node(th, w, d, dtau, nodes[j + 1], dec[j + 1, i], offset, p)
        G2, C2, c22, th_e, dth_e = _node(th, w, d, dtau, nodes[j + 2], dec[j + 2, i], offset, p)
        direction = 0.0
        if friction:
            direction = 0.0 if abs(dz) <= _V_STICK else _sign(dz)
            N0, N1, N2 = fs * math.sqrt(c20), fs * math.sqrt(c21), fs * math.sqrt(c22)
        k1v = G0 - (half_L - z) * C0
        if friction:
            k1v = _friction(k1v, N0, direction, mu_s, mu_r)
        k2z = dz + hh * k1v
        k2v = G1 - (half_L - (z + hh * dz)) * C1
        if friction:
            k2v = _friction(k2v, N1, direction, mu_s, mu_r)
        k3z = dz + hh * k2v
        k3v = G1 - (half_L - (z + hh * k2z)) * C1
        if friction:
            k3v = _friction(k3v, N1, direction, mu_s, mu_r)
        k4z = dz + h * k3v
        k4v = G2 - (half_L - (z + h * k3z)) * C2
        if friction:
            k4v = _friction(k4v, N2, direction, mu_s, mu_r)
        z = z + h6 * (dz + 2.0 * k2z + 2.0 * k3z + k4z)
        dz_new = dz + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        if friction and direction != 0 and _sign(dz_new) != direction:
            dz_new = 0.0
        dz = dz_new
        G0, C0, c20 = G2, C2, c22
    return z, dz, th_e, dth_e


@njit
def plant_batch(X, u, P, nodes, dec, dt, substeps, friction, Y, quantum):
    """Advance the states ``X`` (shape ``(4, N)``, in place) over ``dt`` with the inputs ``u``
    held, and write the measurements into ``Y`` (``(2, N)``; the servo angle rounded to
    multiples of ``quantum`` when it is > 0). ``P``: the plant table (rows :data:`PLANT_ROWS`);
    ``nodes``: the RK4 node times; ``dec``: ``exp(-node / tau)`` per node and env."""
    h = dt / substeps
    for i in range(X.shape[1]):
        p = dynamics.PlantRecord(P[0, i], P[1, i], P[2, i], P[3, i], P[4, i], 0.0)
        z, dz, th, dth = _plant_one(
            X[0, i],
            X[1, i],
            X[2, i],
            X[3, i],
            u[i],
            p,
            P[7, i],
            P[8, i],
            P[5, i],
            P[6, i],
            nodes,
            dec,
            i,
            h,
            substeps,
            friction,
        )
        X[0, i] = z
        X[1, i] = dz
        X[2, i] = th
        X[3, i] = dth
        Y[0, i] = z
        Y[1, i] = np.round(th / quantum) * quantum if quantum > 0.0 else th


# ---------------------------------------------------------------------------------------- score
@njit
def _score_one(k, t, z, th, z_ref, u, e0, tsum, esum, unsafe, S):
    """StepScore.step on floats: ``(reward, safe, terminated, truncated, tsum, esum, unsafe)``."""
    n_steps = S[0]
    e = z - z_ref
    e2 = e * e + e0 * (k == 1)
    u2 = u * u
    u2 = u2 + u2 * (k == n_steps)
    cost = S[1] * e2 + S[2] * u2
    az, ath = abs(z), abs(th)
    safe = (az < S[4]) & (ath < S[5])
    charge = (not safe) & (t > S[6]) & (not unsafe)
    cost = cost + S[3] * charge
    terminated = not ((az <= S[7]) & (ath <= S[8]))
    truncated = (not terminated) & (k >= n_steps)
    reward = -cost - S[9] * terminated
    return reward, safe, terminated, truncated, tsum + e2, esum + u2, unsafe | charge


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
    (``(N, size)``) and the score of the sample ``K`` (already advanced), for every env.

    ``zr``, ``dzr``, ``ddzr`` are the reference and its derivatives now, ``preview``
    ``(N, points)`` the preview; ``zs``, ``ths`` are the scored ball position and servo angle. ``E0``, ``T`` and
    ``U`` are the score's sample-0 error, its sums ``(2, N)`` and the unsafe flags (in place);
    ``rew`` gets the rewards and ``flags`` ``(3, N)`` safe, terminated and truncated.
    """
    kind, s, p0, i_u, i_t = layout[0], layout[1], layout[2], layout[3], layout[4]
    m = preview.shape[1]
    for i in range(XH.shape[1]):
        if do_ekf:
            observer.ekf_step_column(XH, PH, i, u[i], Y[0, i], Y[1, i], E, e_sig[i], dt)
        k = K[i]
        t = k * dt
        row = obs[i]
        for j in range(s):
            row[j] = XH[j, i] if kind == 0 else (Y[j, i] if kind == 1 else X[j, i])
        row[s] = zr[i]
        row[s + 1] = dzr[i]
        row[s + 2] = ddzr[i]
        for j in range(m):
            row[p0 + j] = preview[i, j]
        row[i_u] = u[i]
        row[i_t] = t
        r, safe, term, trunc, tsum, esum, unsafe = _score_one(
            k, t, zs[i], ths[i], zr[i], u[i], E0[i], T[0, i], T[1, i], U[i], S
        )
        rew[i] = r
        flags[0, i] = safe
        flags[1, i] = term
        flags[2, i] = trunc
        T[0, i] = tsum
        T[1, i] = esum
        U[i] = unsafe


# numba's cache notices a change of this file only; the model's files are compiled in too.
refresh_caches(
    (saturate, _sign, _friction, _node, _plant_one, plant_batch, _score_one, observe_batch),
    (__file__, dynamics.__file__, observer.__file__, _jit.__file__),
)
