"""Digests of seeded trajectories: did a refactor change what the env does?

    python scripts/dev/trajectory_digest.py [--episodes 3] [--out digest.json] [--compare before.json] [--set KEY=VALUE]

For each variant (shield paper / braking / none, both lane-change-heavy and random policies) it runs seeded
episodes and hashes, per variant, three streams separately so that a change can be located:

- ``trajectory``: every car's position, speed and lane after each policy step (what SUMO did);
- ``shield``: every agent's shield telemetry per step (interventions, infeasible, lane-change counters, TH);
- ``rewards``: the regional and local rewards and their terms, rounded to 12 significant digits (a different
  but equally exact exp/log may move the last bit; more than that is a real change);
- ``observations``: the observations, float32 bytes.

``--compare`` prints which streams differ from a digest recorded earlier (exit 1 if any differs). ``--set`` changes
a scenario key in every variant: does a setting that should change nothing but the speed change a trajectory?
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys

import numpy as np

from marl_hss_sumo.audit import make_policy
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.scenario import load_scenario

VARIANTS = (  # (barrier, solver, shield, policy)
    ("paper", "closed_form", "hss", "adversarial"),
    ("braking", "closed_form", "hss", "adversarial"),
    ("paper", "closed_form", "hss", "random"),
    ("paper", "cvxpy", "hss", "adversarial"),
    ("paper", "closed_form", "none", "random"),
)
SHIELD_KEYS = ("intervened", "infeasible", "lane_change_aborted", "lane_change_refused",
               "lane_change_committed_despite_check", "time_headway", "crash")  # fmt: skip


def digest_variant(
    barrier: str, solver: str, shield: str, policy: str, episodes: int, seed: int, extra: tuple[str, ...] = ()
) -> dict[str, str]:
    overrides = [f"shield.barrier={barrier}", f"shield.solver={solver}", *extra]
    env = MergeEnv(load_scenario("moderate", overrides), shield=shield)
    streams = {name: hashlib.sha256() for name in ("trajectory", "shield", "rewards", "observations")}
    try:
        for episode in range(episodes):
            act, rng = make_policy(policy), np.random.default_rng([seed, episode])
            obs, _ = env.reset(seed=seed + episode)
            while env.agents:
                obs, rewards, _, _, infos = env.step(act(env, rng))
                kin = env.sim.kinematics()
                streams["trajectory"].update(repr((kin.names, kin.x.tolist(), kin.y.tolist(),
                                                   kin.speed.tolist(), kin.lane.tolist())).encode())  # fmt: skip
                for agent in sorted(infos):
                    info = infos[agent]
                    streams["shield"].update(repr([agent] + [info[k] for k in SHIELD_KEYS]).encode())
                    values = [rewards[agent]] + [v for k, v in sorted(info.items()) if "reward" in k]
                    streams["rewards"].update(repr([f"{v:.12g}" for v in values]).encode())
                    streams["observations"].update(np.asarray(obs[agent], np.float32).tobytes())
            streams["shield"].update(repr(sorted(env.episode_metrics().items())).encode())
    finally:
        env.close()
    return {name: h.hexdigest()[:16] for name, h in streams.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=4200)
    parser.add_argument("--out", help="write the digest here (JSON)")
    parser.add_argument("--compare", help="a digest written earlier: report the streams that differ")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a scenario override")
    args = parser.parse_args(argv)
    result = {"/".join(variant): digest_variant(*variant, args.episodes, args.seed, tuple(args.set))
              for variant in VARIANTS}  # fmt: skip
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write(text + "\n")
    if args.compare:
        with open(args.compare) as handle:
            before = json.load(handle)
        differ = [f"{variant}: {stream}" for variant, streams in result.items()
                  for stream, value in streams.items() if before.get(variant, {}).get(stream) != value]  # fmt: skip
        print("differ:", ", ".join(differ) if differ else "none", file=sys.stderr)
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
