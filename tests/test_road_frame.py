"""The topology works in the road's frame: cars in one lane see each other at any distance on every section
(ramp straight, converging section, acceleration lane, main road), measured along the lane by SUMO itself."""

from __future__ import annotations

import numpy as np
import pytest

from marl_hss_sumo.env.merge_env import IDLE, SLOWER, MergeEnv
from marl_hss_sumo.env.state import NONE
from marl_hss_sumo.env.topology import snapshot_neighbours
from marl_hss_sumo.scenario import Spawn, load_scenario
from marl_hss_sumo.sumo import network as road

pytestmark = pytest.mark.sumo

# the two lanes of this road, as SUMO's lane sequences (a ramp car's lane runs on into the acceleration lane)
RAMP_LANE = (f"{road.RAMP_IN}_0", f"{road.RAMP_MERGE}_0", road.ACCEL_LANE)
MAIN_LANE = (f"{road.MAIN_IN}_0", f"{road.MERGE}_1", f"{road.MAIN_OUT}_0")


@pytest.fixture(scope="module")
def env():
    env = MergeEnv(load_scenario("moderate", ["shield.barrier=braking"]), shield="hss")
    yield env
    env.close()


def _along_lane(env: MergeEnv) -> tuple[list[int], np.ndarray]:
    """(lane family: 0 main, 1 ramp/acceleration lane; distance along that lane from its start) per car, from
    SUMO's lane ids and lane positions: the ground truth the topology must reproduce."""
    net = env.sim.geometry
    snap = env.sim.snapshot()
    offsets = {
        RAMP_LANE[0]: 0.0,
        RAMP_LANE[1]: road.RAMP_STRAIGHT_END_X,
        RAMP_LANE[2]: road.RAMP_STRAIGHT_END_X + float(net.ramp_arc[-1]),
        MAIN_LANE[0]: 0.0,
        MAIN_LANE[1]: road.MERGE_START_X,
        MAIN_LANE[2]: road.MERGE_END_X,
    }
    family = [0 if lane in MAIN_LANE else 1 for lane in snap.lane_ids]
    assert all(lane in offsets for lane in snap.lane_ids), snap.lane_ids  # no car on a junction
    return family, np.array(
        [offsets[lane] + pos for lane, pos in zip(snap.lane_ids, snap.lane_pos, strict=True)]
    )


def _leaders(env: MergeEnv) -> list[int]:
    return snapshot_neighbours(env.road_constants, env.sim.kinematics())["leader"].tolist()


def _spread(rng: np.random.Generator, low: float, high: float, count: int, spacing: float) -> list[float]:
    """``count`` centres in [low, high] at least ``spacing`` apart."""
    slots = np.sort(rng.choice(int((high - low) // spacing), size=count, replace=False))
    return (low + slots * spacing + rng.uniform(0.0, spacing - 6.0, count)).tolist()


def test_ramp_lane_is_one_band_of_the_road_frame(env):
    spawns = [Spawn(True, x, 20.0) for x in (30.0, 150.0, 235.0, 262.0, 290.0, 318.0, 360.0)]
    env.reset(seed=0, options={"spawns": spawns})
    y = env.sim.kinematics().y
    np.testing.assert_allclose(y, road.ACCEL_LANE_Y, atol=0.05)


def test_two_ramp_cars_on_the_converging_section_60_m_apart(env):
    # the rear car, much faster, is 60 m behind: in world y the two cars' bands do not overlap (1.6 m apart)
    env.reset(seed=0, options={"spawns": [Spawn(True, 235.0, 28.0), Spawn(True, 295.0, 12.0)]})
    rear, front = env.agents
    assert _leaders(env) == [1, NONE]
    min_th, intervened = np.inf, 0
    for _ in range(60):
        if not env.agents:
            break
        _, _, terminated, _, infos = env.step({rear: IDLE, front: SLOWER})
        assert not any(info["crash"] for info in infos.values())
        if rear in infos:
            min_th = min(min_th, infos[rear]["time_headway"])
            intervened += infos[rear]["intervened"]
    assert intervened > 0  # the shield held the rear car back
    assert min_th >= env.shield.params.tau - 0.01


@pytest.mark.parametrize("seed", range(40))
def test_leader_is_the_nearest_car_ahead_in_the_same_lane_along_the_lane(env, seed):
    rng = np.random.default_rng(seed)
    n_main = int(rng.integers(1, 7))
    n_ramp = int(rng.integers(1, 9 - n_main))
    main = _spread(rng, 3.0, 900.0, n_main, 12.0)
    ramp = _spread(rng, 3.0, 410.0, n_ramp, 12.0)
    spawns = [Spawn(False, x, 20.0) for x in main] + [Spawn(True, x, 20.0) for x in ramp]
    env.reset(seed=seed, options={"spawns": spawns})
    family, along = _along_lane(env)
    expected = []
    for i in range(len(along)):
        ahead = [j for j in range(len(along)) if family[j] == family[i] and along[j] > along[i]]
        expected.append(min(ahead, key=lambda j: along[j]) if ahead else NONE)
    assert _leaders(env) == expected
