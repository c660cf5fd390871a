"""Checkpoints: what one holds, writing and reading it, where it came from, and the actor inside.

A checkpoint is a dict saved with ``torch.save`` and read back with ``torch.load(weights_only=True)``; its keys are
those :func:`build` writes. It records its provenance (the scenario's hash, the shield, the barrier, the commit),
and a checkpoint from another scenario or shield than its run's is refused.
"""

from __future__ import annotations

import hashlib
import io
import json
import sys
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from marl_hss_sumo import atomic

from . import learner as registry
from .learner import Learner
from .rollout import EnvSpec, TrainedActor
from .run_dir import RunDirectory, git_info, read_run_config
from .schedule import TrainConfig

CHECKPOINT_FORMAT = 1


def build(
    agent: Learner,
    *,
    learner: str,
    learner_config: Any,
    train_config: TrainConfig,
    episodes_done: int,
    updates_done: int,
    train_time_s: float,
    best: Mapping[str, float] | None,
    last_eval: Mapping[str, float] | None,
    provenance: Mapping[str, Any],
) -> dict[str, Any]:
    """A checkpoint of a training at a batch's end: the learner's state, torch's generator, the counters, the
    configs, the best and latest evaluation and its provenance."""
    return {
        "format": CHECKPOINT_FORMAT,
        "episodes_done": episodes_done,
        "updates_done": updates_done,
        "train_time_s": train_time_s,
        "learner": learner,
        f"{learner}_config": learner_config.to_dict(),
        "train_config": asdict(train_config),
        "env_spec": asdict(agent.spec),
        "agent": agent.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "best": best,
        "last_eval": last_eval,
        "provenance": provenance,
    }


def save(path: Path, ckpt: Mapping[str, Any]) -> None:
    """``ckpt`` to ``path``, whole or not at all (marl_hss_sumo.atomic)."""
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic.write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint as a dict (see :func:`build` for its keys); ValueError if it is not one."""
    try:
        ckpt = torch.load(Path(path), weights_only=True)
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError ... for a bad file
        first_line = (str(err).strip().splitlines() or [""])[0][:160]
        raise ValueError(
            f"{path} is not a readable marl-hss-sumo checkpoint ({type(err).__name__}: {first_line})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} has checkpoint format {found!r}, expected {CHECKPOINT_FORMAT}")
    return ckpt


def env_spec(ckpt: Mapping[str, Any]) -> EnvSpec:
    """The env spec a checkpoint's learner was built for."""
    return EnvSpec(**{**ckpt["env_spec"], "agents": tuple(ckpt["env_spec"]["agents"])})


def checkpoint_learner(ckpt: Mapping[str, Any]) -> str:
    """The name of the learner a checkpoint holds (one from before the registry: ``learner.LEGACY``)."""
    return str(ckpt.get("learner", registry.LEGACY))


def checkpoint_learner_config(ckpt: Mapping[str, Any]) -> Any:
    """The config of the learner a checkpoint holds; UnknownLearner when this code has no such learner."""
    name = checkpoint_learner(ckpt)
    return registry.config_class(name).from_dict(ckpt[f"{name}_config"])


# ------------------------------------------------------------------------------------------------------ provenance


def provenance(run_config: Mapping[str, Any]) -> dict[str, Any]:
    """What a checkpoint records of where it came from: the resolved scenario's hash, the shield mode and barrier,
    and the code's commit. ``run_config`` is RUN/config.json's ``run`` part (``scenario`` and ``shield``)."""
    scenario = run_config.get("scenario")
    digest = (
        hashlib.sha256(json.dumps(scenario, sort_keys=True).encode()).hexdigest()[:16] if scenario else None
    )
    barrier = scenario.get("shield", {}).get("barrier") if isinstance(scenario, Mapping) else None
    return {
        "scenario": scenario.get("name") if isinstance(scenario, Mapping) else None,
        "scenario_sha256": digest,
        "shield": run_config.get("shield"),
        "barrier": barrier,
        "git_commit": git_info()["commit"],
    }


_WARNED_CODE_CHANGE: set[str] = set()


def check_provenance(ckpt: Mapping[str, Any], run_config: Mapping[str, Any], path: str | Path) -> None:
    """Refuse a checkpoint whose scenario, shield or barrier differs from ``run_config``'s; warn once when the code
    changed since it was written. Checkpoints from before provenance was recorded pass unchecked."""
    stored = ckpt.get("provenance")
    if not stored or not stored.get("scenario_sha256"):
        return
    now = provenance(run_config)
    if now["scenario_sha256"] and now["scenario_sha256"] != stored["scenario_sha256"]:
        raise ValueError(
            f"{path} was trained on another scenario ({stored['scenario']}, hash {stored['scenario_sha256']}, "
            f"shield {stored['shield']}, barrier {stored['barrier']}) than this run's ({now['scenario']}, hash "
            f"{now['scenario_sha256']}, shield {now['shield']}, barrier {now['barrier']}): use the run it belongs to"
        )
    if now["shield"] and now["shield"] != stored["shield"]:
        raise ValueError(
            f"{path} was trained with shield {stored['shield']!r}, this run uses {now['shield']!r}"
        )
    commit, then = now["git_commit"], stored.get("git_commit")
    if commit and then and commit != then and str(path) not in _WARNED_CODE_CHANGE:
        _WARNED_CODE_CHANGE.add(str(path))
        print(
            f"warning: {path} was written by code at commit {then[:10]}, this is {commit[:10]}: results may differ",
            file=sys.stderr,
        )


# ----------------------------------------------------------------------------------------------------- the actor


def checkpoint_run(path: str | Path) -> tuple[Path, Path | None]:
    """``(checkpoint file, its run directory or None)`` for a run directory (its ``checkpoints/best.pt``) or a
    checkpoint file (its run: the folder above ``checkpoints/`` when that has a ``config.json``)."""
    path = Path(path)
    if path.is_dir():
        run = RunDirectory(path)
        if not run.config_file.is_file():
            raise ValueError(
                f"{path} is not a run directory (no config.json); give the folder `train` created"
            )
        if not run.best_checkpoint.is_file():
            raise ValueError(f"{path} has no checkpoints/best.pt yet: it never finished an evaluation")
        return run.best_checkpoint, path
    if not path.is_file():
        raise ValueError(f"{path} is neither a run directory nor a checkpoint file")
    run = RunDirectory(path.parent.parent)
    return path, run.path if path.parent.name == "checkpoints" and run.config_file.is_file() else None


def load_actor(path: str | Path, run_config: Mapping[str, Any] | None = None) -> TrainedActor:
    """A checkpoint's actor (:class:`~marl_hss_sumo.marl.rollout.TrainedActor`): what ``evaluate``, ``stress
    --checkpoint``, ``audit --policies trained:RUN`` and the scripts play, and nothing of the critic.

    ``path``: a checkpoint file, or a run directory (its best checkpoint). ``run_config``: RUN/config.json's ``run``
    part of the run the checkpoint belongs to; by default the run directory's own, when the checkpoint lies in
    one (:func:`checkpoint_run`). A checkpoint trained on another scenario, shield or barrier than that run's is
    refused (:func:`check_provenance`), and the run scenario's ``observation`` section gives the actor's feature
    scales (None, unchecked, when no run is known)."""
    path, run = checkpoint_run(path)
    if run_config is None and run is not None:
        try:
            run_config = read_run_config(run).get("run", {})
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
            raise ValueError(f"{run}/config.json is not a marl-hss-sumo run config ({err})") from None
    ckpt = load_checkpoint(path)
    if run_config is not None:
        check_provenance(ckpt, run_config, path)
    try:
        spec = env_spec(ckpt)
        tcfg = TrainConfig.from_dict(ckpt["train_config"])
        name, config = checkpoint_learner(ckpt), checkpoint_learner_config(ckpt)
        state, episodes_done = ckpt["agent"], int(ckpt["episodes_done"])
        policy = registry.learner_class(name).policy_from_state(spec, config, state)
    except (KeyError, ValueError, TypeError, AttributeError) as err:
        raise ValueError(f"{path} holds no actor this code can read ({type(err).__name__}: {err})") from None
    except RuntimeError as err:
        first_line = (str(err).strip().splitlines() or [""])[0][:160]
        raise ValueError(
            f"{path}: the actor's weights do not fit its env_spec ({spec.obs_dim} features, {spec.n_actions} "
            f"actions) and {name}_config: the file is damaged ({first_line})"
        ) from None
    scenario = (run_config or {}).get("scenario")
    observation = scenario.get("observation") if isinstance(scenario, Mapping) else None
    return TrainedActor(
        source=str(path), policy=policy, obs_dim=spec.obs_dim,
        n_actions=spec.n_actions, observation=dict(observation) if isinstance(observation, Mapping) else None,
        deterministic=tcfg.eval_deterministic, seed=tcfg.seed, episodes_done=episodes_done,
    )  # fmt: skip
