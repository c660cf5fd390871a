from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from marl_hss_sumo.scenario import ScenarioError, draw_spawns, load_scenario, spawn_noise_limit


@pytest.mark.parametrize(("name", "low", "high"), [("light", 2, 6), ("moderate", 4, 8)])
def test_cav_counts_follow_the_reference_distribution(name, low, high):
    scenario = load_scenario(name)
    counts = Counter(len(draw_spawns(scenario.traffic, seed)) for seed in range(3000))
    assert min(counts) == low and max(counts) == high
    # sum of two uniform draws: triangular, the middle count most likely (1/3), each end 1/9
    middle = (low + high) // 2
    assert counts[middle] / 3000 == pytest.approx(1 / 3, abs=0.04)
    assert counts[low] / 3000 == pytest.approx(1 / 9, abs=0.03)


def test_spawns_are_on_the_grid_apart_and_seeded(moderate):
    for seed in range(200):
        spawns = draw_spawns(moderate.traffic, seed)
        main = [s for s in spawns if not s.on_ramp]
        ramp = [s for s in spawns if s.on_ramp]
        assert len(main) == len(spawns) // 2
        for group, grid in ((main, moderate.traffic.main_spawn_x), (ramp, moderate.traffic.ramp_spawn_x)):
            xs = np.sort([s.x for s in group])
            assert np.all(np.diff(xs) >= 42.0 - 1e-9)
            assert all(min(abs(x - g) for g in grid) <= 4.0 for x in xs)
        assert all(25.0 <= s.speed <= 27.0 for s in spawns)
    assert draw_spawns(moderate.traffic, 7) == draw_spawns(moderate.traffic, 7)
    assert draw_spawns(moderate.traffic, 7) != draw_spawns(moderate.traffic, 8)


def test_defaults_match_the_paper(moderate):
    assert moderate.shield.tau == 0.5 and moderate.shield.eta == 0.0325
    assert (moderate.shield.a_min, moderate.shield.a_max) == (-12.5, 6.0)
    assert moderate.simulation.policy_period == 3 and moderate.simulation.episode_policy_steps == 100
    assert moderate.motion.target_speeds == [10, 15, 20, 25, 30]


def test_set_overrides_a_nested_key():
    scenario = load_scenario("light", ["shield.barrier=braking", "shield.eta=0.05", "traffic.spawn_noise=2"])
    assert scenario.shield.barrier == "braking" and scenario.shield.eta == 0.05
    assert scenario.traffic.spawn_noise == 2.0


def test_unknown_set_key_names_the_key_and_the_known_ones():
    with pytest.raises(ScenarioError) as err:
        load_scenario("light", ["shield.barier=braking"])
    assert "unknown key 'barier'" in str(err.value)
    assert "shield.barrier" in str(err.value)


def test_out_of_range_value_names_file_key_and_range():
    with pytest.raises(ScenarioError) as err:
        load_scenario("light", ["shield.eta=5"])
    message = str(err.value)
    assert "light.toml" in message and "shield.eta" in message and "less than or equal to 1" in message


def test_bad_choice_names_allowed_values():
    with pytest.raises(ScenarioError) as err:
        load_scenario("light", ["shield.barrier=strong"])
    message = str(err.value)
    assert "shield.barrier" in message and "'paper'" in message and "'braking'" in message


def test_malformed_file_and_unknown_key_in_file(tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text('name = "x"\n[traffic\n')
    with pytest.raises(ScenarioError, match=r"broken.toml: not valid TOML"):
        load_scenario(broken)
    typo = tmp_path / "typo.toml"
    text = (load_scenario.__globals__["scenario_path"]("light")).read_text()
    typo.write_text(text.replace("[shield]", "[shield]\ntaux = 1.0"))
    with pytest.raises(ScenarioError, match=r"typo.toml: unknown key 'shield.taux'"):
        load_scenario(typo)


def test_unknown_scenario_name_lists_known_ones():
    with pytest.raises(
        ScenarioError,
        match=r"unknown scenario 'heavy'.*light, mixed-light, mixed-moderate, mixed-moderate-aggressive, moderate",
    ):
        load_scenario("heavy")


# -- spawns that are what they say ----------------------------------------------------------------------------
def test_noise_that_puts_a_front_bumper_before_the_road_is_rejected_naming_the_keys():
    # ramp point 5 m - 8 m noise + 2.5 m half length = -0.5 m: SUMO would read it from the lane's end
    with pytest.raises(ScenarioError) as err:
        load_scenario("moderate", ["traffic.spawn_noise=8.0"])
    message = str(err.value)
    assert "traffic.spawn_noise" in message and "traffic.ramp_spawn_x" in message and "<= 7.50 m" in message
    assert spawn_noise_limit(load_scenario("moderate")).noise == pytest.approx(7.5)


def test_spacing_must_keep_h_nonnegative_under_the_barrier_at_the_initial_speeds():
    fast_start = ["traffic.initial_speed=[20.0, 30.0]", "shield.barrier=braking"]
    limit = spawn_noise_limit(load_scenario("moderate", [*fast_start, "traffic.spawn_noise=0"]))
    assert "h < 0" in limit.reason and limit.key == "traffic.main_spawn_x"
    # gap 50 - 5 - 2·noise must cover x_buff + tau·30 + (30² - 20²)/25 = 0.2 + 15 + 20
    assert limit.noise == pytest.approx((45.0 - 0.5 * 6.1 * 0.067 - 15.0 - 20.0) / 2)
    load_scenario("moderate", [*fast_start, f"traffic.spawn_noise={limit.noise - 0.01}"])
    with pytest.raises(ScenarioError, match="h < 0"):
        load_scenario("moderate", [*fast_start, f"traffic.spawn_noise={limit.noise + 0.01}"])


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("traffic.ramp_spawn_x=[5.0, 55.0, 105.0, 108.0]", "overlapping"),
        ("traffic.ramp_spawn_x=[5.0, 55.0, 105.0, 395.0]", "dead end"),
        ("traffic.main_spawn_x=[10.0, 60.0, 110.0, 1416.0]", "road's end"),
    ],
)
def test_bodies_overlapping_a_ramp_car_too_close_to_the_dead_end_or_past_the_road_are_rejected(
    override, words
):
    with pytest.raises(ScenarioError, match=words):
        load_scenario("moderate", [override, "shield.barrier=braking"])


@pytest.mark.parametrize("barrier", ["paper", "braking"])
def test_every_spawn_drawn_at_the_noise_limit_is_on_the_road_and_starts_with_h_nonnegative(barrier):
    from marl_hss_sumo.shield import ShieldParams
    from marl_hss_sumo.shield.barriers import leader_constraint

    base = ["traffic.initial_speed=[20.0, 30.0]", f"shield.barrier={barrier}"]
    noise = spawn_noise_limit(load_scenario("moderate", [*base, "traffic.spawn_noise=0"])).noise
    scenario = load_scenario("moderate", [*base, f"traffic.spawn_noise={noise}"])
    params = ShieldParams(**scenario.shield.model_dump())
    for seed in range(300):
        spawns = draw_spawns(scenario.traffic, seed)
        for on_ramp in (False, True):
            lane = sorted((s for s in spawns if s.on_ramp == on_ramp), key=lambda s: s.x)
            assert all(s.x + 2.5 >= 0.0 for s in lane)
            for rear, front in zip(lane, lane[1:], strict=False):
                gap = np.array([front.x - rear.x - 5.0])
                h = leader_constraint(
                    params, 0.067, gap, np.array([rear.speed]), np.array([front.speed]), 1.0
                )
                assert h.h_now[0] >= -1e-9


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("reward.collision=inf", "reward.collision"),
        ("observation.x_scale=nan", "observation.x_scale"),
        ("reward.reward_speed_range=[20.0, 20.0]", "reward_speed_range"),
        ("reward.reward_speed_range=[30.0, 10.0]", "reward_speed_range"),
    ],
)
def test_non_finite_numbers_and_empty_ranges_are_rejected(override, words):
    with pytest.raises(ScenarioError, match=words):
        load_scenario("moderate", [override])


@pytest.mark.parametrize("name", ["/elsewhere/x", "../up", "a b", ""])
def test_a_scenario_name_is_a_slug(name):
    with pytest.raises(ScenarioError, match="name"):
        load_scenario("moderate", [f'name="{name}"'])


def test_set_below_a_key_the_file_gives_a_scalar_is_a_clear_error(tmp_path):
    path = tmp_path / "odd.toml"
    path.write_text(
        'name = "odd"\nshield = 5\n[traffic]\ncav_count_draws = [[1, 2]]\nmain_spawn_x = [10]\nramp_spawn_x = [5]\n'
    )
    with pytest.raises(ScenarioError, match="shield a value"):
        load_scenario(path, ["shield.barrier=braking"])


def test_spawn_grids_must_hold_every_count_the_draws_allow():
    with pytest.raises(ScenarioError, match="ramp_spawn_x has 1 points"):
        load_scenario(
            "moderate",
            ["traffic.main_spawn_x=[10, 60, 110, 160, 210, 260, 310, 360]", "traffic.ramp_spawn_x=[5]"],
        )
