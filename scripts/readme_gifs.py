"""The README's GIFs: a shielded merge, an unsafe-baseline crash and a shielded merge among human drivers, cropped
to the merge area.

    python scripts/readme_gifs.py [--out docs/img] [--steps 100] [--only mixed_merge.gif]

The same episodes as `marl-hss-sumo stress --scenario moderate --policy aggressive --episodes 1 --video 1` with
`--barrier braking --seed 3` and with `--shield none --seed 7`, and as `marl-hss-sumo stress --scenario
mixed-moderate --barrier braking --policy aggressive --episodes 1 --seed 10 --video 1` (half of the cars human
drivers, SUMO's Krauss/SL2015, drawn grey), drawn by the env's own top-down renderer over x = 180-620 m at a larger
scale; the last frame is held for a second.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from marl_hss_sumo.audit import make_policy
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.render import TopDown, write_video
from marl_hss_sumo.scenario import load_scenario

EPISODES = (  # (file, scenario, overrides, shield, seed)
    ("shielded_merge.gif", "moderate", ["shield.barrier=braking"], "hss", 3),
    ("unsafe_crash.gif", "moderate", [], "none", 7),
    ("mixed_merge.gif", "mixed-moderate", ["shield.barrier=braking"], "hss", 10),
)


def frames_of(
    scenario: str, overrides: list[str], shield: str, seed: int, steps: int
) -> tuple[list[np.ndarray], float]:
    env = MergeEnv(load_scenario(scenario, overrides), shield=shield)
    try:
        env.reset(seed=seed)
        view = TopDown(env.sim.geometry.ramp_x, env.sim.geometry.ramp_y, x_range=(180.0, 620.0), px_per_m=1.8)
        act, rng = make_policy("aggressive"), np.random.default_rng([seed])
        frames = [view.render(env.frame_state())]
        while env.agents and len(frames) <= steps:
            env.step(act(env, rng))
            frames.append(view.render(env.frame_state()))
        return frames, env.metadata["render_fps"]
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    parser.add_argument("--steps", type=int, default=100, help="at most this many policy steps per episode")
    parser.add_argument("--only", choices=[e[0] for e in EPISODES], help="write this GIF alone")
    args = parser.parse_args(argv)
    for name, scenario, overrides, shield, seed in EPISODES:
        if args.only and name != args.only:
            continue
        frames, fps = frames_of(scenario, overrides, shield, seed, args.steps)
        steps, hold = len(frames) - 1, int(fps)
        frames += [frames[-1]] * hold  # hold the last frame (the crash) for a second
        path = args.out / name
        write_video(frames, path, fps)
        print(f"{path}: {len(frames)} frames ({steps} policy steps + 1, the last held {hold} more), "
              f"{path.stat().st_size / 1e3:.0f} kB")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
