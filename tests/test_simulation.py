from __future__ import annotations

import hashlib

import numpy as np
import pytest

from marl_hss_sumo.scenario import Spawn, draw_spawns
from marl_hss_sumo.sumo.network import LANE_WIDTH
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN, Simulation

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def sim(moderate):
    simulation = Simulation(moderate)
    yield simulation
    simulation.close()


def _run(sim, steps, speeds=None):
    events = []
    for _ in range(steps):
        snap = sim.snapshot()
        if speeds is not None:
            sim.set_speeds(
                snap.names, np.array([speeds.get(n, v) for n, v in zip(snap.names, snap.speed, strict=True)])
            )
        events.append(sim.step(snap))
    return events


def test_step_length_is_what_sumo_reports(sim):
    sim.reset([("a", Spawn(False, 50.0, 20.0))], seed=0)
    assert sim.dt == pytest.approx(0.067)  # 1/15 requested; SUMO keeps whole milliseconds


def test_set_speed_takes_effect_within_one_step(sim):
    sim.reset([("a", Spawn(False, 50.0, 20.0))], seed=0)
    for target in (30.0, 0.0, 12.5):
        sim.set_speeds(["a"], np.array([target]))
        sim.step()
        assert sim.snapshot().speed[0] == pytest.approx(target)


def test_forced_rear_end_collision_is_detected(sim):
    sim.reset([("lead", Spawn(False, 100.0, 10.0)), ("foll", Spawn(False, 60.0, 30.0))], seed=0)
    start = sim.time
    events = _run(sim, 60, speeds={"lead": 10.0, "foll": 30.0})
    crashes = [c for e in events for c in e.crashes]
    assert len(crashes) == 1 and set(crashes[0].names) == {"lead", "foll"}
    assert crashes[0].kind == "rear-end"
    # physical contact, not SUMO's minGap rule: the 35 m bumper gap closes at 20 m/s after 1.75 s
    assert crashes[0].time - start == pytest.approx(1.75, abs=0.1)
    assert sim.names == []  # crashed cars are removed


def test_a_chain_collision_crashes_every_car_in_it(sim):
    # a hits b and b hits c in the same step: SUMO reports both pairs, and c has crashed, not left the road
    sim.reset(
        [("c", Spawn(False, 100.0, 10.0)), ("b", Spawn(False, 80.0, 25.0)), ("a", Spawn(False, 60.0, 40.0))],
        seed=0,
    )
    events = _run(sim, 60, speeds={"c": 10.0, "b": 25.0, "a": 40.0})
    crashes = [c for e in events for c in e.crashes]
    assert sorted(n for c in crashes for n in c.names) == ["a", "b", "c"]
    assert len({c.time for c in crashes}) == 1  # one step
    assert all(c.kind == "rear-end" for c in crashes)
    assert not any(e.left for e in events)
    assert sim.names == []


def test_forced_side_collision_is_detected(sim):
    # a ramp car on the acceleration lane beside a main-road car, pushed sideways into it
    sim.reset([("main", Spawn(False, 342.0, 15.0)), ("ramp", Spawn(True, 340.0, 15.0))], seed=0)
    snap = sim.snapshot()
    assert list(snap.lane) == [MAIN, ACCEL]
    sim.move_lateral("ramp", 4.0)
    events = _run(sim, 45, speeds={"main": 15.0, "ramp": 15.0})
    crashes = [c for e in events for c in e.crashes]
    assert crashes and set(crashes[0].names) == {"main", "ramp"} and crashes[0].kind == "side"


def test_car_staying_on_the_acceleration_lane_crashes_at_its_end(sim):
    sim.reset([("ramp", Spawn(True, 380.0, 20.0))], seed=0)
    start = sim.time
    events = _run(sim, 60, speeds={"ramp": 20.0})
    crashes = [c for e in events for c in e.crashes]
    assert len(crashes) == 1 and crashes[0].kind == "lane-end" and crashes[0].names == ("ramp",)
    # the front bumper (x = 382.5) reaches the wall at 420 after 37.5 m at 20 m/s
    assert crashes[0].time - start == pytest.approx(1.875, abs=0.1)


def test_lane_change_can_be_aborted_halfway(sim):
    sim.reset([("ramp", Spawn(True, 330.0, 8.0))], seed=0)
    sim.move_lateral("ramp", 4.0)
    for _ in range(40):
        _run(sim, 1, speeds={"ramp": 8.0})
        if sim.snapshot().lateral_offset[0] > 1.0:
            break
    # The numbers are geometry, not SUMO's lateral dynamics (its sublane model's speeds and accelerations move
    # from version to version; 1.15 and 1.28 both reach 1.05 m after 12 steps): the car has moved past 1 m (the
    # loop's stop), and its centre is short of the lane border, half the lane width from its lane's centre.
    border = LANE_WIDTH / 2
    snap = sim.snapshot()
    assert snap.lane[0] == ACCEL and 1.0 < snap.lateral_offset[0] < border  # halfway, still on its lane
    sim.move_lateral("ramp", -snap.lateral_offset[0])
    peak = snap.lateral_offset[0]
    for _ in range(60):
        _run(sim, 1, speeds={"ramp": 8.0})
        peak = max(peak, sim.snapshot().lateral_offset[0])
    snap = sim.snapshot()
    # back on its lane centre, within 5 cm (1.15 and 1.28 both end within 1e-15 m of it), and its centre never
    # crossed the border into the main lane
    assert snap.lane[0] == ACCEL and abs(snap.lateral_offset[0]) < 0.05
    assert peak < border


def test_lane_change_completes_into_the_main_lane(sim):
    sim.reset([("ramp", Spawn(True, 330.0, 10.0))], seed=0)
    sim.move_lateral("ramp", 4.0)
    _run(sim, 60, speeds={"ramp": 10.0})
    snap = sim.snapshot()
    assert snap.lane[0] == MAIN and abs(snap.y[0] - (-2.0)) < 0.05


def _episode_hash(sim, scenario, seed):
    spawns = draw_spawns(scenario.traffic, seed)
    sim.reset([(f"cav_{i}", s) for i, s in enumerate(spawns)], seed=seed)
    digest = hashlib.sha256()
    for step in range(300):
        snap = sim.snapshot()
        digest.update(snap.as_array().tobytes())
        # a deterministic controller that exercises speed and lateral commands
        sim.set_speeds(snap.names, np.clip(snap.speed + np.sin(step / 10.0 + np.arange(len(snap))), 0, 30))
        for i, name in enumerate(snap.names):
            if snap.lane[i] == ACCEL and step % 15 == 0:
                sim.move_lateral(name, 4.0)
        sim.step(snap)
    return digest.hexdigest()


def test_same_seed_same_trajectories_different_seed_different(sim, moderate):
    first = _episode_hash(sim, moderate, 11)
    _episode_hash(sim, moderate, 12)
    assert _episode_hash(sim, moderate, 11) == first  # a later reset in the running simulation
    assert _episode_hash(sim, moderate, 13) != first


def test_fcd_output_holds_one_episode(sim, tmp_path):
    fcd = tmp_path / "ep.xml"
    sim.reset([("a", Spawn(False, 50.0, 20.0))], seed=0, fcd_file=fcd)
    _run(sim, 30)
    sim.reset([("a", Spawn(False, 50.0, 20.0))], seed=0)  # closes the FCD file
    text = fcd.read_text()
    assert text.count("<timestep") >= 30 and 'id="a.' in text


def test_a_spawn_sumo_cannot_place_where_asked_is_a_clear_error(sim):
    from marl_hss_sumo.scenario import Spawn
    from marl_hss_sumo.sumo.locate import SumoError

    # a front bumper at -0.5 m: SUMO reads a negative position as measured from the lane's end
    with pytest.raises(SumoError, match="not at the requested"):
        sim.reset([("cav_0", Spawn(True, -3.0, 25.0))], seed=0)
