"""The oracle (ballbeam_eval.oracle): its model against the env's, its optimum against an LQ
solution and the course figures, its cache, and the leaderboard's ratios to it."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

pytest.importorskip("casadi")

from agents.common import discrete_model  # noqa: E402
from ballbeam_env import dynamics  # noqa: E402
from ballbeam_env.params import PlantParams  # noqa: E402
from ballbeam_eval import oracle  # noqa: E402
from ballbeam_eval.leaderboard import ORACLE_LABEL, aggregate, pivot_markdown  # noqa: E402
from ballbeam_eval.scenarios import parse_scenario  # noqa: E402
from ballbeam_eval.store import Store  # noqa: E402


def _max_step_error(p: PlantParams, plant: str, states: np.ndarray, inputs: np.ndarray) -> float:
    F = oracle.casadi_step(p, 0.01, plant, 2)
    err = 0.0
    for x, u in zip(states, inputs, strict=True):
        got = np.asarray(F(x, u)).reshape(4)
        err = max(err, float(np.max(np.abs(got - dynamics.step(x, u, 0.01, p, plant)))))
    return err


def test_casadi_step_equals_the_env_step():
    rng = np.random.default_rng(3)
    x = rng.uniform([-0.2, -0.5, -1.0, -5.0], [0.2, 0.5, 1.0, 5.0], size=(100, 4))
    u = rng.uniform(-10.0, 10.0, size=100)
    assert _max_step_error(PlantParams(K=1.3, tau=0.03), "ideal", x, u) < 1e-12
    # Friction: where the ball rolls fast (|dz| >> the smoothing scale) the smoothed model is the true one.
    xr = x.copy()
    xr[:, 1] = np.sign(x[:, 1]) * (0.1 + np.abs(x[:, 1]))
    assert _max_step_error(PlantParams(mu_s=0.15, mu_r=0.1), "friction", xr, u) < 1e-12
    # A servo deadzone, away from its corners.
    keep = np.abs(np.abs(u) - 0.4) > 0.05
    assert _max_step_error(PlantParams(u_deadzone=0.4), "ideal", x[keep], u[keep]) < 1e-12
    if "theta_offset" in {f.name for f in dataclasses.fields(PlantParams)}:  # a beam-level offset
        assert _max_step_error(PlantParams(theta_offset=0.02), "ideal", x, u) < 1e-12


def test_smoothed_friction_differs_only_near_rest():
    p = PlantParams(mu_s=0.15, mu_r=0.1)
    F = oracle.casadi_step(p, 0.01, "friction", 2)
    x = np.array([0.0, 0.0, 0.05, 0.0])  # a ball at rest on a slope below the static threshold
    x_next = np.asarray(F(x, 0.0)).reshape(4)
    assert abs(x_next[1]) < 3e-3  # creeps at about v_eps (the true model keeps it still)
    assert dynamics.step(x, 0.0, 0.01, p, "friction")[1] == 0.0


def _lq_optimum(prob: oracle.OracleProblem) -> float:
    """The finite-horizon LQ tracking optimum on the linearised zero-order-hold model (batch least squares)."""
    Ad, Bd = discrete_model(prob.plant, prob.dt)
    n = prob.n_steps
    Phi = np.zeros((n + 1, 4))
    Gam = np.zeros((n + 1, n))
    Phi[0] = [1, 0, 0, 0]
    Ak = np.eye(4)
    cols = [Bd.reshape(4)]
    for k in range(1, n + 1):
        Ak = Ad @ Ak
        Phi[k] = Ak[0]
        for j in range(k):  # z_k depends on u_j through A^(k-1-j) B
            Gam[k, j] = cols[k - 1 - j][0]
        cols.append(Ad @ cols[-1])
    x0 = np.asarray(prob.x0)
    wt, we = 1800.0 / n, 5.0 / n
    W = np.eye(n)
    W[-1, -1] = 2.0  # u_N = u_{N-1} counts twice
    H = wt * Gam.T @ Gam + we * W
    b = wt * Gam.T @ (prob.r - Phi @ x0)
    u = np.linalg.solve(H, b)
    e = Phi @ x0 + Gam @ u - prob.r
    return wt * float(e @ e) + we * float(u @ W @ u)


def test_short_horizon_matches_the_lq_optimum():
    """For a 1 mm sine from rest the plant is linear to 1e-4: the oracle is the LQ optimum."""
    s = parse_scenario(
        "reference: {kind: sine, amplitude: 0.001, period: 2.0}\nx0: [0, 0, 0, 0]\nduration: 2\n", "tiny"
    )
    prob = oracle.problem_for(s.env_kwargs(), 0)
    res = oracle.solve(prob)
    lq = _lq_optimum(prob)
    assert res.status == "solved"
    assert res.total == pytest.approx(lq, rel=2e-4)
    assert res.replay_total == pytest.approx(res.total, rel=1e-6)


def test_delay_costs_something_and_is_replayed_exactly():
    text = "reference: {kind: square, amplitude: 0.05, period: 4.0}\nx0: [0, 0, 0, 0]\nduration: 3\n"
    s0 = parse_scenario(text, "a")
    s2 = parse_scenario(text + "hardware: {input_delay_steps: 2}\n", "b")
    r0 = oracle.solve(oracle.problem_for(s0.env_kwargs(), 0))
    r2 = oracle.solve(oracle.problem_for(s2.env_kwargs(), 0))
    assert r0.status == r2.status == "solved"
    assert r2.total > r0.total
    assert r2.replay_total == pytest.approx(r2.total, rel=1e-6)  # the replay applies the same delay


def test_cache_in_the_store(tmp_path):
    s = parse_scenario(
        "reference: random\nduration: 1\nplant: friction\nrandomize: {K_rel: 0.2}\nseeds: [5, 6]\n", "rnd"
    )
    with Store(tmp_path / "lb.sqlite") as store:
        tasks, known = oracle.plan(store, [s], None, None)
        assert len(tasks) == 2 and not known  # two seeds, two plants and references: two problems
        for t, runs in tasks:
            oracle.store_result(store, oracle.solve_task(t), runs)
        tasks2, known2 = oracle.plan(store, [s], None, None)
        assert not tasks2 and set(known2) == {(s.config_hash, seed, 1.0) for seed in (5, 6)}
        assert all(math.isfinite(v) and v > 0 for v in known2.values())
        assert oracle.latest_by_run(oracle.stored_oracles(store)) == known2
        # A fixed reference on a fixed plant: every seed is the same problem, solved once.
        fixed = parse_scenario("reference: sine\nduration: 0.5\nseeds: [0, 1, 2]\n", "fixed")
        tasks3, _ = oracle.plan(store, [fixed], None, None)
        assert len(tasks3) == 1 and len(tasks3[0][1]) == 3
        oracle.store_result(store, oracle.solve_task(tasks3[0][0]), tasks3[0][1])
        tasks4, known4 = oracle.plan(store, [fixed], (0, 1, 2, 7), None)
        assert not tasks4 and len(set(known4.values())) == 1 and (fixed.config_hash, 7, 0.5) in known4


def _row(agent, seed, total, backend="sim", status="completed", i=0):
    return {
        "id": i,
        "agent": agent,
        "agent_hash": "h",
        "safety_filter": 1,
        "backend": backend,
        "scenario": "sine_hw",
        "scenario_hash": "abc",
        "scenario_config": {"env": {"duration": 20.0}, "order": 110},
        "duration": 20.0,
        "seed": seed,
        "status": status,
        "total": total,
        "tracking": total,
        "energy": 0.0,
        "safety": 0.0,
        "created": "t",
    }


def test_leaderboard_ratios_and_reference_row():
    rows = [_row("a", 0, 2.0, i=1), _row("a", 1, 6.0, i=2), _row("b", 0, 1.5, i=3), _row("b", 1, 3.0, i=4)]
    rows.append(_row("a", 0, 9.0, backend="rig", i=5))
    oracles = {("abc", 0, 20.0): 1.0, ("abc", 1, 20.0): 2.0}
    entries = {(e.label, e.column): e for e in aggregate(rows, oracles)}
    a = entries[("a", "sine_hw")]
    assert a.ratio == pytest.approx((2.0 / 1.0 + 6.0 / 2.0) / 2)  # the mean of the per-seed ratios
    assert a.oracle_mean == pytest.approx(1.5)
    ref = entries[(ORACLE_LABEL, "sine_hw")]
    assert ref.reference and ref.total_mean == pytest.approx(1.5) and ref.seeds == [0, 1]
    assert entries[("a @rig", "sine_hw")].ratio is None
    assert "rig" in entries[("a @rig", "sine_hw")].oracle_note
    md = pivot_markdown(list(entries.values()))
    lines = md.splitlines()
    assert lines[2].startswith(f"| {ORACLE_LABEL} |") and "**" not in lines[2]  # first, never in bold
    assert "(2.50x)" in md and "**2.250 ± 0.750 (1.50x)**" in md
    failed = aggregate(rows[:1] + [_row("a", 1, math.inf, status="failed", i=9)], oracles)
    assert math.isinf(next(e for e in failed if not e.reference).ratio)
    # one agent beside the oracle row: nothing to compare, nothing in bold
    alone = pivot_markdown(aggregate(rows[:2], oracles))
    assert "**" not in alone and ORACLE_LABEL in alone


@pytest.mark.slow
def test_square_90s_matches_the_course_figure():
    s = parse_scenario("reference: {kind: square, amplitude: 0.05, period: 8.0}\nduration: 90\n", "square")
    res = oracle.solve(oracle.problem_for(s.env_kwargs(), 0))
    assert res.status == "solved"
    assert res.total == pytest.approx(0.8841, rel=1e-3)


@pytest.mark.slow
def test_sine_hw_as_in_the_issue_matches_its_figure():
    """The issue's plant: 20 s, rolling friction mu_r = 0.10 (smoothed by tanh(dz / 1 mm/s)),
    mu_s = 0, one step of input delay (pinned here, whatever the _hw scenario files say now)."""
    s = parse_scenario(
        "reference: {kind: sine, amplitude: 0.075, period: 8.0}\nduration: 20\nplant: friction\n"
        "plant_params: {mu_s: 0.0, mu_r: 0.10}\nhardware: {input_delay_steps: 1}\n",
        "sine_hw_issue",
    )
    prob = oracle.problem_for(s.env_kwargs(), 0)
    assert prob.delay == 1 and prob.plant.mu_s == 0.0 and prob.plant_kind == "friction"
    res = oracle.solve(dataclasses.replace(prob))
    assert res.status == "solved"
    assert res.total == pytest.approx(0.871, rel=1e-2)


def test_evaluate_prints_ratios_and_caches_the_oracle(tmp_path, capsys):
    import evaluate

    args = ["--db", str(tmp_path / "lb.sqlite"), "--no-progress", "--no-plots", "--agents", "preview_lqr"]
    args += ["--scenarios", "sine_hw", "--seeds", "0", "--duration", "1", "--jobs", "0"]
    assert evaluate.main(args) == 0
    out = capsys.readouterr().out
    assert f"| {ORACLE_LABEL} |" in out and re.search(r"\(\d+\.\d\dx\)", out)
    with Store(tmp_path / "lb.sqlite", create=False) as store:
        (row,) = oracle.stored_oracles(store)
    assert evaluate.main(args) == 0  # the second time from the cache: the same row, not solved again
    with Store(tmp_path / "lb.sqlite", create=False) as store:
        assert oracle.stored_oracles(store) == [row]
    assert evaluate.main(["leaderboard", "--db", str(tmp_path / "lb.sqlite")]) == 0
    assert f"| {ORACLE_LABEL} |" in capsys.readouterr().out


def test_over_budget_is_cached_as_not_converged_and_retried_with_more(tmp_path):
    """A problem IPOPT cannot solve in its budget is stored as not converged (no reference, no
    ratio); the same budget does not try it again, a larger one does and then solves it."""
    s = parse_scenario("reference: sine\nduration: 3\nplant: friction\nseeds: [0]\n", "tight")
    tiny = oracle.OracleSettings(max_cpu_time=0.01, max_iter=200)
    with Store(tmp_path / "lb.sqlite") as store:
        ((task, runs),) = oracle.plan(store, [s], None, None, tiny)[0]
        res = oracle.solve_task(task)
        assert res.status == "not converged" and res.budget == 0.01
        oracle.store_result(store, res, runs)
        run = (s.config_hash, 0, 3.0)
        assert math.isnan(oracle.latest_by_run(oracle.stored_oracles(store))[run])
        tasks, known = oracle.plan(store, [s], None, None, tiny)
        assert not tasks and math.isnan(known[run])  # the same budget: not solved again
        more = oracle.OracleSettings(max_cpu_time=300.0)
        assert more.max_cpu_time != tiny.max_cpu_time and task.settings == tiny
        tasks, known = oracle.plan(store, [s], None, None, more)
        assert len(tasks) == 1 and not known  # the budget is not part of the key: the same problem
        assert tasks[0][0].settings.max_cpu_time == 300.0
        res2 = oracle.solve_task(tasks[0][0])
        assert res2.status == "solved" and res2.key_hash == res.key_hash
        oracle.store_result(store, res2, tasks[0][1])
        assert oracle.latest_by_run(oracle.stored_oracles(store))[run] == pytest.approx(res2.reference_total)
        assert oracle.plan(store, [s], None, None, tiny)[0] == []  # solved wins at any budget


def test_not_converged_oracle_gives_no_ratio_on_the_leaderboard():
    from ballbeam_eval.leaderboard import NOT_CONVERGED, format_table

    rows = [_row("a", 0, 2.0, i=1), _row("a", 1, 6.0, i=2)]
    entries = aggregate(rows, {("abc", 0, 20.0): 1.0, ("abc", 1, 20.0): math.nan})
    a = next(e for e in entries if not e.reference)
    assert a.ratio is None and a.oracle_note == NOT_CONVERGED
    md = format_table(entries, "md")
    assert NOT_CONVERGED in md and "x)" not in md.split("\n\n")[0].split(ORACLE_LABEL)[-1]
    assert NOT_CONVERGED in format_table(entries, "csv") and NOT_CONVERGED in format_table(entries, "json")


def test_evaluate_with_a_tiny_oracle_budget_says_not_converged_and_zero_means_none(tmp_path, capsys):
    import evaluate

    db = str(tmp_path / "lb.sqlite")
    args = ["--db", db, "--no-progress", "--no-plots", "--agents", "pid_lqr", "--scenarios", "sine_hw"]
    args += ["--seeds", "0", "--duration", "2", "--jobs", "0"]
    assert evaluate.main([*args, "--oracle-budget", "0.01"]) == 0
    out = capsys.readouterr().out
    assert "oracle not converged" in out and not re.search(r"\(\d+\.\d\dx\)", out)
    with Store(tmp_path / "lb.sqlite", create=False) as store:
        (row,) = oracle.stored_oracles(store)
    assert row["status"] == "not converged" and row["reference_total"] is not None
    assert evaluate.main([*args, "--oracle-budget", "0"]) == 0
    assert "oracle" not in capsys.readouterr().out.split("\n\n")[0]


def test_solve_command_fills_the_cache_for_later_evaluations(tmp_path, capsys):
    import evaluate

    db = str(tmp_path / "lb.sqlite")
    argv = [
        "solve",
        "--scenarios",
        "sine_hw",
        "--db",
        db,
        "--seeds",
        "0",
        "--duration",
        "2",
        "--budget",
        "300",
    ]
    assert oracle.main(argv) == 0
    out = capsys.readouterr().out
    assert "[1/1] sine_hw seed 0 ... solved" in out
    assert oracle.main(argv) == 0 and "0 problem(s) to solve" in capsys.readouterr().out
    args = ["--db", db, "--no-progress", "--no-plots", "--agents", "pid_lqr", "--scenarios", "sine_hw"]
    assert (
        evaluate.main([*args, "--seeds", "0", "--duration", "2", "--jobs", "0", "--oracle-budget", "0.01"])
        == 0
    )
    assert re.search(r"\(\d+\.\d\dx\)", capsys.readouterr().out)  # the cached optimum, whatever the budget


# ---------------------------------------------------------------------------- the shipped oracles
SHIPPED_GROUPS = ("course", "hardware", "robust")
# Built-in runs whose oracle was not solved yet when configs/oracles.json was last exported (a
# fitted 90 s problem takes 15-30 minutes on a busy machine): evaluate.py solves them with its
# budget. Solve and export them (the command in the test below, --scenarios NAME), then remove
# them here: a listed run that is shipped fails too, so this list cannot go stale.
NOT_SHIPPED_YET: set[tuple[str, int, float]] = set()


def test_shipped_oracles_match_the_current_problems():
    """Every built-in scenario and seed of the course, hardware and robust groups has a solved
    shipped oracle of the same key, and every shipped row is the oracle of a current problem: a
    plant, reference, solver setting or ORACLE_VERSION changed without re-exporting
    (``python -m ballbeam_eval.oracle solve --scenarios course hardware robust --export
    configs/oracles.json``) fails here."""
    from ballbeam_eval.scenarios import resolve_scenarios

    shipped = oracle.shipped_rows()
    by_run = {(r["scenario"], r["seed"], r["duration"]): kh for kh, rows in shipped.items() for r in rows}
    missing, current = [], set()
    for s in resolve_scenarios(list(SHIPPED_GROUPS)):
        kwargs = s.env_kwargs()
        for seed in s.seeds:
            kh = oracle.problem_for(kwargs, seed, warm_start=False).key_hash(oracle.OracleSettings())
            run = (s.name, seed, float(kwargs.get("duration", 90.0)))
            current.add(run)
            if by_run.get(run) != kh:
                missing.append(run)
    assert set(missing) <= NOT_SHIPPED_YET, (
        f"no shipped oracle of the current problem for {missing}: re-export"
    )
    assert set(missing) == NOT_SHIPPED_YET, (
        f"shipped now, remove from NOT_SHIPPED_YET: {NOT_SHIPPED_YET - set(missing)}"
    )
    with open(oracle.shipped_path(), encoding="utf-8") as fh:
        rows = json.load(fh)["rows"]
    stale = [(r["scenario"], r["seed"], r["duration"]) for r in rows]
    assert sorted(set(stale) - current) == [] and len(rows) == len(current - NOT_SHIPPED_YET)
    for r in rows:
        assert r["status"] == "solved" and r["reference_total"] == pytest.approx(
            oracle.reference_total(r["status"], r["total"], r["replay_total"])
        )


def _tiny(tmp_path, amplitude: float = 0.05):
    """A 1 s friction scenario, written as ``tiny_shipped.yaml`` (for the command's --scenarios)."""
    from ballbeam_eval.scenarios import resolve_scenarios

    path = tmp_path / f"tiny_shipped_{int(amplitude * 1000)}" / "tiny_shipped.yaml"
    path.parent.mkdir()
    path.write_text(
        f"reference: {{kind: square, amplitude: {amplitude}, period: 2.0}}\nduration: 1\nplant: friction\n"
        "seeds: [0, 1]\n"
    )
    (s,) = resolve_scenarios([str(path)])
    return s, path


def test_the_store_is_seeded_from_shipped_oracles_and_a_changed_problem_is_solved_again(
    tmp_path, monkeypatch
):
    path = tmp_path / "oracles.json"
    monkeypatch.setattr(oracle, "shipped_path", lambda: path)
    s, yaml_path = _tiny(tmp_path)
    argv = ["solve", "--db", str(tmp_path / "a.sqlite"), "--budget", "300", "--scenarios", str(yaml_path)]
    assert oracle.main([*argv, "--export", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert doc["format"] == oracle.SHIPPED_FORMAT and {r["seed"] for r in doc["rows"]} == {0, 1}
    assert len({r["key_hash"] for r in doc["rows"]}) == 1  # a fixed reference: one problem, two runs
    with Store(tmp_path / "fresh.sqlite") as store:  # a fresh clone: nothing solved, all from the file
        tasks, known = oracle.plan(store, [s], None, None)
        assert not tasks and set(known) == {(s.config_hash, seed, 1.0) for seed in (0, 1)}
        assert known[(s.config_hash, 0, 1.0)] == pytest.approx(doc["rows"][0]["reference_total"])
        assert len(oracle.stored_oracles(store)) == 2  # seeded into the store: nothing to read next time
        changed, _ = _tiny(tmp_path, 0.04)  # another reference: the shipped row's key no longer matches
        tasks, known = oracle.plan(store, [changed], None, None)
        assert len(tasks) == 1 and not known
    rows = doc["rows"]
    forged = json.loads(rows[0]["key"])
    forged["u_max"] = 5.0  # a key edited by hand no longer hashes to its key hash: ignored
    for r in rows:
        r["key"] = json.dumps(forged, sort_keys=True)
    path.write_text(json.dumps(doc))
    assert oracle.shipped_rows() == {}
    with Store(tmp_path / "fresh2.sqlite") as store:
        assert len(oracle.plan(store, [s], None, None)[0]) == 1
        assert len(oracle.plan(store, [s], None, None, use_shipped=False)[0]) == 1


def test_shipped_oracles_give_ratios_without_casadi(tmp_path, monkeypatch):
    from ballbeam_eval.scenarios import resolve_scenarios

    monkeypatch.setattr(oracle, "available", lambda: False)  # as if casadi were not installed
    (sine,) = resolve_scenarios(["sine"])
    tiny, _ = _tiny(tmp_path)  # neither stored nor shipped: it needs the solver
    with Store(tmp_path / "a.sqlite") as store:
        jobs = oracle.OracleJobs(store, [sine, tiny], None, None, parallel=False)
        assert jobs.tasks == [] and "CasADi is not installed" in jobs.note
        known = jobs.collect(store)
    with open(oracle.shipped_path(), encoding="utf-8") as fh:
        (row,) = [r for r in json.load(fh)["rows"] if r["scenario"] == "sine" and r["seed"] == 0]
    assert known[(sine.config_hash, 0, 90.0)] == row["reference_total"]
    assert not any(k[0] == tiny.config_hash for k in known)  # no ratio, and no solver started


def test_export_replaces_the_rows_of_its_scenarios_and_keeps_the_others(tmp_path):
    path = tmp_path / "oracles.json"
    other = {"scenario": "other", "seed": 0, "duration": 1.0, "key_hash": "x", "key": "{}", "version": 0}
    path.write_text(json.dumps({"format": oracle.SHIPPED_FORMAT, "rows": [other]}))
    s, _ = _tiny(tmp_path)
    with Store(tmp_path / "a.sqlite") as store:
        assert oracle.export(store, [s], path) == 0  # nothing solved yet: nothing written for it
        ((task, runs),) = oracle.plan(store, [s], None, None, use_shipped=False)[0]
        oracle.store_result(store, oracle.solve_task(task), runs)
        assert oracle.export(store, [s], path) == 2
        assert oracle.export(store, [s], path) == 2  # again: replaced, not added
    rows = json.loads(path.read_text())["rows"]
    assert [(r["scenario"], r["seed"]) for r in rows] == [
        ("other", 0),
        ("tiny_shipped", 0),
        ("tiny_shipped", 1),
    ]


def test_the_replay_is_the_env_score_of_the_same_inputs():
    """The open-loop replay (the NumPy model) scores what BallBeam-v0 itself scores when stepped
    with the optimal inputs, noise-free, on a plant with friction, a deadzone and a beam offset."""
    text = (
        "reference: {kind: sine, amplitude: 0.05, period: 2.0}\nx0: [0.05, 0, -0.5, 0]\nduration: 0.5\n"
        "plant: friction\nplant_params: {mu_s: 0.07, mu_r: 0.075, u_deadzone: 0.45, theta_offset: -0.04}\n"
        "randomize: {K_scale: 1.3, tau_scale: 0.54}\n"
    )
    s = parse_scenario(text, "replay")
    prob = oracle.problem_for(s.env_kwargs(), 0)
    res = oracle.solve(prob)
    assert res.status == "solved"
    env = oracle._env({**s.env_kwargs(), "observation": "state"})
    env.reset(seed=0)
    assert env.backend.params == prob.plant
    for u in res.u:
        env.step(np.array([u]))
    assert env.episode_cost()["total"] == pytest.approx(res.replay_total, rel=1e-10)
    assert res.replay_total >= res.total * 0.99  # near the smoothed optimum, not far below it


def test_the_warm_start_holds_a_reference_at_the_wall_just_inside_it():
    """The warm start's tracker sees a reference beyond ``z_unsafe - WARM_WALL_GAP`` held there
    (with zero velocity and acceleration), and every other observation unchanged (the same
    array): only the safety tests' warm starts differ from the plain tracker's."""
    from ballbeam_env.config import ObservationSpec

    spec = ObservationSpec()
    obs = np.zeros(spec.size)
    obs[spec.ref] = (0.1, 0.02, 0.0)
    obs[spec.preview] = np.linspace(0.1, 0.18, spec.preview_points)
    assert oracle._below_wall(obs, spec, 0.185) is obs
    obs[spec.ref] = (-0.19, -0.01, 0.3)
    obs[spec.preview] = np.linspace(-0.19, 0.1, spec.preview_points)
    held = oracle._below_wall(obs, spec, 0.185)
    assert held is not obs and obs[spec.ref.start] == -0.19  # (the env's array is not changed)
    assert list(held[spec.ref]) == [-0.185, 0.0, 0.0]
    assert held[spec.preview].min() == -0.185 and held[spec.preview].max() == pytest.approx(0.1)
    rest = np.ones(spec.size, dtype=bool)
    rest[spec.ref] = rest[spec.preview] = False
    assert np.array_equal(held[rest], obs[rest])


def test_closing_the_background_solves_stops_the_solver_and_its_thread_at_once(tmp_path):
    """Ctrl-C during an evaluation closes the oracle jobs while a solve runs: the solver process is
    stopped and the pool's manager thread has ended when close() returns, so the interpreter's exit
    neither waits for the solve (up to its budget) nor races that thread for its pipe. (Before, the
    executor's references to both were dropped by shutdown(wait=False) before they were taken: the
    solve went on and the thread was left to the exit.)"""
    import threading
    import time

    from ballbeam_eval.scenarios import resolve_scenarios

    (sine_hw,) = resolve_scenarios(["sine_hw"])  # 30 s of it is neither stored nor shipped
    with Store(tmp_path / "a.sqlite") as store:
        jobs = oracle.OracleJobs(store, [sine_hw], (0,), 30.0, parallel=True, budget=20.0)
        assert len(jobs.tasks) == 1 and jobs._executor is not None
        procs = list(jobs._executor._processes.values())
        time.sleep(3.0)  # the solver process has started and is solving
        assert any(p.is_alive() for p in procs)
        start = time.perf_counter()
        jobs.close()
        assert time.perf_counter() - start < 15.0
    assert not any(p.is_alive() for p in procs)
    assert not [t for t in threading.enumerate() if "ExecutorManager" in type(t).__name__ and t.is_alive()]
