"""The examples of examples/: the env in other RL libraries, each run as a user would. ``e2e`` tier;
each skips when its library is absent (``pip install -e ".[sumo,test,sb3]"``, ``.[rllib]``, ``.[torchrl]``,
``.[benchmarl]``)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.sumo]

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = (
        module  # as an import would: its classes pickle by reference (BenchMARL pickles its task)
    )
    spec.loader.exec_module(module)
    return module


def test_supersuit_and_sb3_train_one_shared_ppo_policy():
    pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
    result = _example("sb3_supersuit_ppo").main(timesteps=2048)
    assert result["agents_per_env"] == 8  # every possible agent is one entry of the vector env
    assert result["timesteps"] >= 2048 and result["parameter_change"] > 0
    assert math.isfinite(result["value_loss"]) and result["actions_in_range"] == 1.0


@pytest.mark.xdist_group("ray")  # one Ray cluster at a time: under `--dist loadgroup` on one worker
def test_rllib_runs_a_ppo_iteration_with_one_shared_policy():
    pytest.importorskip("ray.rllib")
    pytest.importorskip("torch")
    result = _example("rllib_ppo").main(iterations=1, batch=200)
    assert result["iterations"] == 1 and result["env_steps"] >= 200
    assert result["shared_policy_steps"] == 8 * result["env_steps"]  # all 8 agents map to the shared policy
    assert (
        result["episodes"] >= 2 and result["episode_len_mean"] == 100
    )  # the shield: no crash, the time limit
    assert result["trained_steps"] > 0 and math.isfinite(result["policy_loss"] + result["vf_loss"])


def test_torchrl_checks_the_specs_and_collects_frames():
    pytest.importorskip("torchrl")
    result = _example("torchrl_collector").main(frames=600, frames_per_batch=200)
    assert result["frames"] == 600 and result["episodes"] == 6  # 100 policy steps each, the shield: no crash
    assert 4 * 600 <= result["active_agent_steps"] <= 8 * 600  # 4 to 8 cars in an episode of moderate
    assert math.isfinite(result["mean_reward"])


def test_benchmarl_trains_its_mappo_on_the_merge_task():
    pytest.importorskip("benchmarl")
    result = _example("benchmarl_mappo").main(frames=400, frames_per_batch=200)
    assert result["frames"] == 400 and result["iterations"] == 2  # 2 batches of 200 env steps (4 episodes)
    assert result["groups"] == {"cav": [f"cav_{i}" for i in range(8)]}  # one group, every possible agent
    assert math.isfinite(result["mean_return"])


def test_compare_benchmarl_puts_both_learners_on_the_same_frames_and_seeds(tmp_path):
    pytest.importorskip("benchmarl")
    import pandas as pd

    from marl_hss_sumo.marl.schedule import heldout_seeds

    spec = importlib.util.spec_from_file_location(
        "compare_benchmarl", EXAMPLES.parent / "scripts" / "compare_benchmarl.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "out"
    result = script.main(
        ["--frames", "400", "--frames-per-batch", "200", "--minibatch-iters", "1", "--minibatch-size", "100",
         "--episodes-per-update", "2", "--eval-episodes", "2", "--out", str(out), "--work", str(tmp_path / "w")]
    )  # fmt: skip
    assert [row["learner"] for row in result["table"]] == ["BenchMARL MAPPO", "marl-hss-sumo MAPPO"]
    assert result["benchmarl"]["train"]["frames"] == result["ours"]["train"]["frames"] == 400
    assert result["ours"]["train"]["episodes"] == 4
    heldout = pd.read_csv(out / "heldout.csv")
    for learner in ("benchmarl", "ours"):
        rows = heldout[heldout["learner"] == learner]
        assert rows["env_seed"].tolist() == heldout_seeds(2)
        assert result[learner]["heldout"]["reward_mean"] == pytest.approx(
            rows["reward"].mean(), rel=1e-4
        )  # the CSV keeps 6 digits
    assert "BenchMARL MAPPO" in (out / "table.md").read_text()
