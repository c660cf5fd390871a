"""The safety audit: the adversarial policy, the grid in worker processes, the worst moment, and the guarantee
on a reduced grid (slow)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_hss_sumo.audit import AdversarialPolicy, AuditCase, grid, run_episode, run_grid
from marl_hss_sumo.env.merge_env import LANE_LEFT, SLOWER, MergeEnv
from marl_hss_sumo.scenario import load_scenario, spawn_noise_limit

pytestmark = pytest.mark.sumo


def test_adversarial_policy_brakes_in_bursts_and_merges_whenever_it_can():
    env = MergeEnv(load_scenario("moderate"), shield="hss")
    try:
        policy, rng = AdversarialPolicy(), np.random.default_rng([3])
        env.reset(seed=3)
        slower_runs, merges = [], 0
        run: dict[str, int] = {}
        while env.agents:
            possible = {a for a in env.agents if env.merge_possible(a)}
            actions = policy(env, rng)
            merges += sum(actions[a] == LANE_LEFT for a in possible)
            for agent, action in actions.items():
                if action == SLOWER:
                    run[agent] = run.get(agent, 0) + 1
                elif run.get(agent):
                    slower_runs.append(run.pop(agent))
            env.step(actions)
        assert merges > 0 and max(slower_runs) >= 3  # hard-braking bursts
    finally:
        env.close()


def test_case_overrides_use_the_largest_valid_spawn_noise():
    case = AuditCase("dense", "braking", "random")
    overrides = case.overrides("moderate")
    scenario = load_scenario("moderate", overrides)
    assert scenario.traffic.max_cavs == 12 and scenario.traffic.initial_speed == (20.0, 30.0)
    limit = spawn_noise_limit(load_scenario("moderate", [*overrides, "traffic.spawn_noise=0"])).noise
    assert limit - 0.01 <= scenario.traffic.spawn_noise <= limit


def test_grid_in_workers_locates_the_worst_moment_and_the_baseline_crashes():
    cases = [AuditCase("dense", "braking", "aggressive"), AuditCase("dense", "none", "aggressive")]
    results, records = run_grid("moderate", cases, 4, seed=0, workers=2, chunk=2)
    shielded, unsafe = results
    assert [r.case for r in results] == [c.label for c in cases]
    assert len(records[cases[0].label]) == 4 and shielded.episodes == 4
    assert shielded.collisions == 0 and unsafe.episodes_with_collision > 0
    w = shielded.worst
    assert (
        w is not None
        and w.car.startswith("cav_")
        and math.isfinite(w.x)
        and w.lane in ("main", "acceleration")
    )
    assert w.time_headway == pytest.approx(shielded.min_time_headway)
    assert 0 <= w.seed < 4 and 0 <= w.step < 100


def test_one_episode_is_reproducible_and_reports_comfort():
    env = MergeEnv(load_scenario("light", ["shield.barrier=braking"]), shield="hss")
    try:
        from marl_hss_sumo.audit import CommandProbe

        probe = CommandProbe(env)
        first = run_episode(env, "adversarial", 11, probe)
        again = run_episode(env, "adversarial", 11, probe)
        assert first == again
        assert -12.5 - 1e-9 <= first.max_decel < 0 and first.jerk_count > 0
    finally:
        env.close()


@pytest.mark.slow
def test_reduced_audit_grid_keeps_the_guarantee():
    results, _ = run_grid("moderate", grid(), 40, seed=5000, workers=2)
    for r in results:
        if r.shield == "hss":
            assert r.collisions == 0, r
            if r.barrier == "braking":
                assert r.min_time_headway >= 0.5 - 0.01, r
        else:
            assert r.episodes_with_collision > 0, r


def test_audit_command_writes_its_table_and_records(invoke, tmp_path):
    import pandas as pd

    out = tmp_path / "audit"
    result = invoke("audit", "--episodes", "2", "--densities", "moderate", "--barriers", "braking,none",
                    "--policies", "adversarial", "--workers", "1", "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    table = (out / "audit.md").read_text()
    assert "moderate/braking/adversarial" in table and "moderate/none/adversarial" in table
    episodes = pd.read_csv(out / "episodes.csv")
    assert len(episodes) == 4 and {"worst_x", "initial_h", "max_decel"} <= set(episodes.columns)
    by_case = episodes.groupby("case")["collisions"].sum()
    assert by_case["moderate/braking/adversarial"] == 0 and by_case["moderate/none/adversarial"] > 0


def test_audit_command_rejects_an_unknown_policy_in_one_line(invoke):
    result = invoke("audit", "--policies", "random,sneaky")
    assert result.returncode == 2 and "--policies" in result.stderr and "adversarial" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_audit_report_and_records_are_written_without_the_cli(tmp_path):
    """audit.md, summary.json and episodes.csv from records alone: no SUMO, no command line."""
    import json

    import pandas as pd

    from marl_hss_sumo.audit import EpisodeRecord, Moment, audit_markdown, moment_text, summarise, write_audit

    worst = Moment(seed=3, step=7, car="cav2", time_headway=0.81, x=512.3, y=-1.6, lane="main-0", speed=24.0,
                   leader="hdv1", leader_speed=22.5, gap=19.4)  # fmt: skip
    record = EpisodeRecord(
        seed=3, collisions=1, crash_kinds={"rear-end": 1}, min_time_headway=0.81, initial_h=0.5, infeasible_qps=2,
        shield_interventions=5, lane_change_aborts=0, commits_despite_check=0, solver_fallbacks=0, merge_rate=1.0,
        avg_speed=25.0, sim_steps=100, max_decel=-4.0, jerk_sq_sum=8.0, jerk_count=2, worst=worst,
        first_infeasible=worst,
    )  # fmt: skip
    result = summarise(
        [record], scenario="moderate", shield="hss", barrier="paper", policy="random", elapsed=1.0
    )
    result.case = "moderate-paper-random"
    assert moment_text(None) == "-"
    assert moment_text(worst).startswith(
        "seed 3, step 7, cav2 at x = 512.3 m"
    ) and "TH 0.810 s" in moment_text(worst)
    markdown = audit_markdown([result], episodes=1, seed=3, elapsed=1.0, command="marl-hss-sumo audit")
    assert markdown.startswith("`marl-hss-sumo audit`: 1 cases × 1 episodes (seeds 3–3)")
    assert "| moderate-paper-random | 1 (1/0/0) | 1 | 0.810 | 2 |" in markdown
    assert "First infeasible QP per case" in markdown
    write_audit(tmp_path / "out", [result], {result.case: [record]}, markdown)
    assert (tmp_path / "out" / "audit.md").read_text() == markdown
    assert json.loads((tmp_path / "out" / "summary.json").read_text())[0]["case"] == "moderate-paper-random"
    row = pd.read_csv(tmp_path / "out" / "episodes.csv").iloc[0]
    assert row["case"] == "moderate-paper-random" and row["worst_car"] == "cav2" and row["kind_rear-end"] == 1
    assert "worst_seed" not in row and row["first_infeasible_step"] == 7
