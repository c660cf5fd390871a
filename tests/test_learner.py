"""The learner registry: what the trainer, the settings and the sweep ask instead of naming an algorithm."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import torch

from marl_hss_sumo import sweep as sw
from marl_hss_sumo.marl import learner as registry
from marl_hss_sumo.marl.checkpoints import load_actor, load_checkpoint
from marl_hss_sumo.marl.mappo import MAPPO, MAPPOConfig
from marl_hss_sumo.marl.mappo_actor import NumpyActor
from marl_hss_sumo.marl.rollout import EnvSpec
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.marl.toy_env import CueMatchEnv, make_cue_match_env
from marl_hss_sumo.marl.trainer import resume, train
from marl_hss_sumo.scenario import TRAINING_SECTIONS, ScenarioError
from marl_hss_sumo.settings import resolve


def test_the_registry_lists_mappo_as_its_default():
    assert "mappo" in registry.learner_names() and registry.DEFAULT == "mappo"
    assert registry.learner_class("mappo") is MAPPO and registry.config_class("mappo") is MAPPOConfig
    assert registry.learner_of(MAPPOConfig(epochs=2)) == "mappo"
    assert {"learner", "train", *registry.learner_names()} == set(TRAINING_SECTIONS)


def test_an_unknown_learner_is_an_error_listing_the_registered_ones():
    with pytest.raises(registry.UnknownLearner, match=r"unknown learner 'nope'; registered learners: mappo"):
        registry.learner_class("nope")
    with pytest.raises(
        ScenarioError, match=r"--set learner=nope: unknown learner 'nope'; registered learners: mappo"
    ):
        resolve("light", ["learner=nope"])
    with pytest.raises(registry.UnknownLearner, match="the config of no registered learner"):
        registry.learner_of(TrainConfig())


def test_learner_is_a_setting_and_its_keys_are_under_its_name():
    default, spelled_out = (
        resolve("light", ["mappo.epochs=3"]),
        resolve("light", ["learner=mappo", "mappo.epochs=3"]),
    )
    assert (
        default == spelled_out
        and default.learner == "mappo"
        and default.learner_config == MAPPOConfig(epochs=3)
    )
    with pytest.raises(ScenarioError, match=r"known keys here: name, .*learner, mappo\.\*, train\.\*"):
        resolve("light", ["mapo.epochs=3"])


def test_mappo_is_a_learner():
    spec = EnvSpec.from_env(CueMatchEnv())
    agent = MAPPO(spec, MAPPOConfig(), seed=0)
    for name in ("rollout_policy", "act", "update", "state_dict", "load_state_dict", "policy_from_state"):
        assert callable(getattr(agent, name)), name
    policy = agent.rollout_policy()
    assert isinstance(policy, NumpyActor) and isinstance(pickle.loads(pickle.dumps(policy)), NumpyActor)
    obs = np.random.default_rng(0).normal(size=(3, spec.obs_dim)).astype(np.float32)
    greedy, _ = agent.act(obs, np.random.default_rng(0), True)
    rebuilt = MAPPO.policy_from_state(spec, MAPPOConfig(), agent.state_dict())
    assert np.array_equal(rebuilt.act(obs, np.random.default_rng(0), True)[0], greedy)
    for mine, theirs in zip(rebuilt.params, agent.actor_params(), strict=True):
        assert np.array_equal(mine, theirs)


# The default cell's settings and key as computed before the registry: a running sweep names its cells by them.
DEFAULT_CELL_SETTINGS_SHA256 = "4b9de7c0b564db58b58bb04645867d4f07159357259479e607d6a47243d1b3cf"
DEFAULT_CELL_KEYS = {  # at version 0.3.0
    ("light", "hss", 0, ("shield.barrier=paper",)): "6c5e6a0978",
    ("moderate", "none", 1, ()): "ec3f5687b7",
    ("light", "hss", 0, ("mappo.epochs=4", "shield.barrier=braking")): "48b214ff20",
}


def test_the_settings_and_key_of_a_default_cell_are_unchanged(monkeypatch):
    settings = sw.Cell("light", "hss", 0, ("shield.barrier=paper",)).settings()
    assert (
        hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()
        == DEFAULT_CELL_SETTINGS_SHA256
    )
    monkeypatch.setattr(sw, "__version__", "0.3.0")
    for (scenario, shield, seed, overrides), key in DEFAULT_CELL_KEYS.items():
        assert sw.Cell(scenario, shield, seed, overrides).key() == key
    assert sw.Cell("light", "hss", 0, ("learner=mappo", "shield.barrier=paper")).key() == "6c5e6a0978"


def test_a_run_records_its_learner_and_a_run_from_before_the_registry_resumes(tmp_path):
    run = tmp_path / "run"
    cfg = TrainConfig(episodes=8, episodes_per_update=4, eval_every=8, eval_episodes=2, run_dir=str(run))
    train(make_cue_match_env, MAPPOConfig(epochs=1), cfg)
    config = json.loads((run / "config.json").read_text())
    assert config["learner"] == "mappo" and config["mappo"]["epochs"] == 1
    ckpt = load_checkpoint(run / "checkpoints" / "last.pt")
    assert ckpt["learner"] == "mappo" and ckpt["mappo_config"]["epochs"] == 1
    # as written before there was a choice: no "learner" anywhere
    del config["learner"]
    (run / "config.json").write_text(json.dumps(config))
    for name in ("last.pt", "best.pt"):
        old = load_checkpoint(run / "checkpoints" / name)
        del old["learner"]
        torch.save(old, run / "checkpoints" / name)
    assert load_actor(run).episodes_done == 8
    result = resume(run, make_cue_match_env, episodes=12)
    assert result.status == "completed" and result.episodes_done == 12
