"""BenchMARL's MAPPO against this repository's MAPPO on one scenario, at equal environment steps.

    pip install -e ".[sumo,benchmarl]"
    python scripts/compare_benchmarl.py --frames 60000 [--scenario moderate] [--out docs/results/benchmarl]

A frame is one policy step of the whole env (an episode is 100). In order:

1. BenchMARL's MAPPO (examples/benchmarl_mappo.py's ``MergeTask``, shield hss) trains for ``--frames`` frames with
   BenchMARL's defaults (6000 frames a batch, 45 × 15 minibatches of 400, lr 5e-5, MLP 256 × 256 Tanh) except
   what the env needs: one env per worker (libsumo runs one simulation per process), no BenchMARL evaluation or
   rendering, the csv logger only.
2. ``marl-hss-sumo train --scenario S --episodes N --workers 1 --eval-episodes 0`` trains ours for the same
   frames (N = BenchMARL's frames / 100; no intermediate evaluations, as BenchMARL runs none).
3. Both greedy policies play the same held-out env seeds (``heldout_seeds``, 100 by default) on the scenario's
   ``MergeEnv`` (the paper's varying agent set): ours through ``evaluate_checkpoint`` on its last checkpoint,
   BenchMARL's through the same ``run_episode`` with its actor's argmax. ``reward`` is therefore the same quantity
   for both, the one our evaluation reports: per episode, the sum over policy steps of the mean reward of the
   CAVs that acted in that step. The other columns are the env's ``episode_metrics()`` as ``summarize`` reduces
   them.

Both learners run with ``--torch-threads`` torch threads (default 1: on a loaded 2-core machine, two threads
slowed BenchMARL's per-step policy forward 3×). Wall time is each training's own, start-up included, evaluation
excluded. Writes ``table.md``, ``summary.json`` and ``heldout.csv`` (one row per held-out episode) to ``--out``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from marl_hss_sumo.env.merge_env import env_from_config
from marl_hss_sumo.marl.evaluation import evaluate_checkpoint, summarize
from marl_hss_sumo.marl.rollout import EnvSpec, run_episode
from marl_hss_sumo.marl.run_dir import read_run_config
from marl_hss_sumo.marl.schedule import heldout_seeds

ROOT = Path(__file__).resolve().parent.parent
EPISODE_STEPS = 100


def _example():
    """examples/benchmarl_mappo.py as a module (examples/ is no package)."""
    spec = importlib.util.spec_from_file_location("benchmarl_mappo", ROOT / "examples" / "benchmarl_mappo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # BenchMARL pickles the task, whose class must be importable by name
    spec.loader.exec_module(module)
    return module


class BenchmarlActor:
    """BenchMARL's trained policy with the ``act_rows`` of :class:`~marl_hss_sumo.marl.rollout.NumpyActor`, so that
    ``run_episode`` plays it as it plays ours. Greedy only: the mode of its (unmasked) categorical, i.e. the argmax
    of its logits. Its actor shares one MLP over the agents, each row on its own, so rows are padded to whole
    groups of the task's agents."""

    def __init__(self, experiment: Any):
        ((self.group, agents),) = experiment.group_map.items()
        self.n_agents = len(agents)
        self.n_actions = int(experiment.action_spec[self.group, "action"].space.n)
        self.policy = experiment.policy

    def act_rows(self, obs, counts, rngs, deterministic):
        if not deterministic:
            raise ValueError("BenchmarlActor plays greedy only")
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        rows, width = obs.shape
        padded = np.zeros((-(-rows // self.n_agents) * self.n_agents, width), np.float32)
        padded[:rows] = obs
        x = torch.from_numpy(padded).reshape(-1, self.n_agents, width)
        mask = torch.ones(
            (*x.shape[:2], self.n_actions), dtype=torch.bool
        )  # every action open: an acting CAV's
        td = TensorDict(
            {(self.group, "observation"): x, (self.group, "action_mask"): mask}, batch_size=[len(x)]
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(td)
        actions = out[(self.group, "action")].reshape(-1)[:rows].numpy().astype(np.int64)
        return actions, np.zeros(rows, np.float32)


def play_heldout(actor: Any, env_factory: Any, seeds: list[int]) -> tuple[pd.DataFrame, dict[str, float]]:
    """``evaluate_checkpoint``'s episodes for a policy that is not a checkpoint: one greedy ``run_episode`` per
    seed, rows as ``evaluate_checkpoint`` gives them, reduced by ``summarize``."""
    env = env_factory()
    try:
        spec = EnvSpec.from_env(env)
        rows = []
        for i, seed in enumerate(seeds):
            _, metrics = run_episode(env, actor, seed, deterministic=True, spec=spec, record=False)
            rows.append({"eval_episode": i, "env_seed": int(seed), **metrics})
    finally:
        env.close()
    df = pd.DataFrame(rows)
    return df, summarize(df)


def train_benchmarl(args: argparse.Namespace, folder: Path) -> tuple[Any, dict[str, Any]]:
    example = _example()
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    experiment = example.make_experiment(
        args.frames, args.frames_per_batch, args.scenario, seed=args.seed, folder=str(folder),
        minibatch_iters=args.minibatch_iters, minibatch_size=args.minibatch_size,
    )  # fmt: skip
    experiment.run()
    wall = time.perf_counter() - t0
    config = experiment.config
    return experiment, {
        "frames": int(experiment.total_frames),
        "iterations": int(experiment.n_iters_performed),
        "wall_s": wall,
        "loop_s": float(experiment.total_time),
        "frames_per_batch": int(config.on_policy_collected_frames_per_batch),
        "minibatch_iters": int(config.on_policy_n_minibatch_iters),
        "minibatch_size": int(config.on_policy_minibatch_size),
        "lr": float(config.lr),
        "last_batch_mean_return_benchmarl": float(experiment.mean_return),
    }


def train_ours(args: argparse.Namespace, episodes: int, folder: Path) -> tuple[Path, dict[str, Any]]:
    cli = shutil.which("marl-hss-sumo", path=str(Path(sys.executable).parent)) or shutil.which(
        "marl-hss-sumo"
    )
    if cli is None:
        raise SystemExit("marl-hss-sumo is not on PATH: pip install -e '.[sumo]' in this environment")
    command = [
        cli, "train", "--scenario", args.scenario, "--shield", "hss", "--seed", str(args.seed),
        "--episodes", str(episodes), "--workers", "1", "--eval-episodes", "0", "--out", str(folder),
        "--name", "ours", "--set", f"train.torch_threads={args.torch_threads}",
    ]  # fmt: skip
    if args.episodes_per_update is not None:
        command += ["--episodes-per-update", str(args.episodes_per_update)]
    t0 = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    run = folder / "ours"
    episodes_log = pd.read_csv(run / "metrics" / "episodes.csv")
    return run, {
        "frames": int(episodes_log["length"].sum()),
        "episodes": int(len(episodes_log)),
        "wall_s": wall,
        "loop_s": float(episodes_log["time_s"].iloc[-1]),
        "command": " ".join(["marl-hss-sumo", *command[1:]]),
    }


def _row(name: str, train: dict[str, Any], summary: dict[str, float]) -> dict[str, Any]:
    n = summary["episodes"]
    return {
        "learner": name,
        "frames": train["frames"],
        "wall time [s]": round(train["wall_s"]),
        "frames/s": round(train["frames"] / train["wall_s"], 1),
        "reward": f"{summary['reward_mean']:.1f} ± {summary['reward_se']:.1f}",
        "avg speed [m/s]": round(summary["avg_speed_mean"], 2),
        "crashed / 100": round(100 * summary["crash_count"] / n, 1),
        "min TH [s]": round(summary["min_time_headway_min"], 3),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--frames", type=int, default=60_000, help="BenchMARL's max_n_frames (a whole batch ends it)"
    )
    parser.add_argument("--scenario", default="moderate")
    parser.add_argument("--seed", type=int, default=0, help="both learners' seed")
    parser.add_argument("--eval-episodes", type=int, default=100, help="held-out seeds heldout_seeds(N)")
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "benchmarl")
    parser.add_argument(
        "--work", type=Path, default=None, help="keep both runs here (default: a temporary folder)"
    )
    # for a small test only; left out, BenchMARL's and our defaults
    parser.add_argument("--frames-per-batch", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--minibatch-iters", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--minibatch-size", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--episodes-per-update", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    torch.set_num_threads(args.torch_threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.torch_threads))
    work = args.work or Path(tempfile.mkdtemp(prefix="compare_benchmarl_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", (DeprecationWarning, UserWarning))
            experiment, bm_train = train_benchmarl(args, work / "benchmarl")
        print(f"BenchMARL: {bm_train['frames']} frames in {bm_train['wall_s']:.0f} s", flush=True)
        episodes = bm_train["frames"] // EPISODE_STEPS
        run, our_train = train_ours(args, episodes, work)
        print(f"ours: {our_train['frames']} frames in {our_train['wall_s']:.0f} s", flush=True)

        factory = partial(env_from_config, read_run_config(run)["run"]["scenario"], "hss")
        seeds = heldout_seeds(args.eval_episodes)
        our_df, our_summary = evaluate_checkpoint(
            run / "checkpoints" / "last.pt", factory, seeds, deterministic=True
        )
        bm_df, bm_summary = play_heldout(BenchmarlActor(experiment), factory, seeds)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)

    rows = [
        _row("BenchMARL MAPPO", bm_train, bm_summary),
        _row("marl-hss-sumo MAPPO", our_train, our_summary),
    ]
    table = pd.DataFrame(rows).to_markdown(index=False)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table + "\n")
    heldout = pd.concat([bm_df.assign(learner="benchmarl"), our_df.assign(learner="ours")], ignore_index=True)
    heldout.to_csv(args.out / "heldout.csv", index=False, float_format="%.6g")
    result = {
        "scenario": args.scenario,
        "seed": args.seed,
        "torch_threads": args.torch_threads,
        "heldout_seeds": [seeds[0], seeds[-1]] if seeds else [],
        "reward": "per episode: sum over policy steps of the mean reward of the CAVs that acted (run_episode)",
        "benchmarl": {"train": bm_train, "heldout": bm_summary},
        "ours": {"train": our_train, "heldout": our_summary},
        "table": rows,
    }
    (args.out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    print(table)
    return result


if __name__ == "__main__":
    main()
