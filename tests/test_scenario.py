from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from marl_hss_sumo.scenario import ScenarioError, draw_spawns, load_scenario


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
    assert "shield.barrier" in str(err.value) and "'paper' or 'braking'" in str(err.value)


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
    with pytest.raises(ScenarioError, match=r"unknown scenario 'heavy'.*light, moderate"):
        load_scenario("heavy")
