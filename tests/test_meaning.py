"""Tests that pin meaning, computed by hand: reward terms with their signs, and a golden observation."""

from __future__ import annotations

import numpy as np
import pytest

from marl_hss_sumo.env import reward, state
from marl_hss_sumo.env.observation import FEATURES
from marl_hss_sumo.env.reward import TERMS, reward_constants
from marl_hss_sumo.scenario import RewardConfig, Spawn, load_scenario
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN

W = reward_constants(
    RewardConfig()
)  # the paper's weights: w_c 200, w_v 1, w_h 4, w_m 4, tau_h 0.5 s, 10-30 m/s


def _terms(speed=25.0, x=200.0, accel_lane=False, gap=1e9, crashed=False):
    """The reward kernel's terms for one car whose centre is at ``x``."""
    cars = np.zeros(1, state.CAR)
    cars["speed"], cars["lane"], cars["headway_gap"], cars["leader"] = (
        speed,
        ACCEL if accel_lane else MAIN,
        gap,
        state.NONE,
    )
    cars["follower"] = cars["ahead"] = cars["behind"] = state.NONE
    road = np.zeros(1, state.ROAD)[0]
    road["accel"] = ACCEL
    terms, local, regional = reward.rewards(W, road, cars, np.array([0]), np.array([crashed]), np.array([x]))
    assert local[0] == regional[0] == pytest.approx(terms[:, 0].sum())  # alone: its own reward
    return {k: float(v) for k, v in zip(TERMS, terms[:, 0], strict=True)}


def test_a_crash_costs_w_c():
    assert _terms(crashed=True)["collision"] == -200.0
    assert _terms(crashed=False)["collision"] == 0.0


def test_the_merging_lane_term_is_minus_w_m_at_the_lane_end_and_zero_off_the_lane():
    assert _terms(x=420.0, accel_lane=True)["merging_lane"] == pytest.approx(-4.0)
    assert _terms(x=420.0 - np.sqrt(1000.0), accel_lane=True)["merging_lane"] == pytest.approx(-4.0 / np.e)
    assert _terms(x=420.0, accel_lane=False)["merging_lane"] == 0.0


@pytest.mark.parametrize(
    ("speed", "expected"), [(30.0, 1.0), (35.0, 1.0), (20.0, 0.5), (10.0, 0.0), (5.0, 0.0)]
)
def test_the_speed_term_maps_10_to_30_m_s_onto_0_to_w_v(speed, expected):
    assert _terms(speed=speed)["high_speed"] == pytest.approx(expected)


def test_the_headway_term_is_zero_at_tau_h_v_and_minus_w_h_one_e_fold_closer():
    v = 25.0
    assert _terms(speed=v, gap=0.5 * v)["headway"] == pytest.approx(0.0, abs=1e-12)
    assert _terms(speed=v, gap=2.0 * 0.5 * v)["headway"] == 0.0  # farther than tau_h·v: no cost
    assert _terms(speed=v, gap=0.5 * v / np.e)["headway"] == pytest.approx(-4.0)


@pytest.mark.sumo
def test_a_golden_observation_of_a_hand_placed_scene():
    from marl_hss_sumo.env.merge_env import MergeEnv

    env = MergeEnv(load_scenario("moderate"), shield="hss")
    try:
        # centres: the ego on the main road at 100 m, a slower car 30 m ahead, a ramp car 10 m behind on the straight
        # ramp (world y = -12.5, road frame -6), and a car 300 m ahead, beyond the 180 m perception range
        spawns = [
            Spawn(False, 100.0, 25.0),
            Spawn(False, 130.0, 20.0),
            Spawn(False, 400.0, 25.0),
            Spawn(True, 90.0, 25.0),
        ]
        observations, _ = env.reset(seed=0, options={"spawns": spawns})
        named = [
            "present",
            "x",
            "y",
            "vx",
            "vy",
            "heading",
        ]  # by name: a feature added later has its own column
        ego = observations["cav_0"].reshape(5, len(FEATURES))[:, [FEATURES.index(name) for name in named]]
        expected = np.array(
            [
                [1, 100 / 150, -2 / 12, 25 / 45, 0, 0],  # the ego, absolute: [present, x, y, vx, vy, heading]
                [1, -10 / 150, -4 / 12, 0, 0, 0],  # the ramp car, nearest in |dx|, relative to the ego
                [1, 30 / 150, 0, -5 / 45, 0, 0],  # the car ahead
                [0, 0, 0, 0, 0, 0],  # the far car is not seen
                [0, 0, 0, 0, 0, 0],
            ]
        )
        np.testing.assert_allclose(ego, expected, atol=1e-5)
    finally:
        env.close()
