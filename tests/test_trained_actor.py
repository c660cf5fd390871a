"""A checkpoint's actor on other traffic: ``evaluate``, ``stress --checkpoint`` and ``audit --policies trained:RUN``
play only the actor, so the agent count may differ from the training's; the observation and the actions may not.
All on the session's ``tiny_run`` (trained on light: at most 6 CAVs, so its critic takes a 6-car state)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.sumo

DENSE = "traffic.cav_count_draws=[[5, 6], [5, 6]]"  # 10-12 CAVs


def test_load_actor_gives_the_weights_mappo_plays(tiny_run):
    from marl_hss_sumo.marl.checkpoints import load_actor, load_checkpoint
    from marl_hss_sumo.marl.mappo import MAPPO, MAPPOConfig
    from marl_hss_sumo.marl.rollout import EnvSpec

    ckpt = load_checkpoint(tiny_run / "checkpoints" / "best.pt")
    agent = MAPPO(
        EnvSpec(**{**ckpt["env_spec"], "agents": tuple(ckpt["env_spec"]["agents"])}),
        MAPPOConfig.from_dict(ckpt["mappo_config"]),
    )
    agent.actor.load_state_dict(ckpt["agent"]["actor"])
    actor = load_actor(tiny_run)  # a run directory: its best checkpoint, and its config.json's observation
    assert actor.source.endswith("best.pt") and actor.observation["v_scale"] == 45.0
    assert len(actor.params) == len(agent.actor_params())
    for mine, theirs in zip(actor.params, agent.actor_params(), strict=True):
        assert mine.dtype == theirs.dtype and np.array_equal(mine, theirs)


def test_a_checkpoint_evaluates_on_more_cavs_than_it_trained_with(invoke, tiny_run_copy):
    trained_with = json.loads((tiny_run_copy / "manifest.json").read_text())["env_spec"]["agents"]
    assert len(trained_with) < 10
    result = invoke("evaluate", tiny_run_copy, "--scenario", "moderate", "--set", DENSE, "--episodes", "2",
                    "--fcd", "0", "--workers", "1", "--json")  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["scenario"] == "moderate" and summary["set"] == [DENSE]
    (folder,) = (tiny_run_copy / "evaluation").glob("best-on-moderate-*")
    episodes = pd.read_csv(folder / "episodes.csv")
    assert len(episodes) == 2 and episodes["n_agents"].between(10, 12).all(), episodes["n_agents"]
    assert "shield differs" not in result.stderr  # both use the paper's barrier


def test_another_scenarios_shield_is_named_and_how_to_keep_the_runs(invoke, tiny_run_copy):
    result = invoke("evaluate", tiny_run_copy, "--scenario", "light", "--set", "shield.barrier=braking",
                    "--episodes", "1", "--fcd", "0", "--workers", "1")  # fmt: skip
    assert result.returncode == 0, result.stderr
    note = " ".join(result.stderr.split())  # rich wraps the line
    assert "shield differs from the run's (barrier = 'braking' here, 'paper' in training)" in note
    assert "add --set shield.barrier=paper" in note


@pytest.mark.parametrize(
    "command, change, message",
    [
        (["evaluate", "{run}", "--workers", "1", "--fcd", "0"], "observation.neighbours=3",
         "observation has 24 features, the checkpoint's actor takes 30 (observation.neighbours = 3 here, 4 in"),
        (["stress", "--checkpoint", "{run}"], "observation.v_scale=40",
         "observation.v_scale = 40.0 here, 45.0 in training"),
        (["audit", "--policies", "trained:{run}", "--densities", "dense", "--barriers", "paper"],
         "observation.x_scale=100", "observation.x_scale = 100.0 here, 150.0 in training"),
    ],
)  # fmt: skip
def test_an_observation_unlike_the_trainings_is_one_line_naming_it(
    invoke, tiny_run, command, change, message
):
    result = invoke(*(arg.format(run=tiny_run) for arg in command), "--set", change, "--episodes", "1")
    assert result.returncode == 2, result.stdout
    assert message in result.stderr and "does not fit the actor of" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_stress_drives_the_cars_with_a_checkpoint(invoke, tiny_run):
    last = tiny_run / "checkpoints" / "last.pt"
    result = invoke("stress", "--checkpoint", last, "--set", DENSE, "--episodes", "1", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["policy"] == f"trained:{last}" and report["episodes"] == 1 and report["sim_steps"] > 0
    refused = invoke("stress", "--checkpoint", tiny_run, "--policy", "random")
    assert refused.returncode == 2 and "not both" in refused.stderr


def test_a_checkpoint_outside_a_run_is_refused_in_one_line(invoke, tiny_run, tmp_path):
    bare = tmp_path / "best.pt"
    bare.write_bytes((tiny_run / "checkpoints" / "best.pt").read_bytes())
    result = invoke("audit", "--policies", f"trained:{bare}")
    assert result.returncode == 2 and "lies in no run directory" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_audit_runs_trained_policies_beside_the_built_in_ones(invoke, tiny_run, tmp_path):
    out = tmp_path / "audit"
    greedy, sampling = f"trained:{tiny_run}", f"trained:{tiny_run}:stochastic"
    result = invoke("audit", "--episodes", "1", "--densities", "dense", "--barriers", "paper",
                    "--policies", f"aggressive,{greedy},{sampling}", "--workers", "1", "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    for policy in ("aggressive", greedy, sampling):
        assert f"| dense/paper/{policy} |" in result.stdout
    assert f"- {sampling}: {tiny_run / 'checkpoints' / 'best.pt'} (after" in result.stdout
    assert "stochastic)" in result.stdout and "greedy)" in result.stdout
    episodes = pd.read_csv(out / "episodes.csv")
    assert sorted(episodes["case"]) == sorted(f"dense/paper/{p}" for p in ("aggressive", greedy, sampling))
