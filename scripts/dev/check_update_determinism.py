"""Do fresh processes with the same seed end MAPPO updates with bit-identical weights?

    python scripts/dev/check_update_determinism.py [--processes 20] [--threads 1 2] [--updates 6]

Each process builds the same synthetic batch (20 episodes × 100 steps × 8 agents, the moderate scenario's
observation, state and action sizes), runs ``--updates`` MAPPO updates from seed 0 with ``torch.set_num_threads``
and prints a digest of the final actor and critic weights. The parent counts the distinct digests per thread
count: one digest means run-to-run reproducible; more than one is the known limitation described in
``marl_hss_sumo/marl/README.md``. It also reports the mean update time per thread count (same machine, same run).
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import time
from collections import Counter

SPEC = dict(n_agents=8, obs_dim=30, state_dim=57, n_actions=5, episodes=20, steps=100)


def child(threads: int, updates: int) -> None:
    import numpy as np
    import torch

    from marl_hss_sumo.marl.buffer import Trajectory
    from marl_hss_sumo.marl.mappo import MAPPO, MAPPOConfig
    from marl_hss_sumo.marl.rollout import EnvSpec

    torch.set_num_threads(threads)
    a, t = SPEC["n_agents"], SPEC["steps"]
    spec = EnvSpec(tuple(f"cav_{i}" for i in range(a)), SPEC["obs_dim"], SPEC["state_dim"], SPEC["n_actions"])
    rng = np.random.default_rng(0)
    last = np.r_[np.zeros((t - 1, a), bool), np.ones((1, a), bool)]
    batch = [
        Trajectory(
            rng.normal(size=(t + 1, a, spec.obs_dim)).astype(np.float32),
            rng.normal(size=(t + 1, spec.state_dim)).astype(np.float32),
            rng.integers(0, spec.n_actions, (t, a)),
            np.full((t, a), -1.6, np.float32),
            rng.normal(size=(t, a)).astype(np.float32),
            np.ones((t, a), bool),
            np.zeros((t, a), bool),
            last,
        )
        for _ in range(SPEC["episodes"])
    ]
    agent = MAPPO(spec, MAPPOConfig(), seed=0)
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(batch)
    seconds = (time.perf_counter() - start) / updates
    digest = hashlib.sha256()
    for p in [*agent.actor.parameters(), *agent.critic.parameters()]:
        digest.update(p.detach().numpy().tobytes())
    print(digest.hexdigest()[:16], f"{seconds:.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--processes", type=int, default=20, help="fresh processes per thread count")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to check")
    parser.add_argument("--updates", type=int, default=6, help="MAPPO updates per process")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.updates)
        return
    for threads in args.threads:
        digests: Counter[str] = Counter()
        seconds = []
        for _ in range(args.processes):
            cmd = [sys.executable, __file__, "--child", str(threads), "--updates", str(args.updates)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.split()
            digests[out[0]] += 1
            seconds.append(float(out[1]))
        counts = ", ".join(f"{d}: {n}" for d, n in digests.most_common())
        print(
            f"torch threads {threads}: {len(digests)} distinct weight digest(s) over {args.processes} processes "
            f"({counts}); mean update {1e3 * sum(seconds) / len(seconds):.0f} ms"
        )


if __name__ == "__main__":
    main()
