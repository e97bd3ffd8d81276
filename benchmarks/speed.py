"""Speed of BallBeam-v0 beside CartPole-v1, measured in one run on one machine.

    python benchmarks/speed.py           # the full run, a few minutes
    python benchmarks/speed.py --quick   # fewer repeats and a shorter PPO run

It prints Markdown (the "## Speed" section of ``docs/benchmark.md`` is one run's output):

1. steps/s of ``gym.make("BallBeam-v0")`` and of ``gym.make("CartPole-v1")``, and their ratio;
2. env-steps/s of ``gym.make_vec("BallBeam-v0", num_envs=N)`` (the native vector env) and of
   CartPole's native vector env, N = 16, 256, 1024, 4096, their ratios, the cost per env-step
   and per vector step;
3. the wall time of one full 90 s ``pid_lqr`` evaluation episode (agent and CBF filter included),
   split into the env's and the agent's share;
4. the cost of a fresh process's first ``gym.make`` and step (imports and the compiled kernels'
   cache load included), in a subprocess;
5. PPO training frames/s (stable-baselines3) on the native vector env at several batch sizes, and
   the share of the time spent stepping the env (training is learner-bound below 50%);
6. a profile of where a step's time goes;
7. the issue's targets, each with its measured ratio.

Both envs get uniformly random actions (CartPole's usual benchmark; BallBeam episodes then end
after about 1.1 s, so resets and fresh random references are part of the cost), and BallBeam
also a "long episodes" case: 0 V from a level start, where nothing ends before 90 s. Rates are
measured in interleaved repeats (BallBeam, CartPole, BallBeam, ...) and reported as medians;
ratios are the medians of the ratios of the pairs. On a shared machine the wall-clock rates
move with the load, so CPU-time rates (``time.process_time``) are given beside them.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import ballbeam_env

Timing = tuple[float, float]  # (wall s, cpu s)


# ---------------------------------------------------------------------------- helpers
def _timed(fn: Callable[[], Any]) -> Timing:
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def _interleaved(fns: list[Callable[[], Any]], repeats: int) -> list[list[Timing]]:
    """Run each function ``repeats`` times, alternating between them; timings per function."""
    out: list[list[Timing]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            out[i].append(_timed(fn))
    return out


def _rates(timings: list[Timing], count: int) -> tuple[float, float]:
    """Median rate (count / s) by wall clock and by CPU time."""
    return (
        statistics.median(count / w for w, _ in timings),
        statistics.median(count / max(c, 1e-9) for _, c in timings),
    )


def _pair_ratio(a: list[Timing], na: int, b: list[Timing], nb: int) -> tuple[float, float]:
    """Median over repeats of rate(a) / rate(b), by wall clock and by CPU time."""
    wall = [(na / wa) / (nb / wb) for (wa, _), (wb, _) in zip(a, b, strict=True)]
    cpu = [(na / max(ca, 1e-9)) / (nb / max(cb, 1e-9)) for (_, ca), (_, cb) in zip(a, b, strict=True)]
    return statistics.median(wall), statistics.median(cpu)


def _fmt_rate(x: float) -> str:
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.0f}"


def machine() -> dict[str, str]:
    """CPU model, cores and versions (no paths)."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    info = {
        "cpu": model,
        "cores": f"{os.cpu_count()} logical, {usable} usable by this process",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "ballbeam_env": ballbeam_env.__version__,
        "os": f"{platform.system()} {platform.release()}",
    }
    for mod in ("stable_baselines3", "torch", "filterpy"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - optional
            pass
    return info


def _load() -> str:
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


# ---------------------------------------------------------------------------- 1. single env
def _single_loop(env: gym.Env, actions: list, n: int) -> Callable[[], None]:
    def run() -> None:
        step, reset = env.step, env.reset
        m = len(actions)
        for i in range(n):
            _, _, terminated, truncated, _ = step(actions[i % m])
            if terminated or truncated:
                reset()

    return run


def bench_single(steps: int, repeats: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    bb_random = gym.make("BallBeam-v0")
    bb_random.reset(seed=0)
    bb_long = gym.make("BallBeam-v0", x0=[0.0, 0.0, 0.0, 0.0])
    bb_long.reset(seed=0)
    cp = gym.make("CartPole-v1")
    cp.reset(seed=0)
    bb_actions = [a for a in rng.uniform(-10, 10, (4096, 1)).astype(np.float32)]
    zero = [np.zeros(1, np.float32)]
    cp_actions = [int(a) for a in rng.integers(0, 2, 4096)]
    fns = [
        _single_loop(bb_random, bb_actions, steps),
        _single_loop(bb_long, zero, steps),
        _single_loop(cp, cp_actions, steps),
    ]
    for fn in fns:  # warm up
        fn()
    t_rand, t_long, t_cp = _interleaved(fns, repeats)
    cp_rate = _rates(t_cp, steps)
    rows = []
    for name, t in (("random actions", t_rand), ("0 V, level start (long episodes)", t_long)):
        rows.append(
            {
                "case": name,
                "bb": _rates(t, steps),
                "cp": cp_rate,
                "ratio": _pair_ratio(t, steps, t_cp, steps),
            }
        )
    return rows


# ---------------------------------------------------------------------------- 2. vector env
def _vector_loop(env: Any, actions: list, n: int) -> Callable[[], None]:
    def run() -> None:
        step = env.step
        m = len(actions)
        for i in range(n):
            step(actions[i % m])

    return run


def bench_vector(
    sizes: list[int], budget: int, repeats: int, rng: np.random.Generator
) -> list[dict[str, Any]]:
    rows = []
    for n in sizes:
        bb_random = gym.make_vec("BallBeam-v0", num_envs=n)
        bb_random.reset(seed=0)
        bb_long = gym.make_vec("BallBeam-v0", num_envs=n, x0=[0.0, 0.0, 0.0, 0.0])
        bb_long.reset(seed=0)
        cp = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
        cp.reset(seed=0)
        bb_actions = [rng.uniform(-10, 10, (n, 1)).astype(np.float32) for _ in range(64)]
        zero = [np.zeros((n, 1), np.float32)]
        cp_actions = [rng.integers(0, 2, n) for _ in range(64)]
        steps_bb = max(20, budget // n // 4)
        steps_cp = max(50, budget // n)
        fns = [
            _vector_loop(bb_random, bb_actions, steps_bb),
            _vector_loop(bb_long, zero, steps_bb),
            _vector_loop(cp, cp_actions, steps_cp),
        ]
        for fn in fns:
            fn()
        t_rand, t_long, t_cp = _interleaved(fns, repeats)
        cp_rate = _rates(t_cp, steps_cp * n)
        for name, t in (("random actions", t_rand), ("0 V, level start", t_long)):
            rows.append(
                {
                    "n": n,
                    "case": name,
                    "bb": _rates(t, steps_bb * n),
                    "cp": cp_rate,
                    "ratio": _pair_ratio(t, steps_bb * n, t_cp, steps_cp * n),
                }
            )
        for env in (bb_random, bb_long, cp):
            env.close()
    return rows


# ---------------------------------------------------------------------------- 3. a 90 s episode
def bench_episode(repeats: int, reference: str = "sine") -> dict[str, Any]:
    """One 90 s episode of the pid_lqr agent (behind its CBF filter) on ``reference``."""
    env = gym.make("BallBeam-v0", reference=reference)
    try:
        from agents import AgentContext, make

        agent = make("pid_lqr", AgentContext.from_env_config(env.unwrapped.config))
        label = "pid_lqr (agents.make, CBF safety filter on)"
    except Exception as exc:  # noqa: BLE001 - the agents package may be absent
        agent = _StandIn(env)
        label = f"stand-in fixed-gain LQR (control.dlqr), agents.make('pid_lqr') unavailable: {exc!r}"

    def episode() -> tuple[list, float]:
        obs, _ = env.reset(seed=0)
        if hasattr(agent, "reset"):
            agent.reset()
        actions, total, done = [], 0.0, False
        while not done:
            action, _ = agent.predict(obs, deterministic=True)
            actions.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            done = terminated or truncated
        return actions, info["episode_cost"]["total"]

    actions, score = episode()

    def replay() -> None:  # the env's share: the same actions without the agent
        env.reset(seed=0)
        for a in actions:
            env.step(a)

    t_full, t_env = _interleaved([episode, replay], repeats)
    return {
        "agent": label,
        "reference": reference,
        "steps": len(actions),
        "score": score,
        "full": (statistics.median(w for w, _ in t_full), statistics.median(c for _, c in t_full)),
        "env": (statistics.median(w for w, _ in t_env), statistics.median(c for _, c in t_env)),
    }


class _StandIn:
    """A fixed-gain discrete LQR on the EKF estimate (used only if the agents are absent)."""

    def __init__(self, env: gym.Env):
        import control
        from scipy.linalg import expm

        from ballbeam_env import dynamics

        cfg = env.unwrapped.config
        A, B = dynamics.linearize(cfg.plant_params)
        M = expm(np.block([[A, B], [np.zeros((1, 5))]]) * cfg.dt)
        K, _, _ = control.dlqr(M[:4, :4], M[:4, 4:], np.diag([1800.0, 1.0, 1.0, 0.01]), np.array([[5.0]]))
        self.K = np.asarray(K)[0]
        self.ref = cfg.observation.ref.start

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        e = obs[:4].copy()
        e[0] -= obs[self.ref]
        return np.clip(np.array([-self.K @ e], np.float32), -10, 10), None


# ---------------------------------------------------------------------------- 4. first call
FIRST_CALL = """
import time
w, c = time.perf_counter(), time.process_time()
import gymnasium as gym
import ballbeam_env
env = gym.make("BallBeam-v0")
env.reset(seed=0)
env.step(env.action_space.sample())
print(time.perf_counter() - w, time.process_time() - c)
"""


def bench_first_call(repeats: int) -> list[tuple[float, float]]:
    """Wall and CPU s of a fresh process's imports, first ``gym.make``, reset and step (measured
    inside the process, so the interpreter's own start is not counted)."""
    out = []
    for _ in range(repeats):
        proc = subprocess.run([sys.executable, "-c", FIRST_CALL], capture_output=True, text=True, check=True)
        wall, cpu = (float(v) for v in proc.stdout.split())
        out.append((wall, cpu))
    return out


# ---------------------------------------------------------------------------- 5. PPO
def bench_ppo(sizes: list[int], total: int) -> list[dict[str, Any]]:
    """PPO (SB3 ``MlpPolicy``, n_steps 256, 4 epochs, one torch thread) on the native vector env
    at each batch size: frames/s of training and of rollout collection, and the share of the run
    spent inside the env's ``step`` (the rest is the policy and the learner)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from ballbeam_train.sb3 import make_sb3_vec_env

    torch.set_num_threads(1)

    class RolloutClock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollout = 0.0
            self._t = 0.0

        def _on_rollout_start(self) -> None:
            self._t = time.process_time()

        def _on_rollout_end(self) -> None:
            self.rollout += time.process_time() - self._t

        def _on_step(self) -> bool:
            return True

    rows = []
    for n_envs in sizes:
        venv = make_sb3_vec_env(n_envs, seed=0)
        inner = venv.venv if hasattr(venv, "venv") else venv
        clock = {"env": 0.0}
        step_wait = inner.step_wait

        def timed_step_wait(step_wait=step_wait, clock=clock):
            c = time.process_time()
            out = step_wait()
            clock["env"] += time.process_time() - c
            return out

        inner.step_wait = timed_step_wait
        n_steps = max(16, 4096 // n_envs)
        model = PPO(
            "MlpPolicy",
            venv,
            n_steps=n_steps,
            batch_size=min(256, n_steps * n_envs),
            n_epochs=4,
            device="cpu",
            seed=0,
            verbose=0,
        )
        rollout = RolloutClock()
        w, c = time.perf_counter(), time.process_time()
        model.learn(total, callback=rollout)
        wall, cpu = time.perf_counter() - w, time.process_time() - c
        frames = model.num_timesteps
        rows.append(
            {
                "n_envs": n_envs,
                "n_steps": n_steps,
                "frames": frames,
                "fps": frames / wall,
                "fps_cpu": frames / cpu,
                "rollout_fps_cpu": frames / max(rollout.rollout, 1e-9),
                "env_share": clock["env"] / cpu,
            }
        )
        venv.close()
    return rows


# ---------------------------------------------------------------------------- 6. profile
KERNELS = (
    "plant_batch",
    "observe_batch",
    "saturate",
    "_fill_segments",
    "ekf_batch",
    "vector_step",
    "vector_start",
    "vector_write",
    "ended_costs",
    "_random_tables",
    "_segment_counts",
)
_CATEGORIES = (
    ("integration (dynamics.step_components, SimBackend, sensors)", ("dynamics.py", "sim.py", "sensors.py")),
    ("EKF (observer.py)", ("observer.py",)),
    ("reference and preview (references.py, reference_grid.py)", ("references.py", "reference_grid.py")),
    ("Gymnasium wrappers", ("gymnasium",)),
    (
        "env: score, observation, info, checks (env.py, vector_env.py, core.py, scoring.py)",
        ("env.py", "vector_env.py", "core.py", "scoring.py"),
    ),
)


def _categorise(stats: pstats.Stats) -> list[tuple[str, float]]:
    totals: dict[str, float] = {}
    for (filename, _, func), (_, _, tottime, _, _) in stats.stats.items():  # type: ignore[attr-defined]
        cat = "NumPy/builtins called from these"
        if func in KERNELS:
            totals["compiled kernels (plant, EKF, observation, score, reference fill)"] = (
                totals.get("compiled kernels (plant, EKF, observation, score, reference fill)", 0.0) + tottime
            )
            continue
        for name, keys in _CATEGORIES:
            if any(k in filename for k in keys):
                cat = name
                break
        if filename == "~":
            cat = "NumPy/builtins called from these"
        totals[cat] = totals.get(cat, 0.0) + tottime
    grand = sum(totals.values())
    return sorted(((k, v / grand) for k, v in totals.items()), key=lambda kv: -kv[1])


def profile(steps: int, n_vec: int, vec_steps: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    env = gym.make("BallBeam-v0", x0=[0.0, 0.0, 0.0, 0.0])
    env.reset(seed=0)
    a = np.zeros(1, np.float32)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        env.step(a)
    prof.disable()
    st = pstats.Stats(prof)
    out["single"] = _categorise(st)
    out["single_top"] = _top(st, 8)
    venv = gym.make_vec("BallBeam-v0", num_envs=n_vec, x0=[0.0, 0.0, 0.0, 0.0])
    venv.reset(seed=0)
    av = np.zeros((n_vec, 1), np.float32)
    for _ in range(5):
        venv.step(av)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(vec_steps):
        venv.step(av)
    prof.disable()
    st = pstats.Stats(prof)
    out["vector"] = _categorise(st)
    out["vector_top"] = _top(st, 8)
    venv = gym.make_vec("BallBeam-v0", num_envs=n_vec)  # random actions: resets and new references
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = [rng.uniform(-10, 10, (n_vec, 1)).astype(np.float32) for _ in range(16)]
    for i in range(20):
        venv.step(acts[i % 16])
    prof = cProfile.Profile()
    prof.enable()
    for i in range(vec_steps):
        venv.step(acts[i % 16])
    prof.disable()
    st = pstats.Stats(prof)
    out["vector_random"] = _categorise(st)
    out["vector_random_top"] = _top(st, 8)
    return out


def _top(stats: pstats.Stats, n: int) -> list[tuple[str, float]]:
    items = []
    grand = sum(v[2] for v in stats.stats.values())  # type: ignore[attr-defined]
    for (filename, _line, func), (_, _, tottime, _, _) in stats.stats.items():  # type: ignore[attr-defined]
        short = os.path.basename(filename) if filename != "~" else ""
        items.append((f"{short}:{func}" if short else func, tottime / grand))
    return sorted(items, key=lambda kv: -kv[1])[:n]


# ---------------------------------------------------------------------------- report
def _cpu_ns_per_env_step(row: dict[str, Any]) -> float:
    return 1e9 / row["bb"][1]


def _print_vector(vector: list[dict[str, Any]]) -> None:
    print("### Vector env: `gym.make_vec(..., num_envs=N)`, both native (`vector_entry_point`)\n")
    print(
        "| N | BallBeam-v0 case | BallBeam-v0 env-steps/s (wall / CPU) | CartPole-v1 env-steps/s "
        "(wall / CPU) | ratio (wall / CPU) | BallBeam CPU ns per env-step | CPU us per vector step |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in vector:
        ns = _cpu_ns_per_env_step(r)
        print(
            f"| {r['n']} | {r['case']} | {_fmt_rate(r['bb'][0])} / {_fmt_rate(r['bb'][1])} | "
            f"{_fmt_rate(r['cp'][0])} / {_fmt_rate(r['cp'][1])} | {r['ratio'][0]:.2f} / {r['ratio'][1]:.2f} | "
            f"{ns:.0f} | {ns * r['n'] / 1e3:.1f} |"
        )
    print()


def _print_ppo(ppo: list[dict[str, Any]], total: int) -> None:
    print(
        f"### PPO training on the native vector env (stable-baselines3 MlpPolicy, {total} frames, "
        "n_steps 4096 / N, batch 256, 4 epochs, one torch thread)\n"
    )
    print(
        "| N (envs) | frames | training frames/s (wall / CPU) | rollout frames/s (CPU) | env share of the CPU time |"
    )
    print("|---|---|---|---|---|")
    for r in ppo:
        print(
            f"| {r['n_envs']} | {r['frames']} | {r['fps']:.0f} / {r['fps_cpu']:.0f} | "
            f"{r['rollout_fps_cpu']:.0f} | {100 * r['env_share']:.0f}% |"
        )
    bound = [r["n_envs"] for r in ppo if r["env_share"] < 0.5]
    print(
        "\nLearner-bound (the env under half the time) at N = "
        + (", ".join(str(n) for n in bound) if bound else "none of these")
        + ".\n"
    )


def _targets(single, vector, first, ep) -> list[tuple[str, str, bool | None]]:
    """The issue's targets: (target, measured, met; None: judged against an earlier run)."""
    out = []
    by = {(r["n"], r["case"]): r for r in vector}
    r = by.get((1024, "random actions"))
    if r:
        out.append(
            (
                "vector env N = 1024, random actions: >= 0.5x CartPole (CPU)",
                f"{r['ratio'][1]:.2f}x",
                r["ratio"][1] >= 0.5,
            )
        )
    for case in ("random actions", "0 V, level start"):
        lo, hi = by.get((256, case)), by.get((4096, case))
        if lo and hi:
            flat = _cpu_ns_per_env_step(hi) / _cpu_ns_per_env_step(lo)
            out.append(
                (
                    f"per-env cost flat from N = 256 to 4096 ({case})",
                    f"{flat:.2f} (cost at 4096 / cost at 256)",
                    flat <= 1.15,
                )
            )
    for case in ("random actions", "0 V, level start"):
        r = by.get((16, case))
        if r:
            us = _cpu_ns_per_env_step(r) * 16 / 1e3
            out.append((f"vector step at N = 16 under 20 us ({case}, CPU)", f"{us:.1f} us", us < 20.0))
    rs = single[0]
    out.append(
        ("single env >= 0.5x CartPole (random actions, CPU)", f"{rs['ratio'][1]:.2f}x", rs["ratio"][1] >= 0.5)
    )
    cpu = statistics.median(c for _, c in first)
    out.append(("fresh process: first gym.make + step under about 2 s (CPU)", f"{cpu:.2f} s", cpu < 2.0))
    out.append(
        (
            "90 s classical episode (pid_lqr + CBF filter), CPU: as before or faster",
            f"{ep['full'][1]:.3f} s",
            None,
        )
    )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats and a shorter PPO run")
    p.add_argument("--no-ppo", action="store_true", help="skip the PPO runs")
    p.add_argument("--sizes", type=int, nargs="+", default=[16, 256, 1024, 4096], help="vector env sizes")
    p.add_argument("--ppo-sizes", type=int, nargs="+", default=[16, 64, 256], help="PPO batch sizes (envs)")
    p.add_argument(
        "--ppo-frames", type=int, default=None, help="PPO frames per size (default 50000, quick 8192)"
    )
    args = p.parse_args(argv)
    quick = args.quick
    repeats = 3 if quick else 7
    rng = np.random.default_rng(0)
    print("## Speed\n")
    print(
        f"Command: `python benchmarks/speed.py{' --quick' if quick else ''}`; load average "
        f"(1/5/15 min) at the start {_load()}.\n"
    )
    info = machine()
    print("Machine: " + "; ".join(f"{k} {v}" for k, v in info.items()) + ".\n")
    sys.stdout.flush()

    single = bench_single(1000 if quick else 3000, repeats, rng)
    print("### One env: `gym.make` (PassiveEnvChecker, OrderEnforcing, TimeLimit included)\n")
    print(
        "| BallBeam-v0 case | BallBeam-v0 steps/s (wall / CPU) | CartPole-v1 steps/s (wall / CPU) "
        "| ratio (wall / CPU) |"
    )
    print("|---|---|---|---|")
    for r in single:
        print(
            f"| {r['case']} | {_fmt_rate(r['bb'][0])} / {_fmt_rate(r['bb'][1])} | "
            f"{_fmt_rate(r['cp'][0])} / {_fmt_rate(r['cp'][1])} | {r['ratio'][0]:.2f} / {r['ratio'][1]:.2f} |"
        )
    print()
    sys.stdout.flush()

    vector = bench_vector(args.sizes, 60_000 if quick else 200_000, repeats if not quick else 3, rng)
    _print_vector(vector)
    sys.stdout.flush()

    ep = bench_episode(2 if quick else 5)
    print("### One 90 s classical evaluation episode\n")
    print(
        f"Agent: {ep['agent']}; reference `{ep['reference']}`; {ep['steps']} steps; score "
        f"J_total = {ep['score']:.4f}.\n"
    )
    print("| | wall s | CPU s |")
    print("|---|---|---|")
    print(f"| whole episode (env + agent) | {ep['full'][0]:.3f} | {ep['full'][1]:.3f} |")
    print(f"| env only (the same actions replayed) | {ep['env'][0]:.3f} | {ep['env'][1]:.3f} |")
    print(
        f"| agent and safety filter (difference) | {ep['full'][0] - ep['env'][0]:.3f} | "
        f"{ep['full'][1] - ep['env'][1]:.3f} |"
    )
    print()
    sys.stdout.flush()

    first = bench_first_call(2 if quick else 3)
    print("### A fresh process: imports, first `gym.make`, reset and step\n")
    print("| run | wall s | CPU s |")
    print("|---|---|---|")
    for i, (w, c) in enumerate(first):
        print(f"| {i + 1} | {w:.2f} | {c:.2f} |")
    print()
    sys.stdout.flush()

    if not args.no_ppo:
        total = args.ppo_frames or (8192 if quick else 50_000)
        _print_ppo(bench_ppo(args.ppo_sizes, total), total)
        sys.stdout.flush()

    prof = profile(2000 if quick else 5000, 1024, 30 if quick else 100)
    print("### Where the time goes (cProfile, own time by module)\n")
    titles = (
        ("single", "one env through gym.make, 0 V from a level start"),
        ("vector", "vector env, N = 1024, 0 V from a level start"),
        ("vector_random", "vector env, N = 1024, random actions (resets included)"),
    )
    for key, title in titles:
        print(f"{title}: " + "; ".join(f"{name} {100 * share:.0f}%" for name, share in prof[key]) + ".")
        print("Top functions: " + ", ".join(f"{n} {100 * s:.0f}%" for n, s in prof[key + "_top"]) + ".\n")

    print("### Targets\n")
    print("| target | measured | met |")
    print("|---|---|---|")
    for target, measured, met in _targets(single, vector, first, ep):
        verdict = "compare with the run before" if met is None else "yes" if met else "**no**"
        print(f"| {target} | {measured} | {verdict} |")
    print()
    children = resource.getrusage(resource.RUSAGE_SELF)
    print(
        f"Load average at the end: {_load()}; this run used {children.ru_utime + children.ru_stime:.0f} CPU s."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
