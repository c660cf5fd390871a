"""Choose the braking barrier's decay rate by measurement: for each eta, the steady-following equilibrium, the
closed-loop invariance (Euler rollouts with adversarial leaders), and SUMO episodes (speed, merge rate, min time
headway, infeasible QPs, comfort), beside the paper barrier.

    python scripts/sweep_braking_eta.py                      # the table of docs/results.md
    python scripts/sweep_braking_eta.py --episodes 2 --rollouts 20 --etas 0.3,1.0   # a smoke run
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from marl_hss_sumo.shield import HybridSafetyShield, ShieldParams
from marl_hss_sumo.shield.barriers import stopping_excess
from marl_hss_sumo.shield.rollout import equilibrium_gap, follow

DT = 0.067  # SUMO's step for the requested 1/15 s


def adversarial_leaders(rng: np.random.Generator, n: int, steps: int, params: ShieldParams) -> np.ndarray:
    """Piecewise-constant leader accelerations in [a_min, a_max], switching 4 % of steps, a_min 30 % of the time."""
    accel = np.empty((n, steps))
    current = rng.uniform(params.a_min, params.a_max, n)
    for t in range(steps):
        fresh = np.where(rng.random(n) < 0.3, params.a_min, rng.uniform(params.a_min, params.a_max, n))
        current = np.where(rng.random(n) < 0.04, fresh, current)
        accel[:, t] = current
    return accel


def closed_loop(params: ShieldParams, rollouts: int, steps: int, seed: int) -> dict[str, float]:
    """Ego asking for a_max behind adversarial leaders, starting on or just inside the barrier's boundary."""
    shield = HybridSafetyShield(params)
    rng = np.random.default_rng(seed)
    v_ego, v_leader = rng.uniform(0, 35, rollouts), rng.uniform(0, 35, rollouts)
    gap = params.tau * v_ego + params.x_buff(DT) + rng.exponential(3.0, rollouts)
    if params.barrier == "braking":
        gap += stopping_excess(v_ego, v_leader, params)
    run = follow(shield, gap, v_ego, v_leader, adversarial_leaders(rng, rollouts, steps, params), DT)
    return {
        "steps": rollouts * steps,
        "infeasible": int(run.infeasible_steps.sum()),
        "collisions": int(run.collided.sum()),
        "min_th": float(run.min_headway[~run.collided].min(initial=math.inf)),  # the collided ones: counted
    }


def sumo_case(scenario: str, barrier: str, eta: float, policy: str, episodes: int, seed: int) -> dict:
    from marl_hss_sumo.audit import run_audit
    from marl_hss_sumo.env.merge_env import MergeEnv
    from marl_hss_sumo.scenario import load_scenario

    env = MergeEnv(load_scenario(scenario, [f"shield.barrier={barrier}", f"shield.braking_eta={eta}"]))
    try:
        return run_audit(env, policy, episodes, seed, comfort=True).as_dict()
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--etas", default="0.0325,0.3,0.6,1.0", help="braking_eta values, comma-separated")
    parser.add_argument("--scenario", default="moderate")
    parser.add_argument("--episodes", type=int, default=100, help="SUMO episodes per case")
    parser.add_argument("--seed", type=int, default=300, help="episode k uses seed SEED + k")
    parser.add_argument("--policies", default="aggressive,adversarial")
    parser.add_argument("--rollouts", type=int, default=2000, help="closed-loop pairs per eta")
    parser.add_argument("--steps", type=int, default=400, help="closed-loop steps per pair")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    etas = [float(e) for e in args.etas.split(",")]
    policies = args.policies.split(",")
    rows = [("paper", ShieldParams().eta)] + [("braking", eta) for eta in etas]
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        sumo = {
            (barrier, eta, policy): pool.submit(
                sumo_case,
                args.scenario,
                barrier,
                eta if barrier == "braking" else 1.0,
                policy,
                args.episodes,
                args.seed,
            )
            for barrier, eta in rows
            for policy in policies
        }
        loops = {
            (barrier, eta): closed_loop(
                ShieldParams(barrier=barrier, **({"braking_eta": eta} if barrier == "braking" else {})),
                args.rollouts,
                args.steps,
                args.seed,
            )
            for barrier, eta in rows
        }
        results = {key: future.result() for key, future in sumo.items()}
    print(
        f"`python scripts/sweep_braking_eta.py --etas {args.etas} --episodes {args.episodes} --seed {args.seed} "
        f"--rollouts {args.rollouts} --steps {args.steps}` ({time.perf_counter() - start:.0f} s; SUMO: "
        f"{args.scenario}, {args.episodes} episodes per policy; closed loop: {args.rollouts} × {args.steps} "
        "Euler steps, ego asking for a_max, adversarial leaders)\n"
    )
    head = (
        "| barrier | eta | gap / TH at 25 m/s | closed loop: infeasible, collisions, min TH (no collision) |"
    )
    for policy in policies:
        head += f" {policy}: speed, merge rate, min TH, infeasible, max decel, RMS jerk |"
    print(head)
    print("|" + "---|" * (4 + len(policies)))
    for barrier, eta in rows:
        params = ShieldParams(barrier=barrier, **({"braking_eta": eta} if barrier == "braking" else {}))
        gap = equilibrium_gap(HybridSafetyShield(params), 25.0, DT)
        loop = loops[(barrier, eta)]
        line = (
            f"| {barrier} | {eta:g} | {gap:.2f} m / {gap / 25.0:.3f} s | {loop['infeasible']}, {loop['collisions']}, "
            f"{loop['min_th']:.3f} s |"
        )
        for policy in policies:
            r = results[(barrier, eta, policy)]
            th = r["min_time_headway"]
            line += (
                f" {r['avg_speed']:.2f} m/s, {r['merge_rate']:.3f}, {th if th is not None else math.inf:.3f} s, "
                f"{r['infeasible_qps']}, {r['max_decel']:.1f} m/s², {r['rms_jerk']:.1f} m/s³ |"
            )
        print(line)


if __name__ == "__main__":
    main()
