"""The compiled simulation core against the NumPy reference it is compiled from.

:mod:`ballbeam_env.kernels` (and the EKF's compiled column step in :mod:`ballbeam_env.observer`)
must give the numbers of the NumPy functions that stay the readable reference:
:func:`~ballbeam_env.dynamics.step_components`, :func:`~ballbeam_env.sensors.measure`,
:func:`~ballbeam_env.observer.ekf_step_components`, :func:`~ballbeam_env.core.fill_observation`
and :meth:`~ballbeam_env.scoring.StepScore.step`; kernel by kernel on random states, and as
whole envs (the vector env's ``compiled=False`` runs the reference functions).
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

import ballbeam_env  # noqa: F401 - registers BallBeam-v0
from ballbeam_env import _jit, dynamics, kernels, observer, sensors
from ballbeam_env.core import fill_observation
from ballbeam_env.params import EKFParams, HardwareParams, PlantParams
from ballbeam_env.scoring import StepScore
from ballbeam_env.vector_env import INFO_KEYS, BallBeamVectorEnv

TOL = 1e-12
DT = 0.01
N = 301


def _states(rng: np.random.Generator, n: int = N) -> np.ndarray:
    """Random states (4, n) over the beam and the servo's range; a third of the balls at rest
    (the friction model's stationary branch)."""
    x = np.stack(
        [
            rng.uniform(-0.24, 0.24, n),
            rng.uniform(-0.6, 0.6, n) * (rng.random(n) < 0.67),
            rng.uniform(-1.5, 1.5, n),
            rng.uniform(-8.0, 8.0, n),
        ]
    )
    return x


PLANTS = [
    ("ideal", PlantParams()),
    ("friction", PlantParams()),
    ("ideal", PlantParams(u_deadzone=0.5, theta_offset=0.03)),
    ("friction", PlantParams(u_deadzone=0.3, theta_offset=-0.02, mu_s=0.3)),
]


@pytest.mark.parametrize("plant, p", PLANTS, ids=["ideal", "friction", "ideal-options", "friction-options"])
@pytest.mark.parametrize("randomized", [False, True], ids=["shared", "per-env"])
def test_plant_batch_equals_step_components(plant, p, randomized):
    rng = np.random.default_rng(11)
    X0 = _states(rng)
    u = rng.uniform(-10.0, 10.0, N)
    table = kernels.plant_rows(p, N)
    ref_p: object = p
    if randomized:  # per-env K, tau, mu_s, mu_r, as the vector env's randomisation has them
        fields = dataclasses.asdict(p)
        for f in sensors.RANDOMIZED_FIELDS:
            fields[f] = fields[f] * rng.uniform(0.8, 1.2, N)
            table[:, kernels.PLANT_ROWS.index(f)] = fields[f]
        ref_p = type("Plant", (), fields)
    nodes, decay = dynamics._servo_nodes(DT, 2, ref_p.tau)
    decay = np.stack(decay, axis=1) if randomized else np.repeat(np.array(decay)[None], N, axis=0)
    X, Y = X0.T.copy(), np.zeros((N, 2))  # one row per env
    kernels.plant_batch(X, u, table, np.array(nodes), decay, DT, 2, plant == "friction", Y, 0.0)
    ref = dynamics.step_components(*X0, u, DT, ref_p, plant, 2)
    for j in range(4):
        np.testing.assert_allclose(X[:, j], ref[j], rtol=0, atol=TOL)
    np.testing.assert_array_equal(Y, X[:, [0, 2]])
    if not randomized:  # and the reference's float path of one env
        for i in range(5):
            one = dynamics.step_components(*X0[:, i].tolist(), float(u[i]), DT, p, plant, 2)
            np.testing.assert_allclose(X[i], one, rtol=0, atol=TOL)


def test_plant_batch_quantises_as_the_encoder():
    rng = np.random.default_rng(5)
    X = _states(rng).T.copy()
    Y = np.zeros((N, 2))
    p = PlantParams()
    nodes, decay = dynamics._servo_nodes(DT, 2, p.tau)
    decay = np.repeat(np.array(decay)[None], N, axis=0)
    hw = HardwareParams(encoder_counts=4096)
    kernels.plant_batch(
        X, np.zeros(N), kernels.plant_rows(p, N), np.array(nodes), decay, DT, 2, False, Y, 2 * math.pi / 4096
    )
    ref = sensors.measure(X, hw, None)
    np.testing.assert_allclose(Y, ref, rtol=0, atol=TOL)
    assert len(np.unique(np.round(Y[:, 1] / (2 * math.pi / 4096), 6) % 1.0)) == 1  # on the grid


@pytest.mark.parametrize("tuning", [EKFParams(), EKFParams(R_model="sigmoid", Q=(0.02, 0.01, 0.03, 0.05))])
def test_ekf_batch_equals_ekf_step_components(tuning):
    rng = np.random.default_rng(2)
    p = PlantParams(K=1.4)
    XH = _states(rng)
    L = rng.normal(size=(4, 4, N)) * 0.1
    full = np.einsum("ikn,jkn->nij", L, L) + 0.01 * np.eye(4)  # covariances, symmetric positive
    PH = np.array(observer.split_covariance(full))
    Y = XH[[0, 2]] + rng.normal(size=(2, N)) * 0.01
    u = rng.uniform(-10.0, 10.0, N)
    ref_x, ref_P = observer.ekf_step_components(tuple(XH), tuple(PH), u, Y[0], Y[1], DT, p, tuning)
    e_sig = observer.sigmoid_terms(XH[0], tuning, np.zeros(N))
    XH, PH = XH.T.copy(), PH.T.copy()  # one row per env
    observer.ekf_batch(XH, PH, u, Y.T.copy(), observer.ekf_constants(p, tuning), e_sig, DT)
    for j in range(4):
        np.testing.assert_allclose(XH[:, j], ref_x[j], rtol=0, atol=TOL)
    for j in range(10):
        np.testing.assert_allclose(PH[:, j], ref_P[j], rtol=0, atol=TOL)


def test_observe_batch_equals_fill_observation_and_step_score():
    """Observation and score of random samples, with the score's edge cases among them: the
    first sample (charged with sample 0), the last (the held input counted twice), unsafe
    samples before and after 1 s, already-charged envs and stops."""
    rng = np.random.default_rng(9)
    score = StepScore(200, DT)
    k = rng.integers(1, 201, N)
    k[:20], k[20:40] = 1, 200
    z = rng.uniform(-0.3, 0.3, N)
    th = rng.uniform(-1.8, 1.8, N)
    XH, X = _states(rng), _states(rng)
    Y = np.stack([z, th])
    u = rng.uniform(-10.0, 10.0, N)
    zr, dzr, ddzr = rng.normal(size=(3, N)) * 0.1
    preview = rng.normal(size=(N, 40)) * 0.1
    e0 = rng.random(N) * 1e-2
    sums = rng.random((2, N))
    unsafe = rng.random(N) < 0.3
    ref = score.step(k, k * DT, z, th, zr, u, e0, sums[0], sums[1], unsafe)
    for kind, first in (("estimate", XH), ("measurement", Y), ("state", X)):
        spec = gym.make("BallBeam-v0", observation=kind).unwrapped.obs_spec
        obs = np.empty((N, spec.size))
        reward, flags = np.empty(N), np.empty((3, N), dtype=bool)
        S, U = sums.T.copy(), unsafe.copy()
        kernels.observe_batch(
            XH.T.copy(), np.ones((N, 10)), X.T.copy(), Y.T.copy(), u, k, DT, np.zeros(15), np.zeros(N), False,
            zr, dzr, ddzr, preview, kernels.observation_layout(spec), obs, z, th,
            kernels.score_row(score), e0, S, U, reward, flags,
        )  # fmt: skip
        expected = np.empty((N, spec.size))
        layout = (spec.n_state, spec.preview, spec.u_prev, spec.time)
        fill_observation(
            expected.T, layout, tuple(first[: spec.n_state]), (zr, dzr, ddzr, preview.T), u, k * DT
        )
        np.testing.assert_array_equal(obs, expected)
        np.testing.assert_allclose(reward, ref[0], rtol=0, atol=TOL)
        for j in range(3):
            np.testing.assert_array_equal(flags[j], ref[1 + j])
        np.testing.assert_allclose(S.T, np.stack(ref[4:6]), rtol=0, atol=TOL)
        np.testing.assert_array_equal(U, ref[6])
    assert ref[2].any() and not ref[2].all() and ref[3].any()  # stops and truncations among them


CONFIGS = [
    {},  # the random reference: many resets under random actions
    {"reference": "sine", "plant": "friction"},
    {"ekf": {"R_model": "sigmoid"}, "plant_params": {"u_deadzone": 0.4, "theta_offset": 0.02}},
    {"hardware": {"z_std": 0.001, "z_std_servo_end": 0.004, "encoder_counts": 4096, "input_delay_steps": 1}},
    {"randomize": {"K_rel": 0.2, "tau_rel": 0.2, "mu_s_rel": 0.1, "mu_r_rel": 0.1}, "plant": "friction"},
    {"hardware": {"encoder_counts": 1024}, "observation": "measurement"},
]
IDS = ["random", "friction", "sigmoid-options", "hardware", "randomize", "encoder-measurement"]


@pytest.mark.parametrize("kwargs", CONFIGS, ids=IDS)
def test_compiled_vector_env_equals_the_numpy_reference(kwargs):
    """The vector env through the kernels and through the NumPy functions (``compiled=False``),
    random actions with autoresets, and the single envs (compiled) beside them."""
    n, steps = 6, 250
    kw = {"duration": 1.5, **kwargs}
    fast = BallBeamVectorEnv(num_envs=n, max_episode_steps=150, **kw)
    ref = BallBeamVectorEnv(num_envs=n, max_episode_steps=150, compiled=False, **kw)
    singles = [gym.make("BallBeam-v0", **kw) for _ in range(2)]
    a, _ = fast.reset(seed=3)
    b, _ = ref.reset(seed=3)
    s_obs = [env.reset(seed=3 + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_allclose(a, b, rtol=0, atol=TOL)
    rng = np.random.default_rng(0)
    done, resets = [False, False], 0
    for step in range(steps):
        act = rng.uniform(-10.0, 10.0, (n, 1)).astype(np.float32)
        a, ra, ta, tra, ia = fast.step(act)
        b, rb, tb, trb, ib = ref.step(act)
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL, err_msg=f"step {step}")
        np.testing.assert_allclose(ra, rb, rtol=0, atol=TOL)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(tra, trb)
        for key in INFO_KEYS:
            np.testing.assert_allclose(ia[key], ib[key], rtol=0, atol=TOL, err_msg=key)
        for i, env in enumerate(singles):  # the single env: the same kernels, a batch of one
            if done[i]:
                s_obs[i], _ = env.reset()
                resets += 1
                done[i] = False
                continue
            s_obs[i], rew, term, trunc, _ = env.step(act[i])
            np.testing.assert_allclose(s_obs[i], b[i], rtol=0, atol=TOL, err_msg=f"single {i}, step {step}")
            assert abs(rew - rb[i]) <= TOL
            done[i] = term or trunc
    assert resets >= 2


def test_refresh_caches_flushes_a_kernel_when_a_source_changes(tmp_path):
    """The cached code of a kernel is dropped when a file compiled into it changes (numba itself
    checks only the kernel's own file)."""
    source = tmp_path / "model.py"
    source.write_text("x = 1\n")

    class Cache:
        flushed = 0
        _cache_path = str(tmp_path / "cache")

        def flush(self):
            Cache.flushed += 1

    class Kernel:
        _cache = Cache()

        @staticmethod
        def py_func():
            pass

    _jit.refresh_caches([Kernel], [source])
    assert Cache.flushed == 1  # no record yet: start afresh
    _jit.refresh_caches([Kernel], [source])
    assert Cache.flushed == 1  # unchanged
    source.write_text("x = 2\n")
    _jit.refresh_caches([Kernel], [source])
    assert Cache.flushed == 2


def test_compiled_reference_fill_equals_segment_grid():
    """The reference tables as the compiled fill writes them, against :func:`_segment_grid` (the
    NumPy evaluation it replaces) on random references, windows joined mid-way included."""
    from ballbeam_env.reference_grid import ReferenceGrid, _grid_tables, _segment_grid
    from ballbeam_env.references import random_segments_batch, tester

    rng = np.random.default_rng(4)
    refs = random_segments_batch([np.random.default_rng(s) for s in range(7)], 40.0) + [tester()]
    grid = ReferenceGrid(len(refs), DT, 5, 40, 300, aligned=True)
    grid.assign(range(len(refs)), refs)
    grid.lookup(np.full(len(refs), 37))  # columns move on; two rows join the window at column 37
    grid.assign([2, 5], [refs[0], refs[7]], start=int(rng.integers(0, 500)))
    tables = _grid_tables(refs, DT)
    for r in range(len(refs)):
        col = 37 if r in (2, 5) else 0
        width = grid.window - col
        j0 = np.array([grid.j0[r] + col])
        table = tables[0 if r == 2 else 7 if r == 5 else r]
        z, dz, ddz = _segment_grid([table], j0, width + grid.span, width, DT)
        cols = np.arange(col, col + width + grid.span)
        np.testing.assert_allclose(grid.zp[r, cols % 5, cols // 5], z[0], rtol=0, atol=TOL)
        np.testing.assert_allclose(grid.dz[r, col:], dz[0], rtol=0, atol=TOL)
        np.testing.assert_allclose(grid.ddz[r, col:], ddz[0], rtol=0, atol=TOL)


def test_compiled_random_tables_equal_the_reference_objects():
    """The random references' tables as the compiled resets build them from the draws
    (:meth:`ReferenceGrid.assign_random`) against those of the reference objects drawn from the
    same streams (:func:`random_segments_batch`, then :meth:`ReferenceGrid.assign`), a window
    joined mid-way included, and the generators left at the same point."""
    from ballbeam_env.reference_grid import ReferenceGrid
    from ballbeam_env.references import random_limits, random_segment_draws, random_segments_batch

    limits = random_limits(0.12, 0.08, 3.0, 7.0)
    grids = [ReferenceGrid(9, DT, 5, 40, 300, aligned=True) for _ in range(2)]
    for seed, rows, column in ((0, np.arange(9), 0), (20, np.array([1, 4, 8]), 37)):
        streams = [[np.random.default_rng(seed + i) for i in range(len(rows))] for _ in range(2)]
        if column:
            for grid in grids:  # the columns move on; the rows then join the window mid-way
                grid.lookup(np.full(9, column) + grid.j0)
        u, counts = random_segment_draws(streams[0], 47.0, *limits[2:])
        grids[0].assign_random(rows, u, counts, np.array(limits))
        grids[1].assign(rows, random_segments_batch(streams[1], 47.0, *limits))
        for a, b in zip(*streams, strict=True):
            assert a.random() == b.random()
    fast, ref = grids
    for name in ("zp", "dd", "j0", "limit"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    for r in range(9):
        m = int(np.argmax(ref.bounds[r] == np.int64(2**62)))  # the sentinel after the table
        np.testing.assert_array_equal(fast.bounds[r, : m + 1], ref.bounds[r, : m + 1])
        np.testing.assert_array_equal(fast.coefs[r, :m], ref.coefs[r, :m])
