"""Episode trajectories for a fixed agent pool, and their batching for one MAPPO update.

Pure numpy (no torch), so that rollout workers never import torch.

Layout of one episode of ``T`` policy steps over the pool ``env.possible_agents`` (``A`` agents):

- ``obs[t, i]``    observation of agent ``i`` *before* step ``t`` (row ``t + 1`` is what step ``t`` returned, so the
  row after an agent's last step holds its final observation: the truncation bootstrap needs it);
- ``state[t]``     ``env.state()`` at the same instants (``T + 1`` rows);
- ``actions``, ``logp``, ``rewards``, ``alive``, ``terminated``, ``truncated``: ``[T, A]``, what step ``t`` did;
  ``alive[t, i]`` is true when agent ``i`` acted at step ``t``. Everything else in a row where ``alive`` is false
  is padding and never reaches a loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Trajectory:
    """One episode, arrays indexed ``[time, agent]`` over the fixed agent pool."""

    obs: np.ndarray  # float32 [T + 1, A, obs_dim]
    state: np.ndarray  # float32 [T + 1, state_dim]
    actions: np.ndarray  # int64 [T, A]
    logp: np.ndarray  # float32 [T, A], log pi(a|o) of the behaviour policy
    rewards: np.ndarray  # float32 [T, A], raw (unscaled) env rewards
    alive: np.ndarray  # bool [T, A], agent acted at this step
    terminated: np.ndarray  # bool [T, A], the step ended the agent for good (crash): next value 0
    truncated: (
        np.ndarray
    )  # bool [T, A], the step cut the agent off (time limit): bootstrap V(s_{t+1}, o_{t+1})
    env_seed: int = 0

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class EpisodeBatch:
    """Several trajectories padded to the longest one: ``[E, T_max (+1), A, ...]``, padding is ``alive = False``."""

    obs: np.ndarray  # float32 [E, T + 1, A, obs_dim]
    state: np.ndarray  # float32 [E, T + 1, state_dim]
    actions: np.ndarray  # int64 [E, T, A]
    logp: np.ndarray  # float32 [E, T, A]
    rewards: np.ndarray  # float32 [E, T, A]
    alive: np.ndarray  # bool [E, T, A]
    terminated: np.ndarray  # bool [E, T, A]
    truncated: np.ndarray  # bool [E, T, A]

    @classmethod
    def stack(cls, trajectories: list[Trajectory]) -> EpisodeBatch:
        if not trajectories:
            raise ValueError("cannot batch zero trajectories")
        n_ep = len(trajectories)
        t_max = max(tr.length for tr in trajectories)
        n_agents, obs_dim = trajectories[0].obs.shape[1:]
        state_dim = trajectories[0].state.shape[1]
        obs = np.zeros((n_ep, t_max + 1, n_agents, obs_dim), np.float32)
        state = np.zeros((n_ep, t_max + 1, state_dim), np.float32)
        actions = np.zeros((n_ep, t_max, n_agents), np.int64)
        logp = np.zeros((n_ep, t_max, n_agents), np.float32)
        rewards = np.zeros((n_ep, t_max, n_agents), np.float32)
        alive = np.zeros((n_ep, t_max, n_agents), bool)
        terminated = np.zeros((n_ep, t_max, n_agents), bool)
        truncated = np.zeros((n_ep, t_max, n_agents), bool)
        for e, tr in enumerate(trajectories):
            t = tr.length
            obs[e, : t + 1] = tr.obs
            state[e, : t + 1] = tr.state
            actions[e, :t] = tr.actions
            logp[e, :t] = tr.logp
            rewards[e, :t] = tr.rewards
            alive[e, :t] = tr.alive
            terminated[e, :t] = tr.terminated
            truncated[e, :t] = tr.truncated
        return cls(obs, state, actions, logp, rewards, alive, terminated, truncated)

    def critic_inputs(self) -> np.ndarray:
        """Agent-specific global state ``concat(state, obs_i)`` for every row: ``[E, T + 1, A, state_dim + obs_dim]``."""
        n_agents = self.obs.shape[2]
        state = np.broadcast_to(
            self.state[:, :, None, :], (*self.state.shape[:2], n_agents, self.state.shape[2])
        )
        return np.concatenate([state, self.obs], axis=-1)
