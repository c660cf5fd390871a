"""The training machinery on the toy env: run directory, resume, Ctrl-C, determinism, workers, evaluation."""

from __future__ import annotations

import csv
import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from toy_envs import (
    HANG_S,
    make_failing_env,
    make_hanging_env,
    make_interrupting_env,
    make_nan_reward_env,
    make_options_env,
)

from marl_hss_sumo.marl.checkpoints import load_checkpoint
from marl_hss_sumo.marl.evaluation import evaluate_checkpoint
from marl_hss_sumo.marl.mappo import MAPPOConfig
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.marl.toy_env import CueMatchEnv, make_cue_match_env
from marl_hss_sumo.marl.trainer import Progress, resume, train
from marl_hss_sumo.marl.workers import EpisodeTask, RolloutWorkers, WorkerError

# --- helpers ----------------------------------------------------------------------------------------------------


def _cfg(run_dir: Path, **kw: Any) -> TrainConfig:
    base = dict(
        episodes=24,
        episodes_per_update=8,
        eval_every=16,
        eval_episodes=4,
        seed=0,
        workers=1,
        run_dir=str(run_dir),
    )
    return TrainConfig(**{**base, **kw})


def _rows(path: Path, drop: tuple[str, ...] = ("time_s",)) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def _actor(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run_dir / "checkpoints" / "last.pt")["agent"]["actor"]


# --- tests ------------------------------------------------------------------------------------------------------


def test_run_directory_resume_and_worker_independence(tmp_path):
    run = tmp_path / "run"
    seen: list[Progress] = []
    result = train(
        make_cue_match_env,
        MAPPOConfig(),
        _cfg(run, workers=2),
        run_config={"scenario": "toy"},
        manifest_extra={"sumo": "none"},
        progress=seen.append,
    )
    assert result.status == "completed" and result.episodes_done == 24
    for rel in (
        "config.json",
        "manifest.json",
        "metrics/episodes.csv",
        "metrics/evaluations.csv",
        "checkpoints/last.pt",
        "checkpoints/best.pt",
    ):
        assert (run / rel).is_file(), rel
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert not list(run.rglob(".*.tmp-*")), "no temporary files left behind"
    config = json.loads((run / "config.json").read_text())
    assert (
        config["run"] == {"scenario": "toy"}
        and config["train"]["episodes"] == 24
        and config["mappo"]["gamma"] == 0.99
    )
    manifest = json.loads((run / "manifest.json").read_text())
    assert {"git", "python", "packages", "seeds", "workers", "extra"} <= set(manifest)
    assert (
        manifest["extra"] == {"sumo": "none"} and manifest["workers"] == 2 and manifest["packages"]["torch"]
    )
    assert [int(r["episode"]) for r in _rows(run / "metrics/episodes.csv")] == list(range(24))
    assert [int(r["episode"]) for r in _rows(run / "metrics/evaluations.csv")] == [
        16,
        24,
    ]  # every 16 and at the end
    assert [p.phase for p in seen] == ["train", "eval", "eval", "done"]
    assert seen[-1].episodes_done == 24 and seen[-1].last_eval is not None

    # Resume with another worker count and a longer schedule: the counter continues, no CSV row twice.
    result = resume(run, make_cue_match_env, workers=1, episodes=40)
    assert result.status == "completed" and result.episodes_done == 40
    assert [int(r["episode"]) for r in _rows(run / "metrics/episodes.csv")] == list(range(40))
    assert [int(r["episode"]) for r in _rows(run / "metrics/evaluations.csv")] == [16, 24, 32, 40]
    assert len(json.loads((run / "manifest.json").read_text())["resumes"]) == 1

    # The same 40 episodes in one go on 1 worker: identical episodes, evaluations and weights.
    straight = tmp_path / "straight"
    train(make_cue_match_env, MAPPOConfig(), _cfg(straight, episodes=40, workers=1))
    assert _rows(straight / "metrics/episodes.csv") == _rows(run / "metrics/episodes.csv")
    evals_straight = {r["episode"]: r for r in _rows(straight / "metrics/evaluations.csv")}
    evals_resumed = {r["episode"]: r for r in _rows(run / "metrics/evaluations.csv")}
    for ep in ("16", "32", "40"):
        assert evals_straight[ep] == evals_resumed[ep]
    for key, value in _actor(straight).items():
        assert torch.equal(value, _actor(run)[key]), key


def test_same_seed_same_first_evaluation_and_workers_do_not_matter(tmp_path):
    firsts = []
    for name, seed, workers in (("a", 5, 1), ("b", 5, 1), ("c", 5, 2), ("d", 6, 1)):
        train(
            make_cue_match_env,
            MAPPOConfig(),
            _cfg(tmp_path / name, episodes=16, seed=seed, workers=workers, eval_episodes=6),
        )
        firsts.append(_rows(tmp_path / name / "metrics/evaluations.csv")[0])
    assert firsts[0] == firsts[1] == firsts[2]
    assert firsts[3] != firsts[0]  # another seed is another run


def test_keyboard_interrupt_keeps_last_update_and_resume_drops_extra_rows(tmp_path):
    run = tmp_path / "run"
    result = train(make_interrupting_env, MAPPOConfig(), _cfg(run, episodes=32, eval_every=8))
    assert result.status == "interrupted" and result.episodes_done == 16
    assert load_checkpoint(run / "checkpoints/last.pt")["episodes_done"] == 16
    # Rows written after the checkpoint (or half-written) must not survive a resume.
    with open(run / "metrics/episodes.csv", "a") as f:
        f.write("16,16,3,0.1,1.0,5.0,2.0,0.0,0.0,0.5\n17,17,3,0.1,1.")
    with open(run / "metrics/evaluations.csv", "a") as f:
        f.write("24,1.0,4.0,9.0,9.0,2.0,0.0,0.0,1.0,0.1,0.0\n")
    result = resume(run, make_cue_match_env)
    assert result.status == "completed" and result.episodes_done == 32
    assert [int(r["episode"]) for r in _rows(run / "metrics/episodes.csv")] == list(range(32))
    assert [int(r["episode"]) for r in _rows(run / "metrics/evaluations.csv")] == [8, 16, 24, 32]


def test_train_refuses_a_non_empty_run_dir(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "something").write_text("x")
    with pytest.raises(FileExistsError):
        train(make_cue_match_env, MAPPOConfig(), _cfg(tmp_path / "run"))


def test_worker_error_is_reraised_with_its_traceback():
    with RolloutWorkers(make_failing_env, 2) as pool:
        from marl_hss_sumo.marl.mappo import MAPPO

        params = MAPPO(pool.spec, MAPPOConfig()).rollout_policy()
        ok = pool.run(params, [EpisodeTask(s, (0, s)) for s in (0, 1)])
        assert len(ok) == 2
        with pytest.raises(WorkerError, match=r"(?s)failed:.*Traceback.*boom at seed 3") as err:
            pool.run(params, [EpisodeTask(s, (0, s)) for s in (1, 2, 3, 4)])
        assert err.value.summary.endswith("failed: RuntimeError: boom at seed 3")  # type and message


def test_a_hung_worker_is_an_error_naming_it_not_a_hang():
    from marl_hss_sumo.marl.mappo import MAPPO

    with RolloutWorkers(make_hanging_env, 2) as pool:  # the default timeout (300 s) while the workers warm up
        params = MAPPO(pool.spec, MAPPOConfig()).rollout_policy()
        # A worker's first batch takes seconds on a loaded machine (2.5 s at a load of 6 on 2 cores); later ones,
        # milliseconds. So warm both up first, then time out after 5 s: hundreds of times a warm batch, so a slow
        # but live worker is never the one named.
        pool.run(params, [EpisodeTask(s, (0, s)) for s in (1, 2, 4, 5)])
        pool.task_timeout = 5.0
        # Four one-episode chunks, two in flight per worker: worker 0 plays seeds 1 and 3, worker 1 seeds 2 and 4.
        # Worker 0 hangs on seed 3, for far longer than the timeout: the error comes long before the hang would
        # end, whatever the load.
        started = time.monotonic()
        with pytest.raises(WorkerError) as err:
            pool.run(params, [EpisodeTask(s, (0, s)) for s in (1, 2, 3, 4)])
        assert time.monotonic() - started < HANG_S / 10
        assert str(err.value) == (
            "rollout worker(s) 0 sent no result for 5 s (hung; 1 of 4 episodes of the batch outstanding)"
        )
        pool.close(timeout=1.0)  # the hung worker does not answer: killed after 1 s, not the default 10


def test_a_worker_that_died_between_batches_is_an_error_naming_it():
    from marl_hss_sumo.marl.mappo import MAPPO

    with RolloutWorkers(make_cue_match_env, 2) as pool:
        params = MAPPO(pool.spec, MAPPOConfig()).rollout_policy()
        pool.run(params, [EpisodeTask(s, (0, s)) for s in (0, 1)])
        pool._procs[1].kill()
        pool._procs[1].join(5)
        with pytest.raises(WorkerError, match="rollout worker 1 died"):
            pool.run(params, [EpisodeTask(s, (0, s)) for s in (2, 3)])


def test_evaluate_checkpoint_with_options_and_workers(tmp_path):
    run = tmp_path / "run"
    train(make_options_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8))
    seeds = [11, 12, 13, 14, 15]

    def options(i: int, seed: int) -> dict[str, str] | None:
        return {"fcd_file": str(tmp_path / f"fcd-{i}.xml")} if i < 2 else None

    df, summary = evaluate_checkpoint(
        run / "checkpoints/best.pt", make_options_env, seeds, workers=2, options=options
    )
    assert list(df["env_seed"]) == seeds and list(df["got_fcd"]) == [1.0, 1.0, 0.0, 0.0, 0.0]
    assert {"reward_mean", "reward_se", "crash_count", "episodes", "checkpoint_episode"} <= set(summary)
    df1, summary1 = evaluate_checkpoint(
        run / "checkpoints/best.pt", make_options_env, seeds, workers=1, deterministic=False
    )
    df2, _ = evaluate_checkpoint(
        run / "checkpoints/best.pt", make_options_env, seeds, workers=2, deterministic=False
    )
    np.testing.assert_array_equal(df1["reward"], df2["reward"])


def test_unpicklable_env_factory_is_a_clear_error():
    with pytest.raises(TypeError, match="picklable"):
        RolloutWorkers(lambda: CueMatchEnv(), 2)


@pytest.mark.slow
def test_learns_with_two_workers_and_stochastic_evaluation(tmp_path):
    result = train(
        make_cue_match_env,
        MAPPOConfig(),
        _cfg(
            tmp_path / "run",
            episodes=960,
            episodes_per_update=32,
            eval_every=320,
            eval_episodes=20,
            workers=2,
            eval_deterministic=False,
        ),
    )
    assert result.status == "completed"
    assert result.last_eval["match_rate_mean"] > 0.85 and result.last_eval["reward_mean"] > 6.0


def test_a_second_train_on_a_run_directory_in_use_is_refused(tmp_path):
    from marl_hss_sumo.marl.run_dir import RunDirectory, RunDirectoryLocked

    run = tmp_path / "run"
    holder = RunDirectory(run)
    holder.lock()  # as a running train holds it
    try:
        with pytest.raises(RunDirectoryLocked, match="is in use by pid"):
            train(make_cue_match_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8))
    finally:
        holder.unlock()
    result = train(make_cue_match_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8))  # free again
    assert result.status == "completed"


def test_metric_columns_added_by_newer_code_are_kept(tmp_path):
    from marl_hss_sumo.marl.run_dir import CsvLog

    path = tmp_path / "episodes.csv"
    CsvLog(path).append([{"episode": 0, "reward": 1.5}])
    log = CsvLog(path)  # a resume with newer code
    log.append([{"episode": 1, "reward": 2.5, "solver_fallbacks": 0}])
    rows = _rows(path)
    assert list(rows[0]) == ["episode", "reward", "solver_fallbacks"]
    assert rows[0]["solver_fallbacks"] == "" and rows[1]["solver_fallbacks"] == "0"


def test_checkpoints_record_their_provenance_and_refuse_another_scenario(tmp_path):
    scenario = {"name": "toy", "shield": {"barrier": "braking"}}
    run = tmp_path / "run"
    train(
        make_cue_match_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8),
        run_config={"scenario": scenario, "shield": "hss"},
    )  # fmt: skip
    ckpt = load_checkpoint(run / "checkpoints" / "best.pt")
    assert ckpt["provenance"]["barrier"] == "braking" and ckpt["provenance"]["shield"] == "hss"
    assert len(ckpt["provenance"]["scenario_sha256"]) == 16
    same = {"scenario": scenario, "shield": "hss"}
    evaluate_checkpoint(run / "checkpoints" / "best.pt", make_cue_match_env, [1], run_config=same)
    other = {"scenario": {**scenario, "shield": {"barrier": "paper"}}, "shield": "hss"}
    with pytest.raises(ValueError, match="trained on another scenario"):
        evaluate_checkpoint(run / "checkpoints" / "best.pt", make_cue_match_env, [1], run_config=other)
    with pytest.raises(ValueError, match="trained with shield 'hss'"):
        evaluate_checkpoint(
            run / "checkpoints" / "best.pt", make_cue_match_env, [1], run_config={"shield": "none"}
        )


def test_resume_refuses_a_run_whose_scenario_was_edited(tmp_path):
    run = tmp_path / "run"
    scenario = {"name": "toy", "shield": {"barrier": "paper"}}
    train(
        make_cue_match_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8),
        run_config={"scenario": scenario, "shield": "hss"},
    )  # fmt: skip
    config = json.loads((run / "config.json").read_text())
    config["run"]["scenario"]["shield"]["barrier"] = "braking"  # valid, but not what the run trained on
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="trained on another scenario"):
        resume(run, make_cue_match_env, episodes=16)


def test_a_non_finite_reward_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    from marl_hss_sumo.marl.trainer import NonFiniteError

    run = tmp_path / "run"
    with pytest.raises(NonFiniteError, match="non-finite reward"):
        train(make_nan_reward_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8))
    assert (
        load_checkpoint(run / "checkpoints" / "last.pt")["episodes_done"] == 0
    )  # the state before any update


def test_a_failing_replace_during_a_checkpoint_corrupts_nothing(tmp_path, monkeypatch):
    import errno
    import os

    run = tmp_path / "run"
    train(make_cue_match_env, MAPPOConfig(), _cfg(run, episodes=8, eval_every=8))
    before = (run / "checkpoints" / "last.pt").read_bytes()
    real_replace = os.replace

    def full_disk(src, dst):
        if str(dst).endswith("last.pt"):
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space left"):
        resume(run, make_cue_match_env, episodes=16)
    assert (run / "checkpoints" / "last.pt").read_bytes() == before  # the old checkpoint, whole
    assert load_checkpoint(run / "checkpoints" / "last.pt")["episodes_done"] == 8
    assert not list((run / "checkpoints").glob(".*tmp*"))  # no half-written leftovers


def test_a_run_is_named_by_its_label_seed_and_time_or_by_a_slug():
    from marl_hss_sumo.marl.run_dir import run_name

    assert run_name("light-hss", 3, "mine.v2") == "mine.v2"
    assert re.fullmatch(r"light-hss-seed3-\d{8}-\d{6}", run_name("light-hss", 3))
    for bad in ("../elsewhere", "a/b", "-x", ""):
        with pytest.raises(ValueError, match="use letters, digits"):
            run_name("light-hss", 3, bad)


def test_sigterm_inside_stops_as_ctrl_c_does_and_the_handler_is_restored():
    import os
    import signal

    from marl_hss_sumo.marl.trainer import sigterm_as_interrupt

    before = signal.getsignal(signal.SIGTERM)
    with sigterm_as_interrupt() as received, pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert received == [signal.SIGTERM] and signal.getsignal(signal.SIGTERM) is before
    with sigterm_as_interrupt() as received:
        pass
    assert received == []


def test_the_schedule_of_options_and_set_keys_refuses_a_disagreement():
    from marl_hss_sumo.scenario import ScenarioError
    from marl_hss_sumo.settings import train_config

    schedule = train_config({"episodes": 40, "seed": None}, {"eval_every": 20})
    assert (schedule.episodes, schedule.eval_every, schedule.seed) == (40, 20, 0)
    assert train_config({"episodes": 40}, {"episodes": 40}).episodes == 40
    with pytest.raises(ScenarioError, match="--episodes 2 and --set train.episodes=3 disagree"):
        train_config({"episodes": 2}, {"episodes": 3})
    with pytest.raises(ScenarioError, match="--set train.eval_every"):
        train_config({}, {"eval_every": 0})


def test_the_names_that_moved_out_of_the_trainer_are_still_importable_from_it():
    from marl_hss_sumo.marl import checkpoints, evaluation, run_dir, schedule, trainer

    assert (
        trainer.load_actor is checkpoints.load_actor
        and trainer.load_checkpoint is checkpoints.load_checkpoint
    )
    assert (
        trainer.evaluate_checkpoint is evaluation.evaluate_checkpoint
        and trainer.summarize is evaluation.summarize
    )
    assert trainer.read_run_config is run_dir.read_run_config and trainer.run_name is run_dir.run_name
    assert trainer.RunDirectoryLocked is run_dir.RunDirectoryLocked
    assert trainer.TrainConfig is schedule.TrainConfig and trainer.heldout_seeds is schedule.heldout_seeds
    assert trainer.eval_seeds is schedule.eval_seeds
