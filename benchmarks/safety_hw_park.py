"""The hardware-like safety test parked behind the filter, with and without its rest estimate.

Runs ``preview_vc_hw`` on ``safety_hw`` (the filter of the preset, ``rest_estimate`` on, and the
same with it off) and draws the ball's true position, the EKF's estimate the filter would see, and
the voltage sent: with the EKF's estimate at rest the filter pulses each time the estimate's noise
crosses its 0.18 m wall or turns its speed away from it; with the rest estimate it is quiet
(``docs/agents.md``, "The rig's start set").

    python benchmarks/safety_hw_park.py                      # seed 0, 40 s, docs/img/safety_hw_park.png
    python benchmarks/safety_hw_park.py --seed 9000 --duration 90 --out park.png
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def run(seed: int, duration: float, rest: bool) -> dict[str, np.ndarray]:
    """One run; its samples (time, true and estimated position, voltage), cost and rest steps."""
    import gymnasium as gym

    import agents
    import ballbeam_env  # noqa: F401 - registers BallBeam-v0
    from agents.base import AgentContext
    from agents.rollout import run_episode
    from ballbeam_eval.scenarios import resolve_scenarios

    env = gym.make("BallBeam-v0", **dict(resolve_scenarios(["safety_hw"])[0].env, duration=duration))
    agent = agents.make(
        "preview_vc_hw",
        context=AgentContext.from_env_config(env.unwrapped.config),
        safety={"rest_estimate": rest},
    )
    z_hat: list[float] = []
    episode = run_episode(agent, env, seed=seed, on_sample=lambda info: z_hat.append(info["estimate"][0]))
    env.close()
    return {
        "t": episode.t,
        "z": episode.z,
        "z_hat": np.array(z_hat),
        "u": episode.u,
        "cost": np.array(episode.cost["total"]),
        "at_rest": np.array(agent.stats["at_rest"]),
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=40.0, help="s (default 40)")
    ap.add_argument("--out", type=Path, default=Path("docs/img/safety_hw_park.png"))
    args = ap.parse_args(argv)
    if not 1.0 <= args.duration <= 90.0:
        ap.error(f"--duration must be within [1, 90] s, got {args.duration}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {rest: run(args.seed, args.duration, rest) for rest in (False, True)}
    fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True, sharey="row")
    for col, rest in enumerate((False, True)):
        r = runs[rest]
        top, bottom = axes[0, col], axes[1, col]
        top.plot(r["t"], r["z_hat"], color="0.7", lw=0.6, label="EKF estimate")
        top.plot(r["t"], r["z"], color="C0", lw=1.5, label="ball (true)")
        top.axhline(0.18, color="C3", ls="--", lw=1, label="filter's wall 0.18 m")
        top.axhline(0.19, color="k", ls=":", lw=1, label="reference and score's bound 0.19 m")
        top.set_ylim(0.14, 0.195)
        name = "rest estimate on (the preset)" if rest else "rest estimate off"
        top.set_title(
            f"{name}: J = {float(r['cost']):.3f} over {args.duration:g} s, at rest {int(r['at_rest'])} steps"
        )
        bottom.plot(r["t"], r["u"], color="C2", lw=0.8)
        bottom.set_xlabel("t, s")
        bottom.set_ylim(-3.0, 3.0)
    axes[0, 0].set_ylabel("z, m")
    axes[1, 0].set_ylabel("voltage sent, V")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"preview_vc_hw on safety_hw, seed {args.seed}, behind the CBF filter")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(
        f"wrote {args.out}: J = {float(runs[False]['cost']):.4f} (off), {float(runs[True]['cost']):.4f} (on)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
