"""The neighbour search on hand-placed scenes (no SUMO): who is whose leader, follower, target-lane neighbour,
which lanes a car moving sideways occupies, and who sees the dead end."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_hss_sumo.env import motion, state, topology
from marl_hss_sumo.env.state import NONE
from marl_hss_sumo.jit import record
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN, RAMP

MAIN_Y, ACCEL_Y, WALL_X = -2.0, -6.0, 420.0
ROAD = record(
    state.ROAD, half_width=1.0, wall_x=WALL_X, band_hi=-4.0, accel_y=ACCEL_Y, main_y=MAIN_Y, ramp=RAMP,
    main=MAIN, accel=ACCEL, gain=1.0, a_min=-12.5, a_max=6.0, dt=1 / 15, min_speed=0.1, settle=0.05, reach=180.0,
)  # fmt: skip


def search(x, y, lane_changes=(), followers=True):
    """``lane_changes``: (car, target, goal, origin) tuples."""
    n = len(x)
    cars = np.zeros(n, state.CAR)
    cars["x"], cars["y"], cars["length"] = x, y, 5.0
    changes = np.full(n, np.nan, state.LANE_CHANGE)
    for car, target, goal, origin in lane_changes:
        changes[car] = (target, goal, origin)
    out = np.empty(n, topology.TOPOLOGY)
    topology.neighbours(ROAD, cars, changes, np.arange(n), followers, out)
    return out


def test_a_platoon_leads_and_follows_bumper_to_bumper():
    topo = search([100.0, 130.0, 160.0], [MAIN_Y] * 3)
    assert topo["leader"].tolist() == [1, 2, NONE] and topo["follower"].tolist() == [NONE, 0, 1]
    assert topo["leader_gap"].tolist() == [25.0, 25.0, math.inf]  # front bumper to the leader's rear: 30 - 5
    assert topo["physical_gap"].tolist() == topo["leader_gap"].tolist()


def test_the_other_lane_is_not_in_the_path():
    topo = search([100.0, 120.0], [MAIN_Y, ACCEL_Y])
    assert topo["leader"].tolist() == [NONE, NONE]


def test_a_car_moving_sideways_occupies_both_lanes_and_watches_both_leaders():
    # car 0 left the acceleration lane for the main lane and is halfway; car 1 follows in the main lane, car 2 in
    # the acceleration lane; car 3 leads in the main lane, car 4 in the acceleration lane
    x = [200.0, 180.0, 170.0, 240.0, 230.0]
    y = [-4.0, MAIN_Y, ACCEL_Y, MAIN_Y, ACCEL_Y]
    topo = search(x, y, [(0, MAIN_Y, MAIN_Y, ACCEL_Y)])
    assert topo["leader"][1] == 0 and topo["leader"][2] == 0  # both followers see it
    assert topo["origin_leader"][0] == 4 and topo["goal_leader"][0] == 3
    assert topo["origin_gap"][0] == 25.0 and topo["goal_gap"][0] == 35.0
    assert topo["physical_gap"][1] == 15.0  # bodies overlap too: the car is straddling the border


def test_a_requested_lane_change_finds_the_target_lane_lead_and_rear():
    x = [200.0, 230.0, 185.0, 260.0]
    y = [ACCEL_Y, MAIN_Y, MAIN_Y, ACCEL_Y]
    topo = search(x, y, [(0, MAIN_Y, np.nan, ACCEL_Y)])
    assert topo["target_lead"][0] == 1 and topo["target_lead_gap"][0] == 25.0
    assert topo["target_rear"][0] == 2 and topo["target_rear_gap"][0] == 10.0  # its rear to their front
    assert topo["leader"][0] == 3  # its own lane's leader is unchanged
    assert topo["target_lead"][3] == NONE  # only cars that request a change are searched


@pytest.mark.parametrize(
    ("y", "change", "sees"),
    [
        (ACCEL_Y, None, True),  # on the acceleration lane
        (MAIN_Y, None, False),  # on the main road
        (
            -4.5,
            (MAIN_Y, MAIN_Y, ACCEL_Y),
            True,
        ),  # changing, centre not yet across the border: may still abort
        (-2.6, (MAIN_Y, MAIN_Y, ACCEL_Y), False),  # across the border: committed, and above the band
        (-2.6, (np.nan, ACCEL_Y, MAIN_Y), True),  # aborting back towards the acceleration lane
    ],
)
def test_who_sees_the_dead_end(y, change, sees):
    topo = search([400.0], [y], [(0, *change)] if change else [])
    assert topo["wall_gap"][0] == (WALL_X - 400.0 if sees else math.inf)


def test_past_the_dead_end_there_is_no_wall():
    assert search([421.0], [ACCEL_Y])["wall_gap"][0] == math.inf


def test_the_shield_rows_of_a_step_are_each_cars_leader_then_its_other_obstacles():
    """motion.prepare: car 0 on the acceleration lane near the dead end, straddling towards the main lane behind
    car 1 (main lane) with car 2 ahead in the acceleration lane: three rows for it."""
    n = 3
    cars = np.zeros(n, state.CAR)
    cars["target_speed"] = 30.0
    changes = np.full(n, np.nan, state.LANE_CHANGE)
    changes[0] = (MAIN_Y, MAIN_Y, ACCEL_Y)
    counts = np.zeros(n, state.COUNTS)
    counts["min_th"] = np.inf
    columns = np.array([[380.0, 410.0, 395.0], [-4.5, MAIN_Y, ACCEL_Y], [20.0, 25.0, 10.0], [0.0, 0.0, 0.0]])
    lane = np.array([ACCEL, MAIN, ACCEL])
    out = motion.prepare(
        ROAD, cars, changes, counts, np.arange(n), motion.Readings(columns, lane, np.full(n, 5.0), np.ones(n))
    )
    rows = sorted(zip(out.owner.tolist(), out.gap.tolist(), out.lead_v.tolist(), strict=True))
    # car 0: its own-path leader (car 2, the nearest ahead overlapping its body), the goal lane's leader (car 1),
    # and the dead end 40 m ahead; the origin lane's leader is car 2 again (no second row). Car 1 has nobody ahead
    # (a row that constrains nothing), car 2 nobody and the dead end.
    assert rows == [
        (0, 10.0, 10.0), (0, 25.0, 25.0), (0, 40.0, 0.0), (1, math.inf, 0.0), (2, 25.0, 0.0), (2, math.inf, 0.0)
    ]  # fmt: skip
    assert out.v_ll.tolist() == pytest.approx([20.0 + 6.0 / 15, 25.0 + 5.0 / 15, 10.0 + 6.0 / 15])
    assert counts["min_th"].tolist() == pytest.approx([10.0 / 20.0, math.inf, math.inf])


def test_count_rows_puts_every_counter_in_its_named_row():
    counts = np.zeros(4, state.COUNTS)
    for k, name in enumerate(state.COUNTS.names):
        counts[name] = np.arange(4) * 10 + k
    rows = motion.count_rows(counts, np.array([3, 1]))
    for k, name in enumerate(motion.COUNT_ROWS):
        assert rows[k].tolist() == counts[name][[3, 1]].tolist(), name
