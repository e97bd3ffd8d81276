"""The oracle of one run with a stricter position bound: the best score behind a filter's wall.

    python benchmarks/oracle_behind_wall.py                    # safety_hw, seed 0, |z| <= 0.18 m
    python benchmarks/oracle_behind_wall.py --scenario safety_hw --seed 1 --wall 0.18

The leaderboard's oracle (:mod:`ballbeam_eval.oracle`) keeps ``|z_k|`` below the score's unsafe
bound (0.19 m) after 1 s. Every agent behind the CBF safety filter is held inside the filter's wall
(``SafetyConfig.z_max``, 0.18 m), so on a reference at or beyond the wall (the safety tests) part
of its distance to the oracle is the wall itself. This script solves the same problem with the
wall as the bound (``OracleSettings.safety_margin`` = bound - wall) and prints both optima, their
open-loop replays in the true plant and the ratio between them. It is a diagnostic: the
leaderboard's reference stays the oracle of the score's own bound.

The problem is not convex. Solved from the oracle's default warm start (the preview tracker on the
true state) the walled problem can stop at a poorer local optimum (``safety_hw`` seed 0: 0.971),
so it is warm-started from the unwalled optimum's inputs, solved first (0.846 there). Each solve
takes minutes (``safety_hw``: 1.5-3 and 3.5-8.5 minutes on one core, with the machine idle or
loaded); needs the ``oracle`` extra (CasADi with IPOPT).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from ballbeam_eval import oracle
from ballbeam_eval.scenarios import available_scenarios, load_scenario, scenario_dir


def _summary(res: oracle.OracleResult) -> dict:
    return {
        "status": res.status,
        "total": res.total,
        "tracking": res.tracking,
        "energy": res.energy,
        "replay_total": res.replay_total,
        "reference_total": res.reference_total,
        "iterations": res.iterations,
        "solve_time_s": round(res.solve_time, 1),
        "message": res.message,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="safety_hw", help="a built-in scenario (default: safety_hw)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--wall", type=float, default=0.18, help="the position bound after 1 s, m (default: 0.18)"
    )
    ap.add_argument("--budget", type=float, default=2400.0, help="time budget of each solve, s")
    args = ap.parse_args(argv)
    if args.scenario not in available_scenarios():
        ap.error(f"unknown scenario {args.scenario!r}; built-in: {available_scenarios()}")
    if not oracle.available():
        print("the oracle needs CasADi with IPOPT: pip install -e '.[oracle]'", file=sys.stderr)
        return 2
    kwargs = load_scenario(scenario_dir() / f"{args.scenario}.yaml").env_kwargs()
    bound = float(oracle.problem_for(kwargs, args.seed, warm_start=False).weights["z_unsafe"])
    if not 0.0 < args.wall <= bound:
        ap.error(f"--wall must lie in (0, {bound}] m (the score's unsafe bound), got {args.wall}")
    base = oracle.problem_for(kwargs, args.seed)  # (with the default warm start)
    settings = oracle.OracleSettings(max_cpu_time=args.budget)
    plain = oracle.solve(base, settings)
    print(f"oracle, |z| < {bound} m: {json.dumps(_summary(plain))}", flush=True)
    if plain.u is None:
        return 1
    states, _ = oracle.replay_states(base, plain.u)
    walled_prob = dataclasses.replace(base, warm=(states, plain.u))
    walled_settings = dataclasses.replace(
        settings, safety_margin=max(bound - args.wall, settings.safety_margin)
    )
    walled = oracle.solve(walled_prob, walled_settings)
    print(f"oracle, |z| <= {args.wall} m: {json.dumps(_summary(walled))}")
    if plain.status == walled.status == "solved":
        ratio = walled.reference_total / plain.reference_total
        print(
            f"{args.scenario} seed {args.seed}: the best found behind a wall at {args.wall} m is {ratio:.2f}x the oracle"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
