"""The trainer on the real SUMO env: 2 SUMO workers, a resume in this process and an evaluation with FCD for the
first episode."""

from __future__ import annotations

import functools

import pytest

from marl_hss_sumo.marl.evaluation import evaluate_checkpoint
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.marl.trainer import resume, train

pytestmark = pytest.mark.sumo


def _factory():
    from marl_hss_sumo.env.merge_env import make_env

    return functools.partial(make_env, "light", "hss")


def test_trainer_on_sumo_env(tmp_path):
    run = tmp_path / "run"
    cfg = TrainConfig(
        episodes=4, episodes_per_update=2, eval_every=4, eval_episodes=2, workers=2, run_dir=str(run)
    )
    result = train(_factory(), None, cfg, run_config={"scenario": "light", "shield": "hss"})
    assert result.status == "completed"
    assert {"avg_speed_mean", "crash_count", "min_time_headway_min", "shield_interventions_mean"} <= set(
        result.last_eval
    )
    assert resume(run, _factory(), workers=1, episodes=6).episodes_done == 6

    fcd = tmp_path / "fcd-0.xml"
    df, summary = evaluate_checkpoint(
        run / "checkpoints" / "last.pt",
        _factory(),
        seeds=[1, 2],
        workers=1,  # options reaching spawned workers: test_trainer_smoke's evaluation with workers
        options=lambda i, s: {"fcd_file": str(fcd)} if i == 0 else None,
    )
    assert len(df) == 2 and summary["crash_count"] == 0 and fcd.is_file()
