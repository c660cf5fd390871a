"""Envs and shields survive pickling: vector envs and spawned workers copy an env with cloudpickle.

A copy is the env as built (its constructor's arguments and its seed generator): it plays every episode as the
original does, to the bit."""

from __future__ import annotations

import copy
import hashlib
import multiprocessing
import pickle

import cloudpickle
import numpy as np
import pytest

from marl_hss_sumo.env.merge_env import FASTER, LANE_LEFT, MergeEnv
from marl_hss_sumo.scenario import load_scenario
from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams

pytestmark = pytest.mark.sumo

CONFIGURATIONS = [  # (shield, scenario overrides): every shield and solver the env offers
    ("hss", ("shield.barrier=paper", "shield.solver=closed_form")),
    ("hss", ("shield.barrier=braking", "shield.solver=closed_form")),
    ("hss", ("shield.barrier=paper", "shield.solver=cvxpy")),
    ("hss", ("shield.barrier=braking", "shield.solver=cvxpy", "shield.cvxpy_mode=problem")),
    ("none", ()),
]


def _play(env: MergeEnv, seed: int, steps: int = 12) -> str:
    """A digest of ``steps`` policy steps from ``reset(seed)`` (observations, rewards, flags, shield counters)."""
    digest = hashlib.sha256()
    obs, _ = env.reset(seed=seed)
    for a in sorted(obs):
        digest.update(np.asarray(obs[a], np.float32).tobytes())
    for step in range(steps):
        if not env.agents:
            break
        actions = {a: LANE_LEFT if env.merge_possible(a) else (FASTER + step % 2) for a in env.agents}
        obs, rewards, terminated, truncated, infos = env.step(actions)
        for a in sorted(obs):
            digest.update(np.asarray(obs[a], np.float32).tobytes())
            digest.update(repr((rewards[a], terminated[a], truncated[a], infos[a]["intervened"])).encode())
    digest.update(repr(sorted(env.episode_metrics().items())).encode())
    return digest.hexdigest()


@pytest.mark.parametrize(
    ("shield", "overrides"), CONFIGURATIONS, ids=[" ".join((s, *o)) for s, o in CONFIGURATIONS]
)
def test_a_cloudpickled_env_plays_as_the_original(shield, overrides):
    env = MergeEnv(load_scenario("light", list(overrides)), shield=shield, seed=11)
    try:
        played = _play(env, 4)  # the shield's caches (records, cvxpy problems) are filled now
        blob = cloudpickle.dumps(env)
        unseeded = env.reset()[0]  # a seed drawn from the generator: the copy carries it as it was pickled
        again = _play(env, 4)
    finally:
        env.close()
    assert again == played
    clone = cloudpickle.loads(blob)
    try:
        assert clone.scenario == env.scenario and clone.shield_mode == shield
        assert _play(clone, 4) == played
        clone_unseeded = clone.reset()[0]  # the generator's state came along: the same seed drawn
        assert clone_unseeded.keys() == unseeded.keys()
        assert all(np.array_equal(clone_unseeded[a], unseeded[a]) for a in unseeded)
    finally:
        clone.close()


def test_a_copy_of_an_env_is_fresh_and_owns_its_own_simulation():
    env = MergeEnv("light")
    try:
        env.reset(seed=2)
        env.step({a: FASTER for a in env.agents})
        playing, now = list(env.agents), env.sim.time
        clone = copy.deepcopy(env)
        assert clone.agents == [] and clone.sim is not env.sim
        with pytest.raises(RuntimeError, match="no episode yet"):
            clone.step({})
        env.step({a: FASTER for a in env.agents})  # the original's episode goes on, untouched by the copy
        assert env.agents == playing and env.sim.time == pytest.approx(now + 3 * env.dt)
    finally:
        env.close()


def test_a_shield_pickles_with_its_caches_and_certifies_the_same():
    shield = HybridSafetyShield(ShieldParams(solver="cvxpy", barrier="braking"))
    state = NeighbourState(
        v=np.array([30.0, 25.0]), lead_gap=np.array([8.0, 40.0]), lead_v=np.array([20.0, 25.0])
    )
    before = shield.certify(state, np.array([31.0, 26.0]), 0.067)
    assert shield._programs  # the cvxpy problem (and its Clarabel solver) is cached
    for clone in (pickle.loads(pickle.dumps(shield)), cloudpickle.loads(cloudpickle.dumps(shield))):
        assert clone.params == shield.params and not clone._programs
        after = clone.certify(state, np.array([31.0, 26.0]), 0.067)
        np.testing.assert_array_equal(after.v_safe, before.v_safe)
        np.testing.assert_array_equal(after.intervened, before.intervened)


def _play_pickled(blob: bytes) -> str:
    """In a spawned process: the env from its pickle, one episode's first steps."""
    env = cloudpickle.loads(blob)
    try:
        return _play(env, 9)
    finally:
        env.close()


def test_an_env_pickled_into_a_spawned_process_plays_as_here():
    env = MergeEnv("moderate", shield="hss")
    blob = cloudpickle.dumps(env)
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        there = pool.apply(_play_pickled, (blob,))
    try:
        assert _play(env, 9) == there
    finally:
        env.close()
