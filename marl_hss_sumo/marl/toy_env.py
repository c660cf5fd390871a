"""A tiny cooperative PettingZoo ``ParallelEnv`` to exercise MAPPO without SUMO (tests, smoke runs, demos).

"Cue matching": each step every agent sees the same cue c in {0, 1, 2} and picks one of 4 actions. The team reward,
given to every agent, is the fraction of acting agents whose action equals the cue. Action 3 is a "crash": that
agent gets an extra −1 and is terminated. Each episode has 2 or 3 of the 3 agents; each agent leaves (terminated)
at its own exit step, the rest are truncated at the time limit. So the env has what the SUMO env has: a variable
number of agents, agents that leave early, crashes (terminations) and a time limit (truncation). A random policy
scores about 0 per episode, the optimal one about ``horizon``·(fraction of time agents are present).

``state()`` is the global state: cue one-hot, which agents are present, time fraction.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class CueMatchEnv(ParallelEnv):
    metadata = {"name": "cue_match_v0", "render_modes": []}

    def __init__(self, n_pool: int = 3, horizon: int = 10, n_cues: int = 3):
        self.n_pool = n_pool
        self.horizon = horizon
        self.n_cues = n_cues
        self.possible_agents = [f"agent_{i}" for i in range(n_pool)]
        self.agents: list[str] = []
        obs_dim = n_cues + 2  # cue one-hot, time fraction, own remaining-life fraction
        self._obs_space = spaces.Box(0.0, 1.0, (obs_dim,), np.float32)
        self._act_space = spaces.Discrete(n_cues + 1)
        self.state_space = spaces.Box(0.0, 1.0, (n_cues + n_pool + 1,), np.float32)
        self._rng = np.random.default_rng(0)
        self._t = 0
        self._cue = 0
        self._exit: dict[str, int] = {}
        self._crashes = 0
        self._matches = 0
        self._acts = 0

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def _obs(self, agent: str) -> np.ndarray:
        o = np.zeros(self._obs_space.shape, np.float32)
        o[self._cue] = 1.0
        o[self.n_cues] = self._t / self.horizon
        o[self.n_cues + 1] = max(0, self._exit[agent] - self._t) / self.horizon
        return o

    def state(self) -> np.ndarray:
        s = np.zeros(self.state_space.shape, np.float32)
        s[self._cue] = 1.0
        for a in self.agents:
            s[self.n_cues + self.possible_agents.index(a)] = 1.0
        s[-1] = self._t / self.horizon
        return s

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        n = int(self._rng.integers(2, self.n_pool + 1))
        chosen = sorted(self._rng.choice(self.n_pool, size=n, replace=False).tolist())
        self.agents = [self.possible_agents[i] for i in chosen]
        # exit step in [horizon/2, horizon + 1]: above horizon means "stays until the time limit"
        self._exit = {a: int(self._rng.integers(self.horizon // 2, self.horizon + 2)) for a in self.agents}
        self._t = 0
        self._cue = int(self._rng.integers(self.n_cues))
        self._crashes = self._matches = self._acts = 0
        return {a: self._obs(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        acting = list(self.agents)
        match = np.mean([actions[a] == self._cue for a in acting])
        crashed = {a: actions[a] == self.n_cues for a in acting}
        self._matches += sum(actions[a] == self._cue for a in acting)
        self._acts += len(acting)
        self._crashes += sum(crashed.values())
        rewards = {a: float(match) - (1.0 if crashed[a] else 0.0) for a in acting}
        self._t += 1
        self._cue = int(self._rng.integers(self.n_cues))
        terminations = {a: bool(crashed[a] or self._t >= self._exit[a]) for a in acting}
        truncations = {a: (not terminations[a]) and self._t >= self.horizon for a in acting}
        obs = {a: self._obs(a) for a in acting}
        infos = {a: {} for a in acting}
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def episode_metrics(self) -> dict[str, float]:
        return {
            "crashed": float(self._crashes > 0),
            "crashes": float(self._crashes),
            "match_rate": self._matches / max(1, self._acts),
        }

    def close(self) -> None:
        pass


def make_cue_match_env() -> CueMatchEnv:
    """Picklable env factory (a top-level function) for rollout workers."""
    return CueMatchEnv()
