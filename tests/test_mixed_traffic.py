"""Mixed traffic (issue 29): human-driven vehicles (HDVs) that SUMO's own models drive, beside the CAV agents.

Real SUMO, short episodes. What must hold: the HDVs are in SUMO with their own vType and SUMO's safety on, they
are never agents, every stage that relates two cars sees them (observation, shield), they are placed on the
CAVs' seeded spawn grid with the same validation, and bad ``traffic.hdv`` input is a clear message.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from marl_hss_sumo import render
from marl_hss_sumo.env import MergeEnv, motion
from marl_hss_sumo.env.motion import road_constants
from marl_hss_sumo.env.observation import features
from marl_hss_sumo.env.state import CAR, COUNTS, LANE_CHANGE
from marl_hss_sumo.plots import plot_episode
from marl_hss_sumo.scenario import HDV_PRESETS, ScenarioError, Spawn, draw_spawns, load_scenario
from marl_hss_sumo.sumo.network import MAIN_LANE_Y
from marl_hss_sumo.sumo.simulation import HDV_COLOUR, HDV_VTYPE_ID, MAIN, VTYPE_ID, _routes_file

pytestmark = pytest.mark.sumo

SLOW_HDV = ["traffic.hdv.main_count_draws=[[0, 1]]", "traffic.hdv.speed_factor=0.34", "traffic.hdv.sigma=0"]
"""A scenario that can hold one HDV on the main road, which wants ≈ 10 m/s (0.34 of the 30 m/s limit)."""


@pytest.fixture(scope="module")
def mixed():
    env = MergeEnv("mixed-moderate", seed=0, backend="traci")
    yield env
    env.close()


def _roles(env: MergeEnv) -> tuple[list[str], list[str]]:
    names = env.sim.names
    return [n for n in names if env.sim.is_agent(n)], [n for n in names if not env.sim.is_agent(n)]


def test_hdvs_are_in_sumo_with_their_vtype_and_safety_and_are_never_agents(mixed):
    mixed.reset(seed=3)
    cavs, hdvs = _roles(mixed)
    assert hdvs and cavs, "mixed-moderate draws 4..8 cars, half of them human"
    assert len(hdvs) == round(0.5 * (len(cavs) + len(hdvs)))
    vehicle = mixed.sim.api.vehicle
    for name in hdvs:
        sumo_id = mixed.sim.sumo_id(name)
        assert vehicle.getTypeID(sumo_id) == HDV_VTYPE_ID
        assert vehicle.getSpeedMode(sumo_id) == 31  # SUMO's own safety on
        assert name not in mixed.possible_agents and name not in mixed.agents
    for name in cavs:
        assert vehicle.getTypeID(mixed.sim.sumo_id(name)) == VTYPE_ID
        assert vehicle.getSpeedMode(mixed.sim.sumo_id(name)) == 0
    assert sorted(mixed.agents) == sorted(cavs)
    # the human drivers are SUMO's: a step moves them by SUMO's model, and only the agents act and are rewarded
    before = {n: vehicle.getPosition(mixed.sim.sumo_id(n))[0] for n in hdvs}
    _, rewards, _, _, infos = mixed.step({a: 1 for a in mixed.agents})
    assert set(rewards) == set(infos) == set(cavs)
    assert all(vehicle.getPosition(mixed.sim.sumo_id(n))[0] > before[n] for n in hdvs if n in mixed.sim.names)


def test_observations_see_hdvs_as_neighbours_with_the_connected_flag(mixed):
    observations, _ = mixed.reset(seed=3)
    names = features(mixed.scenario.observation)
    assert names[-1] == "connected"
    k = mixed.scenario.observation.neighbours
    connected_flags = []
    for obs in observations.values():
        rows = obs.reshape(k + 1, len(names))
        assert rows[0, -1] == 1.0  # the ego is a CAV
        present = rows[1:, 0] == 1.0
        connected_flags += rows[1:, -1][present].tolist()
    assert 0.0 in connected_flags and 1.0 in connected_flags  # neighbours of both kinds
    # an HDV's row holds that HDV's own position, from SUMO's: its centre's x less the ego's
    cavs, hdvs = _roles(mixed)
    snap = mixed.sim.snapshot()
    where, scale = snap.index(), mixed.scenario.observation.x_scale
    centre = snap.x - 0.5 * snap.length * np.cos(snap.heading)
    checked = 0
    for ego in cavs:
        rows = observations[ego].reshape(k + 1, len(names))
        for row in rows[1:][(rows[1:, 0] == 1.0) & (rows[1:, -1] == 0.0)]:
            dx = [(centre[where[h]] - centre[where[ego]]) / scale for h in hdvs]
            assert np.isclose(dx, row[1], atol=1e-5).any()
            checked += 1
    assert checked


def test_the_pure_cav_observation_has_no_connected_flag():
    assert features(load_scenario("moderate").observation)[-1] == "heading"
    assert "hdv" not in load_scenario("moderate").to_dict()["traffic"]  # the 0.3.0 resolved scenario


def test_the_shield_rows_take_an_hdv_leader_and_leave_the_hdv_alone():
    scenario = load_scenario("mixed-moderate")
    road = road_constants(scenario, scenario.step_length)
    cars = np.zeros(2, CAR)
    cars["x"], cars["y"], cars["length"] = [100.0, 140.0], MAIN_LANE_Y, 5.0
    cars["speed"], cars["target_speed"], cars["background"] = [25.0, 12.0], 25.0, [False, True]
    lane_changes = np.full(2, np.nan, LANE_CHANGE)
    counts = np.zeros(2, COUNTS)
    columns = np.array([cars["x"], cars["y"], cars["speed"], cars["heading"]])
    lane = np.full(2, MAIN, np.int8)
    snap = motion.Readings(columns, lane, cars["length"].copy(), np.ones(2))
    rows = motion.prepare(road, cars, lane_changes, counts, np.arange(2), snap)
    # the agent's own row: the HDV ahead, bumper to bumper, at the HDV's speed
    assert rows.owner[0] == 0 and rows.gap[0] == pytest.approx(35.0) and rows.lead_v[0] == 12.0
    # the HDV requests its own speed against no obstacle: the shield has nothing to change for it
    assert rows.owner[1] == 1 and rows.gap[1] == np.inf and rows.v_ll[1] == 12.0
    assert list(rows.owner) == [0, 1]


def _slow_hdv_ahead(shield: str):
    """A CAV at 27 m/s with 25 m/s as its target, 30 m behind an HDV that drives ≈ 10 m/s: without a shield it
    runs into it."""
    env = MergeEnv(load_scenario("moderate", SLOW_HDV), shield=shield, backend="traci")
    spawns = [Spawn(False, 100.0, 27.0), Spawn(False, 135.0, 10.0, "hdv")]
    env.reset(seed=1, options={"spawns": spawns})
    return env


def test_an_hdv_in_front_is_an_obstacle_the_shield_brakes_for():
    env = _slow_hdv_ahead("hss")
    try:
        assert env.sim.background == {"hdv_0"}
        intervened, crashes = 0, []
        for _ in range(25):
            _, _, _, _, infos = env.step({"cav_0": 1})
            intervened += infos["cav_0"]["intervened"]
            if infos["cav_0"]["crash"]:
                crashes.append(infos["cav_0"]["crash"])
            if not env.agents:
                break
        assert not crashes
        assert intervened > 0
        view = env.view()
        assert view.cars["speed"][0] < 15.0  # it slowed down behind the human driver
        assert view.cars["headway_gap"][0] < 40.0  # and its headway is towards the HDV
        assert env.episode_metrics()["min_time_headway"] >= env.scenario.shield.tau - 0.01
    finally:
        env.close()


def test_without_the_shield_the_cav_runs_into_the_hdv_and_the_crash_is_the_cavs():
    env = _slow_hdv_ahead("none")
    try:
        for _ in range(25):
            _, _, terminated, _, infos = env.step({"cav_0": 1})
            if not env.agents:
                break
        assert infos["cav_0"]["crash"] == "rear-end" and terminated["cav_0"]
        metrics = env.episode_metrics()
        assert metrics["crashes"] == 1.0 and metrics["hdvs"] == 1.0
        assert (
            metrics["crashes_cav_caused"] == 1.0 and metrics["crashes_hdv_caused"] == 0.0
        )  # SUMO's collider
        assert "hdv_0" not in env.view().crashed  # the view's crashed are agents
    finally:
        env.close()


def test_pure_cav_metrics_keep_their_keys():
    env = MergeEnv("light", seed=0, backend="traci")
    try:
        env.reset(seed=0)
        assert not {"hdvs", "crashes_cav_caused", "crashes_hdv_caused", "crashes_among_hdvs"} & set(
            env.episode_metrics()
        )
    finally:
        env.close()


def test_hdvs_take_the_cavs_spawn_grid_and_leave_the_drawn_cars_where_they_were():
    pure = load_scenario("moderate").traffic
    extra = load_scenario(
        "mixed-moderate", ["traffic.hdv.main_count_draws=[[0, 1]]", "traffic.hdv.ramp_count_draws=[[0, 1]]"]
    ).traffic
    for seed in range(200):
        plain, mixed = draw_spawns(pure, seed), draw_spawns(extra, seed)
        # the drawn cars are the same, a share of them human; the extra HDVs come after them
        assert [(s.on_ramp, s.x, s.speed) for s in mixed[: len(plain)]] == [
            (s.on_ramp, s.x, s.speed) for s in plain
        ]
        kinds = [s.kind for s in mixed[: len(plain)]]
        assert kinds.count("hdv") == min(len(plain) - 1, round(0.5 * len(plain))) and "cav" in kinds
        assert all(s.kind == "hdv" for s in mixed[len(plain) :])
        for on_ramp, grid in ((False, pure.main_spawn_x), (True, pure.ramp_spawn_x)):
            xs = sorted(s.x for s in mixed if s.on_ramp == on_ramp)
            # one car per grid point: consecutive cars at least a grid spacing less twice the noise apart
            assert all(b - a >= 50.0 - 2 * pure.spawn_noise - 1e-9 for a, b in zip(xs, xs[1:], strict=False))
            assert all(min(abs(x - p) for p in grid) <= pure.spawn_noise + 1e-9 for x in xs)


def test_hdvs_are_inserted_where_they_were_drawn(mixed):
    for seed in (0, 1, 2):
        mixed.reset(seed=seed)  # Simulation.reset checks every car against its spawn (SumoError otherwise)
        spawns = draw_spawns(mixed.scenario.traffic, seed)
        assert len(mixed.sim.names) == len(spawns)
        assert len(mixed.sim.background) == sum(s.kind == "hdv" for s in spawns)


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        (["traffic.hdv.car_following=Wiedemann"], ["traffic.hdv.car_following", "Krauss", "IDM", "EIDM"]),
        (["traffic.hdv.behaviour=reckless"], ["traffic.hdv.behaviour", "cautious", "aggressive"]),
        (["traffic.hdv.tau=0"], ["traffic.hdv.tau", "greater than 0"]),
        (["traffic.hdv.sigma=1.5"], ["traffic.hdv.sigma", "less than or equal to 1"]),
        (["traffic.hdv.share=1"], ["traffic.hdv.share", "less than 1"]),
        (["traffic.hdv.decel=10"], ["traffic.hdv.decel", "traffic.hdv.emergency_decel", "raise"]),
        (["traffic.hdv.main_count_draws=[[0, 5]]"], ["traffic.hdv.main_count_draws", "traffic.main_spawn_x"]),
        (["traffic.hdv.ramp_count_draws=[[2, 1]]"], ["traffic.hdv.ramp_count_draws", "low <= high"]),
        (["traffic.hdv.emergency_decel=25"], ["traffic.hdv.emergency_decel", "less than or equal to 20"]),
        (["traffic.hdv.tua=1"], ["unknown key 'tua'", "traffic.hdv.tau"]),
    ],
)
def test_bad_hdv_input_names_the_key_and_the_fix(override, expected):
    with pytest.raises(ScenarioError) as err:
        load_scenario("mixed-moderate", override)
    message = str(err.value)
    assert "Traceback" not in message
    for part in expected:
        assert part in message, message


def test_bad_hdv_input_on_the_command_line_is_one_clear_line(invoke):
    result = invoke(
        "stress", "--scenario", "mixed-moderate", "--set", "traffic.hdv.tau=-1", "--episodes", "1"
    )
    assert result.returncode != 0
    assert "traffic.hdv.tau" in result.stderr and "Traceback" not in result.stderr + result.stdout


def test_every_behaviour_preset_sets_every_driver_parameter():
    for behaviour, values in HDV_PRESETS.items():
        driver = load_scenario("mixed-moderate", [f"traffic.hdv.behaviour={behaviour}"]).traffic.hdv.driver()
        assert driver == values
    # a key given explicitly wins over the preset
    given = load_scenario("mixed-moderate-aggressive", ["traffic.hdv.tau=2.0"]).traffic.hdv.driver()
    assert given["tau"] == 2.0 and given["sigma"] == HDV_PRESETS["aggressive"]["sigma"]
    assert HDV_PRESETS["aggressive"]["tau"] < HDV_PRESETS["normal"]["tau"] < HDV_PRESETS["cautious"]["tau"]


DETERMINISTIC = ["traffic.hdv.sigma=0", "traffic.hdv.speed_dev=0", "traffic.hdv.main_count_draws=[[0, 1]]"]


def test_episodes_with_deterministic_hdvs_are_the_same_beside_others():
    scenario = load_scenario("mixed-moderate", DETERMINISTIC)
    seeds, steps = [5, 6], 15
    batch = MergeEnv(scenario, copies=2, backend="traci")
    try:
        first = batch.reset_batch(seeds)
        assert len(batch.sim.background) >= 4  # both episodes have HDVs, on their own copies of the road
        played = [batch.step_batch(np.full((2, batch._pool), 3)) for _ in range(steps)]
    finally:
        batch.close()
    alone = MergeEnv(scenario, backend="traci")
    try:
        for b, seed in enumerate(seeds):
            assert np.array_equal(alone.reset_batch([seed])[0], first[b])
            for step in played:
                own = alone.step_batch(np.full((1, alone._pool), 3))
                assert np.array_equal(own.observations[0], step.observations[b])
                assert np.array_equal(own.rewards[0], step.rewards[b])
    finally:
        alone.close()


def test_random_hdvs_refuse_copies_with_the_reason_and_the_fix(invoke):
    with pytest.raises(ValueError, match=r"copies=2: .*traffic.hdv.sigma.*--copies 1"):
        MergeEnv("mixed-moderate", copies=2)
    result = invoke(
        "train", "--scenario", "mixed-moderate", "--copies", "2", "--episodes", "2", "--workers", "1"
    )
    assert result.returncode != 0 and "--copies 2" in result.stderr and "Traceback" not in result.stderr


def test_random_hdvs_play_the_same_episode_for_the_same_seed_whatever_came_before():
    scenario = load_scenario("mixed-moderate-aggressive", ["simulation.episode_policy_steps=20"])

    def play(env, seed):
        env.reset(seed=seed)
        out = []
        while env.agents:
            observations, *_ = env.step({a: 3 for a in env.agents})
            out.append(np.concatenate(list(observations.values())))
        return np.concatenate(out)

    fresh, used = MergeEnv(scenario, backend="traci"), MergeEnv(scenario, backend="traci")
    try:
        alone = play(fresh, 3)
        play(used, 1)  # SUMO's random streams moved on: the next reset starts them from its own seed
        assert np.array_equal(play(used, 3), alone)
    finally:
        fresh.close()
        used.close()


def test_frames_draw_the_hdvs_in_their_own_colour_and_the_telemetry_has_their_kind(tmp_path):
    env = MergeEnv("mixed-moderate", render_mode="rgb_array", backend="traci")
    try:
        env.reset(seed=3, options={"telemetry_file": str(tmp_path / "t.csv")})
        frame = env.render()
        state = env.frame_state()
        hdvs = sorted(env.sim.background)
        assert sorted(state.labels[len(state.labels) - len(hdvs) :]) == hdvs
        assert (state.state == render.HUMAN).sum() == len(hdvs) and (
            state.slots[state.state == render.HUMAN] < 0
        ).all()
        grey = np.all(frame == np.array(render.STATE_COLOURS[render.HUMAN], np.uint8), axis=-1)
        assert grey.sum() > 20 * len(hdvs)
        env.step({a: 1 for a in env.agents})
        while env.agents:
            env.step({a: 1 for a in env.agents})
    finally:
        env.close()
    rows = pd.read_csv(tmp_path / "t.csv", keep_default_na=False)
    assert list(rows.columns) == [*render.TELEMETRY_COLUMNS, render.KIND_COLUMN]
    assert set(rows["kind"]) == {"cav", "hdv"}
    assert (rows["kind"] == np.where(rows["agent"].str.startswith("hdv_"), "hdv", "cav")).all()
    assert set(rows.loc[rows["kind"] == "hdv", "agent"]) == set(
        hdvs
    )  # every human driver, from the first row
    humans = rows[rows["kind"] == "hdv"]
    assert (
        (humans[["intervened", "infeasible", "lane_change_refused"]] == 0).all().all()
    )  # no shield of theirs
    assert humans.groupby("agent")["x"].apply(lambda x: x.is_monotonic_increasing).all()
    written = plot_episode(pd.read_csv(tmp_path / "t.csv"), tmp_path / "plot")  # HDVs: dashed grey, h0, h1…
    assert all(p.stat().st_size > 10_000 for p in written)


def test_a_mixed_routes_file_draws_the_hdvs_in_sumo_gui_and_a_pure_cav_one_has_no_hdv_type():
    mixed = _routes_file(load_scenario("mixed-moderate")).read_text()
    hdv_type = next(line for line in mixed.splitlines() if f'id="{HDV_VTYPE_ID}"' in line)
    assert f'color="{HDV_COLOUR}"' in hdv_type and 'guiShape="passenger/sedan"' in hdv_type
    assert (
        tuple(int(c) for c in HDV_COLOUR.split(",")) == render.STATE_COLOURS[render.HUMAN]
    )  # as in the frames
    pure = _routes_file(load_scenario("moderate")).read_text()
    assert "color=" not in pure and f'id="{HDV_VTYPE_ID}"' not in pure
