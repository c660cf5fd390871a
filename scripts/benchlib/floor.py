"""The floor under the 20,000-episode schedule on this machine: what SUMO alone and the MAPPO updates alone cost.

    python scripts/bench.py floor [--episodes 10] [--rounds 3] [--cores 2] [--learner 2x5 ...] [--copies 10 ...]

In one process, alternating over ``--rounds`` (the machine's speed drifts; the best round of each is reported):

  bare SUMO   the SUMO commands of shielded episodes replayed through libsumo with nothing else (``bench env``'s (a)),
              µs per SUMO step; and the same with ``simulation.lateral_resolution`` = the lane width (one sublane
              per lane), which leaves every trajectory as it is (``scripts/dev/trajectory_digest.py --set``)
  env         ``MergeEnv`` with the shield, the same episodes with random actions (``bench env``'s (c))
  rollout     ``run_episode`` with the untrained actor: env + policy + trajectory, what a worker does one episode
              at a time; and with each ``--copies`` K, ``run_batch`` playing K of the episodes side by side in one
              SUMO (what a worker does with ``train --copies K``)
  update      one MAPPO update on a batch of 20 of those episodes (``episodes_per_update``), with the trainer's
              2 torch threads, and with 1 (do the 2 threads use both cores?); and with each ``--learner``
              EPOCHSxMINIBATCHES (a cheaper PPO update: ``--set mappo.epochs=E --set mappo.minibatches=M``)
  products    the matrix products of that update alone (every linear layer's forward, weight gradient and input
              gradient, at the minibatch's size, with torch's GEMM and the trainer's threads): the arithmetic that
              any implementation of this update does, and the rate this machine does it at

on the moderate scenario's own CAV draws. Then the schedule (20,000 training + 2,000 evaluation episodes of at most
300 SUMO steps; 1,000 updates) at those costs: SUMO alone on ``--cores`` cores, plus the updates, which occupy
every core (synchronous PPO: the next batch needs the new weights), is the floor of any implementation of this
algorithm with this SUMO configuration here. Episodes end early on a crash; a learning policy is shielded and
seldom crashes, so 300 steps per episode is what the schedule costs.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from benchlib.episodes import run_env_episodes
from benchlib.replay import record_commands, replay_bare
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.marl.mappo import MAPPO, MAPPOConfig
from marl_hss_sumo.marl.rollout import EnvSpec, NumpyActor, run_batch
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.scenario import load_scenario

TRAIN = TrainConfig()
SCHEDULE_EPISODES = TRAIN.episodes + TRAIN.episodes // TRAIN.eval_every * TRAIN.eval_episodes
UPDATES = TRAIN.episodes // TRAIN.episodes_per_update
STEPS_PER_EPISODE = 300  # 100 policy steps × 3 SUMO steps
LANE_WIDTH_RESOLUTION = "simulation.lateral_resolution=3.2"  # one sublane per lane


def rollout_cost(seeds: list[int], copies: int = 1) -> tuple[float, int, list, EnvSpec]:
    """Seconds and SUMO steps of ``run_batch`` over ``seeds``, ``copies`` at a time (1: ``run_episode``, one at a
    time), and their trajectories (a batch for the update) with the env's spec."""
    env = MergeEnv(load_scenario("moderate"), shield="hss", copies=copies)
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    run_batch(env, policy, seeds[:copies], spec=spec)  # warm-up
    start, results = time.perf_counter(), []
    for first in range(0, len(seeds), copies):
        part = seeds[first : first + copies]
        rng_seeds = [(0, 0, first + k) for k in range(len(part))]
        results += run_batch(env, policy, part, episode_rng_seeds=rng_seeds, spec=spec)
    seconds = time.perf_counter() - start
    steps = sum(int(m["length"]) for _, m in results) * env.scenario.simulation.policy_period
    env.close()
    return seconds, steps, [t for t, _ in results], spec


def update_cost(
    spec: EnvSpec, batch: list, threads: int, repeats: int = 3, config: MAPPOConfig | None = None
) -> float:
    torch.set_num_threads(threads)
    agent = MAPPO(spec, config or MAPPOConfig(), seed=0)
    agent.update(batch)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        agent.update(batch)
        best = min(best, time.perf_counter() - start)
    return best


def products_cost(agent: MAPPO, rows: int, threads: int, repeats: int = 5) -> tuple[float, float]:
    """Seconds and floating-point operations of the matrix products of one minibatch of ``rows`` samples, forward
    and backward through the actor and the critic, as autograd does them (``F.linear``'s ``x @ W.T``, then
    ``grad.T @ x`` and ``grad @ W``; the first layer's input needs no gradient). Best of ``repeats``."""
    torch.set_num_threads(threads)
    products = []
    for net in (agent.actor, agent.critic):
        for k, layer in enumerate(m for m in net if isinstance(m, torch.nn.Linear)):
            x, weight = (
                torch.randn(rows, layer.in_features),
                torch.randn(layer.out_features, layer.in_features),
            )
            grad = torch.randn(rows, layer.out_features)
            products += [(x, weight.t()), (grad.t(), x)] + ([(grad, weight)] if k else [])
    flops = sum(2.0 * a.shape[0] * a.shape[1] * b.shape[1] for a, b in products)
    best = float("inf")
    for _ in range(repeats + 1):  # the first pass warms up
        start = time.perf_counter()
        for a, b in products:
            torch.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return best, flops


def run(
    episodes: int = 10,
    rounds: int = 3,
    cores: int = 2,
    learner: Sequence[str] = ("2x5",),
    copies: Sequence[int] = (10,),
) -> None:
    """``learner``: cheaper updates to price, EPOCHSxMINIBATCHES; ``copies``: episodes side by side to price the
    rollout at."""
    learners = [parse_learner(text) for text in learner]
    scenario = load_scenario("moderate")
    seeds = list(range(episodes))
    commands = record_commands(scenario, seeds)
    batch_seeds = list(range(1000, 1000 + TRAIN.episodes_per_update))
    coarse = load_scenario("moderate", [LANE_WIDTH_RESOLUTION])
    batched = [f"rollout_x{k}" for k in copies]
    best = dict.fromkeys(("bare", "bare_coarse", "env", "rollout", *batched), float("inf"))
    for _ in range(rounds):
        bare = replay_bare(scenario, seeds, commands)
        best["bare"] = min(best["bare"], bare["step_s"] / bare["sim_steps"])
        bare = replay_bare(coarse, seeds, commands)
        best["bare_coarse"] = min(best["bare_coarse"], bare["step_s"] / bare["sim_steps"])
        env = MergeEnv(scenario, shield="hss")
        shielded = run_env_episodes(env, seeds)
        env.close()
        best["env"] = min(best["env"], shielded["step_s"] / shielded["sim_steps"])
        seconds, steps, _, _ = rollout_cost(seeds)
        best["rollout"] = min(best["rollout"], seconds / steps)
        for k, key in zip(copies, batched, strict=True):
            seconds, steps, _, _ = rollout_cost(seeds, k)
            best[key] = min(best[key], seconds / steps)
    _, _, batch, spec = rollout_cost(batch_seeds)
    update = {threads: update_cost(spec, batch, threads) for threads in (TRAIN.torch_threads, 1)}
    cheaper = [
        (parsed, update_cost(spec, batch, TRAIN.torch_threads, config=MAPPOConfig(**parsed)))
        for parsed in learners
    ]
    samples = sum(int(t.alive.sum()) for t in batch)
    default = MAPPOConfig()
    passes = default.epochs * default.minibatches  # minibatch passes per update
    pass_s, pass_flops = products_cost(
        MAPPO(spec, default), -(-samples // default.minibatches), TRAIN.torch_threads
    )
    products_s, products_flops = passes * pass_s, passes * pass_flops

    us = {key: value * 1e6 for key, value in best.items()}
    print(f"moderate, drawn CAV counts, best of {rounds} rounds of {episodes} episodes\n")
    print("| part | cost | × bare SUMO |\n|---|---|---|")
    rows = (("bare", "bare SUMO"), ("bare_coarse", f"bare SUMO, {LANE_WIDTH_RESOLUTION}"),
            ("env", "env with the shield"), ("rollout", "rollout (env + policy + trajectory)"),
            *((key, f"rollout, {k} episodes side by side") for k, key in zip(copies, batched, strict=True)))  # fmt: skip
    for key, label in rows:
        print(f"| {label} | {us[key]:.1f} µs per SUMO step | {us[key] / us['bare']:.2f} |")
    print(f"| update, {TRAIN.torch_threads} threads | {update[TRAIN.torch_threads] * 1e3:.0f} ms per batch of "
          f"{TRAIN.episodes_per_update} episodes ({samples:,} samples) | |")  # fmt: skip
    print(f"| update, 1 thread | {update[1] * 1e3:.0f} ms ({update[1] / update[TRAIN.torch_threads]:.2f}× the "
          f"{TRAIN.torch_threads}-thread time) | |")  # fmt: skip
    for parsed, seconds in cheaper:
        print(f"| update, {learner_label(parsed)} | {seconds * 1e3:.0f} ms "
              f"({seconds / update[TRAIN.torch_threads]:.2f}× the default's) | |")  # fmt: skip
    print(f"| the default update's matrix products alone, {TRAIN.torch_threads} threads | {products_s * 1e3:.0f} ms "
          f"({products_flops / 1e9:.1f} GFLOP at {products_flops / products_s / 1e9:.0f} GFLOP/s; the update takes "
          f"{update[TRAIN.torch_threads] / products_s:.2f}× them) | |")  # fmt: skip
    print()

    sumo_steps = SCHEDULE_EPISODES * STEPS_PER_EPISODE
    sumo_s = sumo_steps * best["bare"] / cores
    rollout_s = sumo_steps * best["rollout"] / cores
    updates_s = UPDATES * update[TRAIN.torch_threads]
    print(f"the schedule: {SCHEDULE_EPISODES:,} episodes × {STEPS_PER_EPISODE} SUMO steps = {sumo_steps / 1e6:.1f} M "
          f"SUMO steps, {UPDATES:,} updates, on {cores} cores:")  # fmt: skip
    coarse_s = sumo_steps * best["bare_coarse"] / cores
    print(f"  SUMO alone                {sumo_s:7.0f} s  ({coarse_s:.0f} s with {LANE_WIDTH_RESOLUTION})")
    print(f"  updates alone             {updates_s:7.0f} s  (their matrix products alone "
          f"{UPDATES * products_s:.0f} s)")  # fmt: skip
    print(
        f"  floor (SUMO + updates)    {sumo_s + updates_s:7.0f} s  ({(sumo_s + updates_s) / 300:.2f}× the 5-minute target)"
    )
    arithmetic_s = sumo_s + UPDATES * products_s
    print(f"  SUMO + the products alone {arithmetic_s:7.0f} s  ({arithmetic_s / 300:.2f}× the target: the default "
          "learner's arithmetic at this machine's GEMM rate, with nothing else)")  # fmt: skip
    print(f"  at this code's costs      {rollout_s + updates_s:7.0f} s  (rollouts {rollout_s:.0f} s + updates; no "
          "process start-up, logging or waiting)")  # fmt: skip
    for k, key in zip(copies, batched, strict=True):
        side_s = sumo_steps * best[key] / cores
        print(
            f"  with {k} side by side      {side_s + updates_s:7.0f} s  (rollouts {side_s:.0f} s + updates)"
        )
    for parsed, seconds in cheaper:
        floor = sumo_s + UPDATES * seconds
        print(f"  floor with {learner_label(parsed)}: {floor:.0f} s ({floor / 300:.2f}× the target); at this "
              f"code's costs {rollout_s + UPDATES * seconds:.0f} s")  # fmt: skip


def parse_learner(text: str) -> dict[str, int]:
    """``"2x5"`` -> ``{"epochs": 2, "minibatches": 5}``."""
    try:
        epochs, minibatches = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--learner {text!r}: expected EPOCHSxMINIBATCHES, e.g. 2x5") from None
    return {"epochs": epochs, "minibatches": minibatches}


def learner_label(learner: dict[str, int]) -> str:
    return f"epochs={learner['epochs']} minibatches={learner['minibatches']}"
