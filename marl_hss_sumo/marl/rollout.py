"""Run an episode of a PettingZoo ``ParallelEnv`` with a learner's rollout policy (or several side by side on an
env with the batch API: :func:`run_batch`), and record each as a ``Trajectory``.

No torch: the policy is whatever the learner's ``rollout_policy()`` gives (:class:`~.learner.RolloutPolicy`; for
MAPPO the compiled actor of :mod:`.mappo_actor`), so worker processes skip importing torch altogether.

Episode randomness is explicit: the env is reset with ``seed`` and the policy samples from a numpy ``Generator``
built from ``episode_rng_seed``, so an episode depends only on (actor weights, env seed, sampling seed), never on
which process ran it or what ran before.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from marl_hss_sumo.batch_api import BatchStep, has_batch_api

from .buffer import Trajectory

if TYPE_CHECKING:
    from .learner import RolloutPolicy


@dataclass(frozen=True)
class EnvSpec:
    """What the learner needs to know about an env: the agent pool and the (shared) space sizes."""

    agents: tuple[str, ...]  # env.possible_agents, the fixed pool; trajectories are indexed in this order
    obs_dim: int  # flattened observation size, the same for every agent
    state_dim: int  # size of env.state()
    n_actions: int  # Discrete(n), the same for every agent

    @classmethod
    def from_env(cls, env: Any) -> EnvSpec:
        agents = tuple(env.possible_agents)
        obs_shapes = {tuple(env.observation_space(a).shape) for a in agents}
        action_ns = {int(env.action_space(a).n) for a in agents}
        if len(obs_shapes) != 1 or len(action_ns) != 1:
            raise ValueError(
                "MAPPO with a shared actor needs the same observation and Discrete action space for all agents"
            )
        state_space = getattr(env, "state_space", None)
        if state_space is not None and getattr(state_space, "shape", None):
            state_dim = int(np.prod(state_space.shape))
        else:  # no declared state space: look at one state
            env.reset(seed=0)
            state_dim = int(np.asarray(env.state()).size)
        return cls(agents, int(np.prod(obs_shapes.pop())), state_dim, action_ns.pop())


def __getattr__(name: str) -> Any:
    if name == "NumpyActor":  # its old home: it is MAPPO's rollout actor now
        from .mappo_actor import NumpyActor

        return NumpyActor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# The observation settings that give a feature its meaning (``marl_hss_sumo.env.observation.kinematics`` divides
# by them): an actor trained with one value reads another as other numbers. ``neighbours`` sets the observation's
# size (checked as such); ``perception_range`` only decides which cars are seen, so it may differ.
FEATURE_SCALES = ("x_scale", "y_scale", "v_scale", "heading_scale")


@dataclass(frozen=True, eq=False)
class TrainedActor:
    """What playing a checkpoint's shared actor needs, and nothing of its critic: its rollout policy, the sizes of its input and output, and the observation settings it trained on. Built by
    :func:`marl_hss_sumo.marl.checkpoints.load_actor`; picklable without torch (worker processes get it as it is).

    Each CAV acts on its own observation, so the actor drives any number of cars: an env fits it when its
    observation size and action count are the actor's, and its feature scales the training's (:meth:`check`).
    The agent count, the density and the spawn grid may differ."""

    source: str  # the checkpoint's path, for messages
    policy: RolloutPolicy  # the learner's ``policy_from_state`` of the checkpoint
    obs_dim: int
    n_actions: int
    observation: dict[str, Any] | None  # the training scenario's ``observation`` section, when known
    deterministic: bool  # the run's evaluation mode (TrainConfig.eval_deterministic)
    seed: int  # the run's seed (stochastic evaluation samples from SeedSequence([seed, 1, i]))
    episodes_done: int  # training episodes behind the checkpoint

    @property
    def params(self) -> tuple[np.ndarray, ...]:
        """The policy's weights, where it has them as a list of arrays (MAPPO's: [W0, b0, W1, b1, ...])."""
        return tuple(self.policy.params)  # type: ignore[attr-defined]

    def numpy_actor(self) -> RolloutPolicy:
        """The old name of :attr:`policy`."""
        return self.policy

    def check(self, obs_dim: int, n_actions: int, observation: dict[str, Any] | None = None) -> None:
        """ValueError naming what differs when an env with these spaces (and this ``observation`` section of its
        scenario) does not fit the actor."""
        trained = self.observation or {}
        here = observation or {}
        problems = []
        if obs_dim != self.obs_dim:
            hint = ""
            if (
                "neighbours" in trained
                and "neighbours" in here
                and trained["neighbours"] != here["neighbours"]
            ):
                hint = f" (observation.neighbours = {here['neighbours']} here, {trained['neighbours']} in training)"
            problems.append(
                f"observation has {obs_dim} features, the checkpoint's actor takes {self.obs_dim}{hint}"
            )
        if n_actions != self.n_actions:
            problems.append(
                f"the env has {n_actions} actions, the checkpoint's actor chooses among {self.n_actions}"
            )
        for key in FEATURE_SCALES:
            if key in trained and key in here and float(trained[key]) != float(here[key]):
                problems.append(
                    f"observation.{key} = {here[key]!r} here, {trained[key]!r} in training (the features would "
                    f"mean other numbers; --set observation.{key}={trained[key]!r})"
                )
        if problems:
            raise ValueError(
                f"the scenario does not fit the actor of {self.source}: {'; '.join(problems)} (the agent count, "
                "density and spawn grid may differ from the training's; the observation and the actions may not)"
            )


def run_episode(
    env: Any,
    policy: RolloutPolicy,
    seed: int,
    *,
    deterministic: bool = False,
    episode_rng_seed: Sequence[int] | int | None = None,
    options: dict[str, Any] | None = None,
    spec: EnvSpec | None = None,
    max_steps: int = 100_000,
    record: bool = True,
) -> tuple[Trajectory | None, dict[str, float]]:
    """Play one episode; return its trajectory and metrics.

    ``episode_rng_seed`` seeds the policy's sampling (``numpy.random.SeedSequence`` entropy, default ``seed``).
    ``record=False`` (evaluations) returns no trajectory and skips building one: no per-step rows, no
    ``env.state()``; the actions, and so the metrics, are the same.
    Metrics: ``reward`` (sum over steps of the mean raw reward of the agents that acted), ``length`` (policy steps),
    ``n_agents`` (agents at reset), plus every item of ``env.episode_metrics()`` when the env has that method.

    It is :func:`run_batch` with a batch of one: an env with the batch API plays it as such, any other
    ``ParallelEnv`` through :class:`_BatchOfOne`, and so does an env with reset ``options`` or a render mode (its
    PettingZoo ``reset`` and ``step`` record and show the episode). One loop plays every episode.
    """
    if seed is None:
        raise ValueError(
            "run_episode: give the episode's seed (an episode depends only on its seeds), not None"
        )
    spec = spec or EnvSpec.from_env(env)
    batch_api = has_batch_api(env) and options is None and getattr(env, "render_mode", None) is None
    batch_env = env if batch_api else _BatchOfOne(env, spec, options)
    (result,) = run_batch(
        batch_env, policy, [seed], deterministic=deterministic, episode_rng_seeds=[episode_rng_seed], spec=spec,
        max_steps=max_steps, record=record,
    )  # fmt: skip
    return result


class _BatchOfOne:
    """A PettingZoo ``ParallelEnv`` through :func:`run_batch`'s batch API, as a batch of one episode; ``options``
    go to its ``reset``. Rows are in ``spec.agents`` order, as the env's own batch API has them."""

    def __init__(self, env: Any, spec: EnvSpec, options: dict[str, Any] | None):
        self.env, self.options = env, options
        self._index = {a: i for i, a in enumerate(spec.agents)}
        self._shape = (1, len(spec.agents))
        self._obs_dim = spec.obs_dim

    def _slots(self, agents: Sequence[str]) -> list[int]:
        return [self._index[a] for a in agents]

    def _rows(self, observations: dict[str, Any]) -> np.ndarray:
        rows = np.zeros((*self._shape, self._obs_dim), np.float32)
        if observations:  # one conversion for all agents
            rows[0, self._slots(observations)] = np.asarray(list(observations.values()), np.float32).reshape(
                len(observations), -1
            )
        return rows

    def reset_batch(self, seeds: Sequence[int]) -> np.ndarray:
        (seed,) = seeds
        observations, _ = self.env.reset(seed=seed, options=self.options)
        return self._rows(observations)

    def acting(self) -> np.ndarray:
        mask = np.zeros(self._shape, bool)
        mask[0, self._slots(self.env.agents)] = True
        return mask

    def step_batch(self, actions: np.ndarray) -> BatchStep:
        agents = list(self.env.agents)
        slots = self._slots(agents)
        observations, rewards, terminated, truncated, _ = self.env.step(
            dict(zip(agents, actions[0, slots].tolist(), strict=True))
        )
        reward_rows = np.zeros(self._shape)
        acted, terminated_rows, truncated_rows = (np.zeros(self._shape, bool) for _ in range(3))
        reward_rows[0, slots] = [rewards[a] for a in agents]
        acted[0, slots] = True
        terminated_rows[0, slots] = [bool(terminated[a]) for a in agents]
        truncated_rows[0, slots] = [bool(truncated[a]) for a in agents]
        return BatchStep(self._rows(observations), reward_rows, acted, terminated_rows, truncated_rows)

    def state_batch(self) -> np.ndarray:
        return np.asarray(self.env.state(), np.float32).reshape(1, -1)

    def episode_metrics(self, episode: int = 0) -> dict[str, float]:
        metrics = getattr(self.env, "episode_metrics", None)
        return metrics() if callable(metrics) else {}


def run_batch(
    env: Any,
    policy: RolloutPolicy,
    seeds: Sequence[int],
    *,
    deterministic: bool = False,
    episode_rng_seeds: Sequence[Sequence[int] | int | None] | None = None,
    spec: EnvSpec | None = None,
    max_steps: int = 100_000,
    record: bool = True,
) -> list[tuple[Trajectory | None, dict[str, float]]]:
    """Play ``len(seeds)`` episodes side by side on an env with the batch API (``reset_batch``, ``step_batch``,
    ``acting``, ``state_batch``, ``episode_metrics(b)``: :class:`~marl_hss_sumo.env.MergeEnv` with ``copies``).
    Episode b is what ``run_episode(env, policy, seeds[b], episode_rng_seed=episode_rng_seeds[b], ...)`` plays,
    to the bit: the env keeps the episodes apart, and the actor computes every row on its own."""
    spec = spec or EnvSpec.from_env(env)
    n_pool, batch = len(spec.agents), len(seeds)
    rng_seeds = list(episode_rng_seeds) if episode_rng_seeds is not None else [None] * batch
    rngs = [np.random.default_rng(np.random.SeedSequence(s if r is None else r))
            for s, r in zip(seeds, rng_seeds, strict=True)]  # fmt: skip
    obs = env.reset_batch(seeds)
    acting = env.acting()
    n_agents_start = acting.sum(axis=1).tolist()
    totals, lengths = [0.0] * batch, [0] * batch
    # the whole batch's rows, step by step; episode b's are its first lengths[b] steps (an episode over stays over)
    columns: dict[str, list[np.ndarray]] = {key: [] for key in _COLUMNS}
    if record:
        columns["obs"].append(obs)
        columns["state"].append(env.state_batch())
    while acting.any():
        playing = [b for b in range(batch) if acting[b].any()]
        if max(lengths[b] for b in playing) >= max_steps:
            raise RuntimeError(f"episode did not end within {max_steps} steps")
        actions, logp = np.zeros((batch, n_pool), np.int64), np.zeros((batch, n_pool), np.float32)
        ids = {b: np.flatnonzero(acting[b]) for b in playing}
        # one forward for the agents of every episode, in episode order (acting's rows), each row on its own
        actions[acting], logp[acting] = policy.act_rows(
            obs[acting], [len(ids[b]) for b in playing], [rngs[b] for b in playing], deterministic
        )
        out = env.step_batch(actions)
        obs, rewards, still_there = out.observations, out.rewards.astype(np.float32), env.acting()
        # gone without a flag: treat as terminal (no bootstrap from an unknown future)
        terminated = out.terminated | (acting & ~still_there & ~out.truncated)
        for b in playing:
            totals[b] += _mean_reward(rewards[b, ids[b]])
            lengths[b] += 1
        if record:
            for key, value in (("obs", obs), ("state", env.state_batch()), ("actions", actions), ("logp", logp),
                               ("rewards", rewards), ("alive", acting), ("terminated", terminated),
                               ("truncated", out.truncated & acting)):  # fmt: skip
                columns[key].append(value)
        acting = still_there
    stacked = {key: np.stack(values) for key, values in columns.items() if values}
    results: list[tuple[Trajectory | None, dict[str, float]]] = []
    for b in range(batch):
        metrics = {"reward": totals[b], "length": float(lengths[b]), "n_agents": float(n_agents_start[b])}
        traj = _trajectory(stacked, b, lengths[b], n_pool, seeds[b]) if record else None
        results.append((traj, _with_env_metrics(env, metrics, b)))
    return results


# a Trajectory's columns; obs and state have a row more than the steps (the one after the last step)
_COLUMNS = ("obs", "state", "actions", "logp", "rewards", "alive", "terminated", "truncated")


def _trajectory(stacked: dict[str, np.ndarray], b: int, length: int, n_pool: int, seed: int) -> Trajectory:
    """Episode ``b``'s ``Trajectory``: its first ``length`` steps of the batch's stacked rows (copies of them, so
    the episode does not hold on to the batch's arrays); a batch without steps gives empty columns."""
    columns = {}
    for key in _COLUMNS:
        rows = length + 1 if key in ("obs", "state") else length
        values = stacked.get(key)
        columns[key] = values[:rows, b].copy() if values is not None else _EMPTY[key](n_pool)
    return Trajectory(**columns, env_seed=int(seed))


_EMPTY = {  # the columns of a batch without steps
    "actions": lambda n: np.zeros((0, n), np.int64), "logp": lambda n: np.zeros((0, n), np.float32),
    "rewards": lambda n: np.zeros((0, n), np.float32), "alive": lambda n: np.zeros((0, n), bool),
    "terminated": lambda n: np.zeros((0, n), bool), "truncated": lambda n: np.zeros((0, n), bool),
}  # fmt: skip


def _mean_reward(acted: np.ndarray) -> float:
    """The step's mean raw reward over the agents that acted (float32): np.mean's sum and division, without its
    overhead."""
    return float(np.float32(float(np.add.reduce(acted)) / len(acted)))


def _with_env_metrics(env: Any, metrics: dict[str, float], episode: int | None = None) -> dict[str, float]:
    """``metrics`` plus every item of ``env.episode_metrics()`` (of a batch's ``episode``) when the env has that
    method."""
    episode_metrics = getattr(env, "episode_metrics", None)
    if callable(episode_metrics):
        for key, value in (episode_metrics() if episode is None else episode_metrics(episode)).items():
            if key in ("reward", "length", "n_agents"):
                key = f"env_{key}"  # never let the env overwrite the rollout's own columns
            metrics[key] = float(value)
    return metrics
