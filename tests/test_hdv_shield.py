"""The shield among human drivers (docs/shield.md §5d): an HDV leader brakes at worst at the harsher of its
emergencyDecel and |a_min|; a lane change in front of a human follower must be safe for it keeping its speed for
its tau and then braking at its decel; and every crash is attributed to the CAV or to the human driver."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_hss_sumo.env import MergeEnv, motion
from marl_hss_sumo.env.motion import road_constants
from marl_hss_sumo.env.state import CAR, COUNTS, LANE_CHANGE
from marl_hss_sumo.scenario import Spawn, load_scenario
from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams
from marl_hss_sumo.shield.barriers import CLOSED_FORM, RESULT, constants, leader_constraint
from marl_hss_sumo.sumo.network import ACCEL_LANE_Y, MAIN_LANE_Y
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN, crash_cause

DT = 1.0 / 15.0
BRAKING = HybridSafetyShield(ShieldParams(barrier="braking"))
ONE_HDV = ["traffic.hdv.main_count_draws=[[0, 1]]", "traffic.hdv.sigma=0", "shield.barrier=braking"]


def _follow(
    lead_brake: float, hard: float, v0: float, gap0: float, cruise_s: float = 5.0
) -> tuple[float, float, float]:
    """Ego asking for a_max behind a leader that cruises at v0 for ``cruise_s`` and then brakes at ``hard`` to a
    stop; the shield told that the leader brakes at worst at ``lead_brake``. Returns (min gap, min TH while the
    ego moves, min of the true barrier: h_b with the leader's real braking)."""
    v_e, v_l, gap, min_gap, min_th, min_h = v0, v0, gap0, gap0, math.inf, math.inf
    for k in range(int(14.0 / DT)):
        state = NeighbourState.single(v=v_e, lead_gap=gap, lead_v=v_l, lead_brake=lead_brake)
        v_e = float(BRAKING.certify(state, np.array([v_e + 6.0 * DT]), DT).v_safe[0])
        if k * DT >= cruise_s:
            v_l = max(0.0, v_l - hard * DT)
        gap += DT * (v_l - v_e)  # SUMO's semi-implicit Euler, the shield's model
        min_gap = min(min_gap, gap)
        if v_e > 0.1:
            min_th = min(min_th, gap / v_e)
        min_h = min(
            min_h, float(leader_constraint(BRAKING.params, DT, gap, v_e, v_l, lead_brake=hard).h_now[0])
        )
    return min_gap, min_th, min_h


@pytest.mark.parametrize("v0", [15.0, 25.0, 30.0])
def test_a_leader_braking_at_its_emergency_decel_harsher_than_a_min_keeps_th_above_tau(v0):
    tau = BRAKING.params.tau
    min_gap, min_th, min_h = _follow(lead_brake=16.0, hard=16.0, v0=v0, gap0=40.0)
    assert min_gap > 0.0 and min_th >= tau - 1e-9 and min_h >= -1e-9  # {h_b >= 0} stays invariant
    # told nothing (the shield's |a_min| = 12.5), the same leader takes the ego out of the safe set
    _, _, blind_h = _follow(lead_brake=0.0, hard=16.0, v0=v0, gap0=40.0)
    assert blind_h < -1.0


def test_a_gentler_leader_changes_nothing():
    """A human driver's emergencyDecel below |a_min| gives the CAV row exactly (the harsher of the two)."""
    s = constants(BRAKING.params, DT)
    from marl_hss_sumo.shield.barriers import leader_row

    for gap, v, lead_v in [(20.0, 25.0, 20.0), (5.0, 10.0, 12.0), (math.inf, 30.0, 0.0)]:
        assert leader_row(s, gap, v, lead_v, 1.0, 9.0) == leader_row(s, gap, v, lead_v, 1.0, 0.0)


def test_the_lateral_rule_takes_a_human_followers_reaction_and_braking():
    # 15 m ahead of a follower at the same 25 m/s: safe for a CAV behind (tau 0.5 s, a_min), not for a human
    # driver who keeps 25 m/s for 1 s and then brakes at 4.5 m/s²
    common = {"v": 25.0, "lane_change": True, "tr_gap": 15.0, "tr_v": 25.0}
    v_ll = np.array([25.0])
    assert BRAKING.certify(NeighbourState.single(**common), v_ll, DT).lc_allowed[0]
    human = BRAKING.certify(NeighbourState.single(**common, tr_tau=1.0, tr_brake=4.5), v_ll, DT)
    assert not human.lc_allowed[0] and human.h_tr[0] < 0.0
    # far enough ahead for the human model (tau·v plus the step's worst case), it may go
    room = NeighbourState.single(**{**common, "tr_gap": 28.0}, tr_tau=1.0, tr_brake=4.5)
    assert BRAKING.certify(room, v_ll, DT).lc_allowed[0]
    with pytest.raises(ValueError, match="tr_brake"):
        NeighbourState.single(**common, tr_tau=1.0)


@pytest.mark.parametrize("barrier", ["paper", "braking"])
def test_a_cut_in_in_front_of_an_hdv_is_refused_in_front_of_a_cav_allowed(barrier):
    """The env's rows: a CAV on the acceleration lane asks to merge 15 m ahead of a car at its speed."""
    scenario = load_scenario("mixed-moderate", [f"shield.barrier={barrier}"])
    road, shield = (
        road_constants(scenario, scenario.step_length),
        constants(scenario.shield, scenario.step_length),
    )
    verdicts = []
    for human in (False, True):
        cars = np.zeros(2, CAR)
        cars["x"], cars["y"], cars["length"] = [300.0, 280.0], [ACCEL_LANE_Y, MAIN_LANE_Y], 5.0
        cars["speed"], cars["target_speed"], cars["background"] = 25.0, 25.0, [False, human]
        cars["tau"][1], cars["decel"][1], cars["emergency_decel"][1] = 1.0, 4.5, 9.0
        lane_changes = np.full(2, np.nan, LANE_CHANGE)
        lane_changes["target"][0], lane_changes["origin"][0] = MAIN_LANE_Y, ACCEL_LANE_Y
        columns = np.array([cars["x"], cars["y"], cars["speed"], cars["heading"]])
        snap = motion.Readings(columns, np.array([ACCEL, MAIN], np.int8), cars["length"].copy(), np.ones(2))
        rows = motion.prepare(road, cars, lane_changes, np.zeros(2, COUNTS), np.arange(2), snap)
        assert rows.tr_gap[0] == pytest.approx(15.0)
        assert (rows.tr_tau[0] == 1.0 and rows.tr_brake[0] == 4.5) if human else math.isnan(rows.tr_tau[0])
        out = np.empty(2, RESULT)
        motion.certify(shield, rows, CLOSED_FORM, out)
        verdicts.append(bool(out["lc_allowed"][0]))
    assert verdicts == [True, False]


def test_an_hdv_half_in_the_target_lane_does_not_hide_the_fast_car_behind_it():
    """A CAV merges at 20 m/s; 13 m behind it a slow HDV squeezes out of the acceleration lane (between lanes), and
    55 m behind, a human driver comes along the main lane at 28 m/s, which SUMO lets pass the squeezing one."""
    scenario = load_scenario("mixed-moderate", ["shield.barrier=braking"])
    road, shield = (
        road_constants(scenario, scenario.step_length),
        constants(scenario.shield, scenario.step_length),
    )
    verdicts = []
    for fast in (False, True):
        n = 3 if fast else 2
        cars = np.zeros(n, CAR)
        cars["x"], cars["y"] = [300.0, 282.0, 240.0][:n], [ACCEL_LANE_Y, -4.5, MAIN_LANE_Y][:n]
        cars["length"], cars["speed"] = 5.0, [20.0, 5.0, 28.0][:n]
        cars["target_speed"], cars["background"] = 20.0, [False, True, True][:n]
        cars["tau"][1:], cars["decel"][1:], cars["emergency_decel"][1:] = 1.0, 4.5, 9.0
        lane_changes = np.full(n, np.nan, LANE_CHANGE)
        lane_changes["target"][0], lane_changes["origin"][0] = MAIN_LANE_Y, ACCEL_LANE_Y
        columns = np.array([cars["x"], cars["y"], cars["speed"], cars["heading"]])
        lanes = np.array([ACCEL, ACCEL, MAIN][:n], np.int8)
        snap = motion.Readings(columns, lanes, cars["length"].copy(), np.ones(n))
        rows = motion.prepare(road, cars, lane_changes, np.zeros(n, COUNTS), np.arange(n), snap)
        assert rows.tr_gap[0] == pytest.approx(13.0)  # the squeezing HDV is the nearest rear
        assert rows.tr2_gap[0] == (pytest.approx(55.0) if fast else np.inf)
        out = np.empty(n, RESULT)
        motion.certify(shield, rows, CLOSED_FORM, out)
        verdicts.append(bool(out["lc_allowed"][0]))
    assert verdicts == [True, False]


def test_an_hdv_squeezing_out_of_the_acceleration_lane_is_an_obstacle_behind_a_nearer_leader():
    """A CAV on the main lane at 30 m/s: its nearest leader is a car 27 m ahead at 28 m/s, which will pass the HDV
    that squeezes out of the acceleration lane 38 m ahead. That HDV and where it stops at the dead end are rows."""
    scenario = load_scenario("mixed-moderate", ["shield.barrier=braking"])
    road = road_constants(scenario, scenario.step_length)
    cars = np.zeros(3, CAR)
    cars["x"], cars["y"], cars["length"] = [359.3, 391.3, 402.3], [MAIN_LANE_Y, MAIN_LANE_Y, -4.26], 5.0
    cars["speed"], cars["target_speed"], cars["background"] = [30.0, 28.3, 20.3], 30.0, [False, False, True]
    cars["emergency_decel"][2] = 9.0
    lane_changes = np.full(3, np.nan, LANE_CHANGE)
    columns = np.array([cars["x"], cars["y"], cars["speed"], cars["heading"]])
    snap = motion.Readings(columns, np.array([MAIN, MAIN, ACCEL], np.int8), cars["length"].copy(), np.ones(3))
    rows = motion.prepare(road, cars, lane_changes, np.zeros(3, COUNTS), np.arange(3), snap)
    mine = rows.owner == 0
    assert sorted(np.round(rows.gap[mine], 1).tolist()) == [27.0, 38.0, 55.7]  # leader, the HDV, its dead end
    assert sorted(rows.lead_v[mine].tolist()) == [0.0, 20.3, 28.3]


def test_crash_cause_is_the_follower_or_the_car_that_moved_sideways():
    cav, hdv = False, True
    assert crash_cause("rear-end", ((cav, 100.0, -2.0), (hdv, 90.0, -2.0)), True) == "hdv"  # hit from behind
    assert crash_cause("rear-end", ((cav, 100.0, -2.0), (hdv, 110.0, -2.0)), False) == "cav"  # ran into it
    assert crash_cause("side", ((cav, 100.0, -2.0), (hdv, 101.0, -3.6)), False) == "hdv"  # the HDV cut in
    assert crash_cause("side", ((cav, 100.0, -4.4), (hdv, 101.0, -2.0)), True) == "cav"  # the CAV cut in
    assert (
        crash_cause("side", ((cav, 100.0, -2.9), (hdv, 101.0, -1.9)), True) == "cav"
    )  # lane change vs drift
    assert crash_cause("side", ((cav, 100.0, -2.0), (hdv, 101.0, -2.0)), True) == "hdv"  # neither: collider
    assert crash_cause("rear-end", ((cav, 100.0, -2.0), (cav, 90.0, -2.0)), False) == "cav"
    assert crash_cause("rear-end", ((hdv, 100.0, -2.0), (hdv, 90.0, -2.0)), True) == "hdvs"  # no CAV hit


def _cav_and_hdv(extra: list[str], spawns: list[Spawn]) -> MergeEnv:
    env = MergeEnv(load_scenario("mixed-moderate", [*ONE_HDV, *extra]), backend="traci")
    env.reset(seed=1, options={"spawns": spawns})
    return env


@pytest.mark.sumo
def test_an_hdv_braking_at_its_emergency_decel_is_never_rear_ended_by_the_shielded_cav():
    # a human driver whose emergency stop (16 m/s²) is harsher than the shield's a_min (12.5 m/s²)
    env = _cav_and_hdv(
        ["traffic.hdv.emergency_decel=16", "traffic.hdv.speed_factor=0.84"],
        [Spawn(False, 100.0, 25.0), Spawn(False, 130.0, 25.0, "hdv")],
    )
    try:
        vehicle, hdv = env.sim.api.vehicle, env.sim.sumo_id("hdv_0")
        vehicle.setDecel(hdv, 16.0)  # its hardest braking is what a setSpeed(0) gets
        speeds, min_th, min_h = [], math.inf, math.inf
        for step in range(40):
            if step == 12:  # the CAV has closed up to its barrier: the human driver stops as hard as it can
                vehicle.setSpeed(hdv, 0.0)
            _, _, _, _, infos = env.step({"cav_0": 3})  # faster, always
            assert not infos["cav_0"]["crash"]
            min_th = min(min_th, infos["cav_0"]["time_headway"])
            speeds.append(vehicle.getSpeed(hdv))
            car = env.view().cars[0]  # the braking barrier with the human driver's own hardest braking
            h = leader_constraint(
                env.scenario.shield, env.dt, car["headway_gap"], car["speed"], speeds[-1], 1, 16.0
            )
            min_h = min(min_h, float(h.h_now[0]))
            if not env.agents or speeds[-1] == 0.0 and infos["cav_0"]["speed"] < 0.1:
                break
        decels = -np.diff(speeds) / (env.dt * env.scenario.simulation.policy_period)
        assert decels.max() > 13.0, "the HDV braked harder than the shield's a_min"
        assert env.episode_metrics()["crashes"] == 0.0
        assert min_th >= env.scenario.shield.tau - 0.01 and min_h >= -0.01
    finally:
        env.close()


@pytest.mark.sumo
def test_an_hdv_that_runs_into_a_cav_from_behind_is_the_hdvs_crash():
    env = _cav_and_hdv([], [Spawn(False, 200.0, 12.0), Spawn(False, 150.0, 30.0, "hdv")])
    try:
        vehicle, hdv = env.sim.api.vehicle, env.sim.sumo_id("hdv_0")
        vehicle.setSpeedMode(hdv, 0)  # scripted: SUMO's safety off, it keeps 30 m/s into the CAV
        vehicle.setSpeed(hdv, 30.0)
        for _ in range(60):
            _, _, _, _, infos = env.step({"cav_0": 4})  # slower, always
            if not env.agents:
                break
        assert infos["cav_0"]["crash"] == "rear-end"
        metrics = env.episode_metrics()
        assert metrics["crashes_hdv_caused"] == 1.0 and metrics["crashes_cav_caused"] == 0.0
        assert metrics["crashes_among_hdvs"] == 0.0
    finally:
        env.close()


@pytest.mark.sumo
def test_the_audit_takes_scenarios_and_hdv_presets_as_axes_and_counts_causes_apart(invoke, tmp_path):
    import pandas as pd

    out = tmp_path / "audit"
    result = invoke("audit", "--scenarios", "mixed-moderate-aggressive", "--hdv-behaviours", "cautious,aggressive",
                    "--episodes", "1", "--densities", "moderate", "--barriers", "braking", "--policies",
                    "aggressive", "--workers", "1", "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    table = (out / "audit.md").read_text()
    for preset in ("cautious", "aggressive"):
        assert f"mixed-moderate-aggressive/hdv-{preset}/moderate/braking/aggressive" in table
    assert "caused by a CAV / by an HDV" in table
    episodes = pd.read_csv(out / "episodes.csv")
    assert len(episodes) == 2 and {"crashes_cav_caused", "crashes_hdv_caused"} <= set(episodes.columns)


def test_the_audit_refuses_hdv_presets_without_human_drivers_in_one_line(invoke):
    result = invoke("audit", "--scenario", "moderate", "--hdv-behaviours", "normal", "--episodes", "1",
                    "--densities", "moderate", "--barriers", "braking", "--policies", "random")  # fmt: skip
    assert result.returncode != 0 and "mixed scenario" in result.stderr and "Traceback" not in result.stderr
    result = invoke("audit", "--scenarios", "mixed-light", "--hdv-behaviours", "reckless")
    assert result.returncode != 0 and "cautious, normal, aggressive" in result.stderr


@pytest.mark.slow
@pytest.mark.sumo
def test_the_mixed_audit_grid_has_no_cav_caused_collision_under_the_braking_barrier():
    from marl_hss_sumo.audit import HDV_BEHAVIOURS, grid, run_grid

    cases = grid(
        ["moderate"], ["braking", "none"], ["aggressive", "adversarial"], ["mixed-moderate"], HDV_BEHAVIOURS
    )
    results, _ = run_grid("mixed-moderate", cases, 40, workers=2)
    for r in results:
        if r.shield == "hss":
            assert r.crashes_cav_caused == 0 and r.min_time_headway >= 0.5 - 0.01, r
    assert sum(r.collisions for r in results if r.shield == "none") > 0
