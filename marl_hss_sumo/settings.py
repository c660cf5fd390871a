"""Every setting of a run resolved in one place: the scenario's keys, the learner's and ``train.*``.

``--set KEY=VALUE`` reaches them all: ``--set shield.barrier=braking`` (the scenario file's keys),
``--set learner=NAME`` (which learner trains, from :mod:`marl_hss_sumo.marl.learner`'s registry; default
``mappo``), ``--set mappo.lr_actor=3e-4`` (the learner's config: its keys are under the learner's name) and
``--set train.eval_every=100`` (:class:`TrainConfig`). Values are TOML (``3e-4``, ``true``, ``[64, 64]``) or bare words. An unknown key or a value of the wrong type is a
:class:`ScenarioError` that names the key and what is allowed; the resolved values are what ``config.json``
records.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from marl_hss_sumo.marl import learner as registry
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.scenario import TRAINING_SECTIONS, Scenario, ScenarioError, load_scenario, parse_value

LEARNER_KEY = "learner"  # --set learner=NAME
assert set(TRAINING_SECTIONS) == {LEARNER_KEY, "train", *registry.learner_names()}
# Keys of the schedule that a command sets by its own options, because they change where or how fast a run
# goes, never what it computes.
NOT_SETTABLE = {
    "train.run_dir": "use --out and --name",
    "train.workers": "use --workers",
    "train.copies": "use --copies",
}


@dataclass(frozen=True)
class Settings:
    scenario: Scenario
    learner: str  # the registered name of the learner
    learner_config: Any  # its config class, with every --set NAME.* applied
    train: dict[str, Any]  # TrainConfig fields given by --set train.*; the command adds run_dir and workers


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ScenarioError(f"--set {item!r}: expected KEY=VALUE, e.g. --set shield.barrier=braking")
    key, value = (part.strip() for part in item.split("=", 1))
    return key, value


def chosen_learner(overrides: Sequence[str]) -> str:
    """The learner that ``--set learner=NAME`` picks (the last one given), or the registry's default."""
    name = registry.DEFAULT
    for item in overrides:
        key, value = _split(item)
        if key == LEARNER_KEY:
            name = str(parse_value(value))
            if name not in registry.learner_names():
                raise ScenarioError(f"--set {key}={value}: {registry.UnknownLearner.message(name)}")
    return name


def split_overrides(overrides: Sequence[str]) -> tuple[list[str], dict[str, dict[str, Any]]]:
    """``--set`` items -> (the scenario's items, {LEARNER: {...}, "train": {...}} typed values), where LEARNER is
    the name of the learner that trains (:func:`chosen_learner`)."""
    learner = chosen_learner(overrides)
    classes: dict[str, type] = {learner: registry.config_class(learner), "train": TrainConfig}
    scenario_items: list[str] = []
    sections: dict[str, dict[str, Any]] = {name: {} for name in classes}
    for item in overrides:
        key, value = _split(item)
        if key == LEARNER_KEY:
            continue
        head, _, rest = key.partition(".")
        if head not in classes:
            if head in registry.learner_names():
                raise ScenarioError(
                    f"--set {key}: {head}.* keys are the {head} learner's, and this run's learner is {learner} "
                    f"(--set {LEARNER_KEY}={head} picks {head})"
                )
            if head not in Scenario.model_fields:
                known = ", ".join([*Scenario.model_fields, LEARNER_KEY, *(f"{s}.*" for s in classes)])
                raise ScenarioError(f"--set {key}: unknown key {head!r}; known keys here: {known}")
            scenario_items.append(f"{key}={value}")
            continue
        if key in NOT_SETTABLE:
            raise ScenarioError(f"--set {key}: not a setting of the computation; {NOT_SETTABLE[key]}")
        names = [f.name for f in fields(classes[head]) if f"{head}.{f.name}" not in NOT_SETTABLE]
        if rest not in names:
            known = ", ".join(f"{head}.{n}" for n in names)
            raise ScenarioError(f"--set {key}: unknown key {rest!r}; known keys here: {known}")
        sections[head][rest] = _typed(classes[head], rest, parse_value(value), key)
    return scenario_items, sections


def _typed(cls: type, name: str, value: Any, key: str) -> Any:
    """``value`` as the type of ``cls.name``, or a ScenarioError saying what was expected."""
    hint = typing.get_type_hints(cls)[name]
    if hint is bool:
        ok, want = isinstance(value, bool), "true or false"
    elif hint is int:
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif hint is float:
        ok, want = isinstance(value, int | float) and not isinstance(value, bool), "a number"
        if ok and not math.isfinite(value):  # as every number of a scenario; config.json is strict JSON
            ok, want = False, "a finite number"
        value = float(value) if ok else value
    elif typing.get_origin(hint) is tuple:  # hidden layer sizes
        ok = isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        want, value = "a list of integers, e.g. [128, 128]", tuple(value) if ok else value
    else:
        ok, want = isinstance(value, str), "a word"
    if not ok:
        raise ScenarioError(f"--set {key}: expected {want}, got {value!r}")
    return value


def resolve(scenario: str, overrides: Sequence[str] = ()) -> Settings:
    """The scenario (name or path) with every ``--set`` applied, and the learner's and the schedule's settings."""
    learner = chosen_learner(overrides)
    scenario_items, sections = split_overrides(overrides)
    config = load_scenario(scenario, scenario_items)
    learner_config = checked(registry.config_class(learner), sections[learner], learner)
    return Settings(config, learner, learner_config, sections["train"])


def checked(cls: type, values: Mapping[str, Any], section: str):
    """``cls(**values)`` with its range checks reported as a ScenarioError naming the ``--set`` key."""
    try:
        return cls(**values)
    except ValueError as err:  # "<Class>.<key> is out of range: <value>"
        raise ScenarioError(f"--set {section}.{str(err).split('.', 1)[-1]}") from None


def train_config(flags: Mapping[str, Any], from_set: Mapping[str, Any]) -> TrainConfig:
    """The schedule of a new run: ``train``'s options (``flags``; None: not given) with its ``--set train.*``
    keys (``from_set``, as :func:`resolve` gives them); the same key given both ways, differently, is a
    ScenarioError, as is a value out of range."""
    given = {k: v for k, v in flags.items() if v is not None}
    for key in sorted(set(given) & set(from_set)):
        if given[key] != from_set[key]:
            raise ScenarioError(
                f"--{key.replace('_', '-')} {given[key]} and --set train.{key}={from_set[key]} disagree; give one"
            )
    return checked(TrainConfig, {**given, **from_set}, "train")
