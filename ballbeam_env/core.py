"""The one simulation path: the pieces of an env's control interval, written once.

``BallBeamEnv`` (through its simulator backend) and ``BallBeamVectorEnv`` are built from these
functions and from the model's compiled kernels (:mod:`ballbeam_env.kernels`, compiled from
:func:`~ballbeam_env.dynamics.step_scalar`, the EKF's :func:`~ballbeam_env.observer.ekf_step_row`
and :func:`~ballbeam_env.scoring.score_sample`): one env runs
:func:`~ballbeam_env.kernels.plant_batch` and :func:`~ballbeam_env.kernels.observe_batch` on a batch
of one, the vector env the same functions fused into :func:`~ballbeam_env.kernels.vector_step` on
``N``, so the two give the same numbers.

One control interval::

    u      = voltages(action)                      validated, saturated
    u_d, h = sensors.delay_push(delay, h, u)       the input delay (if any)
    x, y   = kernels.plant_batch(x, u_d, ...)      eq. (1) over dt, the input held; exact or
                                                   quantised measurement (noise: sensors.measure_rows)
    ref    = the reference now and ahead           (reference_grid, or reference_rows)
    x_hat, obs, reward = kernels.observe_batch(...)  EKF predict with u, update with y; the
                                                   observation vector; the sample's share of the score

:func:`fill_observation` and the NumPy functions named above are the readable reference of the
kernels (``BallBeamVectorEnv(compiled=False)`` runs them; the resets use them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.kernels import saturate
from ballbeam_env.params import ConfigError
from ballbeam_env.reference_grid import grid_stride
from ballbeam_env.references import Reference, evaluate_references, reference_is_random
from ballbeam_env.validation import check_keys

__all__ = [
    "MAX_GRID_SAMPLES",
    "voltages",
    "fill_observation",
    "reference_rows",
    "reference_plan",
    "reset_options",
]

# A reference shared by every episode is evaluated once for the whole episode when it has at
# most this many samples (24 bytes each: about 3 MiB); a longer one is evaluated in windows.
MAX_GRID_SAMPLES = 1 << 17


def _bad_type(action: Any, what: str) -> TypeError:
    return TypeError(f"{what} must be numbers (volts), got {type(action).__name__} {action!r}")


def voltages(action: Any, n: int | None, u_max: float) -> Any:
    """The voltages of ``action``, validated and saturated to ``[-u_max, u_max]``.

    Parameters
    ----------
    action : array_like
        One env (``n`` None): shape ``(1,)`` or a scalar. ``n`` envs: shape ``(n, 1)`` or ``(n,)``.
        Integers and floats (Python or NumPy) only.
    n : int or None
        Number of envs, None for one env.
    u_max : float
        Saturation, V.

    Returns
    -------
    float or ndarray of shape (n,)

    Raises
    ------
    TypeError
        The action is not numeric (a string, a bool, None, an object).
    ValueError
        Wrong shape, or a NaN or infinite entry.
    """
    if n is None and type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
        u = float(action[0])  # the common case of one env, without the conversions below
        if not math.isfinite(u):
            raise ValueError(f"action must be a finite voltage, got {action!r}")
        return min(max(u, -u_max), u_max)
    what = "action" if n is None else "actions"
    shape = "(1,)" if n is None else f"({n}, 1)"
    if type(action) is np.ndarray and action.dtype.kind == "f":
        a = action
    else:
        if isinstance(action, (str, bytes, bool, np.bool_)):
            raise _bad_type(action, what)
        try:
            a = np.asarray(action)
        except (TypeError, ValueError):
            raise _bad_type(action, what) from None
        if a.dtype.kind not in "iuf":
            raise _bad_type(action, what)
    if n is None:
        if a.shape != (1,) and a.shape != ():
            raise ValueError(f"action must be a voltage of shape (1,), got shape {a.shape}: {action!r}")
        u = float(a.reshape(-1)[0])
        if not math.isfinite(u):
            raise ValueError(f"action must be a finite voltage, got {action!r}")
        return min(max(u, -u_max), u_max)
    if a.shape != (n, 1) and a.shape != (n,):
        raise ValueError(f"actions must be voltages of shape {shape}, got shape {a.shape}")
    a = a.reshape(n)
    if a.dtype.kind != "f" or a.dtype.itemsize not in (4, 8):
        a = a.astype(float)
    out = np.empty(n)
    if saturate(a, float(u_max), out):  # (compiled: the saturation and the count of non-finite entries)
        bad = ~np.isfinite(a)
        raise ValueError(
            f"actions must be finite voltages; env(s) {np.flatnonzero(bad).tolist()} got {a[bad].tolist()}"
        )
    return out


def fill_observation(out: NDArray, layout: tuple, first: Any, ref: tuple, u: Any, t: Any) -> NDArray:
    """Write the observation into ``out`` and return it: entries along the first axis, so
    ``out`` has shape ``(size,)`` for one env and ``(size, m)`` for ``m`` envs (the transposed
    view ``obs.T`` of their ``(m, size)`` observations).

    ``layout`` is ``(n_state, preview slice, u_prev index, time index)`` of an
    :class:`~ballbeam_env.config.ObservationSpec`; ``first`` the ``n_state`` leading entries
    (estimate, measurement or state: an array, or a sequence of per-env arrays); ``ref``
    ``(z_ref, dz_ref, ddz_ref, preview)`` with the preview points along the first axis;
    ``u`` the voltage applied over the last interval; ``t`` the time.
    """
    s, preview, i_u, i_t = layout
    out[:s] = first
    zr, dzr, ddzr, ahead = ref
    out[s] = zr
    out[s + 1] = dzr
    out[s + 2] = ddzr
    out[preview] = ahead
    out[i_u] = u
    out[i_t] = t
    return out


def reference_rows(refs: Sequence[Reference], t: NDArray, times: NDArray) -> tuple:
    """``(z_ref, dz_ref, ddz_ref, preview)`` of reference ``refs[r]`` at time ``t[r]`` and the
    preview points ``t[r] + times[1:]`` (``times[0]`` = 0), evaluated now (the path when the
    preview points fall between samples)."""
    zr, dzr, ddzr = evaluate_references(refs, np.asarray(t, dtype=float)[:, None] + times)
    return zr[:, 0], dzr[:, 0], ddzr[:, 0], zr[:, 1:]


def reference_plan(cfg: Any) -> tuple[int | None, bool]:
    """How an env of config ``cfg`` reads its reference: the samples between preview points on
    the sample grid (None: the preview falls between samples, evaluated every step), and whether
    the reference is evaluated in windows, anew at each reset (a random reference, drawn per
    episode, or an episode longer than :data:`MAX_GRID_SAMPLES` samples) rather than once."""
    spec = cfg.observation
    n = spec.preview_points
    stride = grid_stride(cfg.dt, spec.preview_horizon / n if n else 0.0, n)
    return stride, reference_is_random(cfg.reference) or cfg.n_steps + 1 > MAX_GRID_SAMPLES


def reset_options(options: Any, allowed: Sequence[str]) -> dict[str, Any]:
    """``reset(options=...)`` as a dict, checked: a mapping (or None) with keys of ``allowed``."""
    if options is None:
        return {}
    if not hasattr(options, "keys") or not hasattr(options, "items"):
        raise ConfigError(
            f"reset options must be a mapping (dict) with keys {list(allowed)}, got "
            f"{type(options).__name__} {options!r}"
        )
    options = dict(options)
    check_keys("the reset options", options, allowed)
    return options
