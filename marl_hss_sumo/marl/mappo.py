"""MAPPO (Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games"), one file.

Read top to bottom:
1. ``MAPPOConfig``: every hyper-parameter, with its default and why.
2. Networks: ONE actor shared by all agents (o_i -> Categorical logits), ONE centralised critic on the
   agent-specific global state concat(env.state(), o_i) -> V_i. Values are per agent because rewards are.
3. ``compute_gae``: GAE(γ, λ) with masks. An agent contributes only at steps where it acted; a termination
   (crash, leaving) ends its future (next value 0); a truncation (time limit) bootstraps with V(s_T, o_T).
4. ``MAPPO.update``: values of the batch with the behaviour-time critic, GAE, then ``epochs`` passes of shuffled
   minibatches of the clipped surrogate + entropy bonus (actor) and the (optionally clipped) value loss
   (critic). Every mean is over the (agent, step) samples where the agent acted: absent, crashed or gone agents
   contribute nothing.
5. The rollout policy: ``rollout_policy`` and ``policy_from_state`` give the actor compiled without torch
   (:class:`~.mappo_actor.NumpyActor`), which the rollout workers play.

It is the learner ``mappo`` of the registry (:mod:`.learner`).

Not here, on purpose (see the README for what differs from the paper's code and from Yu et al.'s defaults):
no recurrent policy, no value normalisation (PopArt/ValueNorm) — rewards are divided by ``reward_scale``
instead — and no agent-id features (the observation already encodes the ego).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from .buffer import EpisodeBatch, Trajectory
from .mappo_actor import NumpyActor
from .rollout import EnvSpec


@dataclass(frozen=True)
class MAPPOConfig:
    """MAPPO hyper-parameters. Paper values where the paper gives them; otherwise Yu et al.'s or CleanRL's."""

    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP hidden sizes (paper: 2 × 128)
    critic_hidden: tuple[int, ...] = (128, 128)  # critic MLP hidden sizes (paper: 2 × 128)
    lr_actor: float = 5e-4  # Adam learning rate of the actor (paper: 5e-4)
    lr_critic: float = 5e-4  # Adam learning rate of the critic (paper: 5e-4)
    adam_eps: float = 1e-5  # Adam epsilon (Yu et al. 1e-5, steadier than torch's 1e-8 for PPO)
    gamma: float = 0.99  # discount factor (paper: 0.99)
    gae_lambda: float = 0.95  # GAE λ (Yu et al.: 0.95)
    reward_scale: float = (
        20.0  # rewards are divided by this before GAE (paper: 20; a crash, −200, becomes −10)
    )
    clip_coef: float = 0.2  # PPO ratio clipping ε (Yu et al.: 0.2)
    ent_coef: float = 0.01  # entropy bonus weight (Yu et al. and the paper's config: 0.01)
    vf_coef: float = 1.0  # value-loss weight (Yu et al.: 1); the critic has its own Adam, so this only rescales its gradient before clipping
    clip_value_loss: bool = False  # PPO value clipping; off because, without value normalisation, ±value_clip on raw returns slows the critic
    value_clip: float = 0.2  # clipping range of the value change when clip_value_loss is on
    max_grad_norm: float = 10.0  # global gradient-norm clip, per network (Yu et al.: 10)
    epochs: int = 5  # passes over each batch (Yu et al.: 5–15; 5 keeps the update cheap next to the rollouts)
    minibatches: int = 2  # minibatches per pass (Yu et al. use 1; 2 gives two gradient steps per pass)
    normalize_advantages: bool = True  # advantages to zero mean, unit std over the batch's acting samples

    def __post_init__(self) -> None:
        # JSON round-trips turn tuples into lists: accept them, keep the dataclass hashable.
        object.__setattr__(self, "actor_hidden", tuple(int(h) for h in self.actor_hidden))
        object.__setattr__(self, "critic_hidden", tuple(int(h) for h in self.critic_hidden))
        checks = {
            "lr_actor": self.lr_actor > 0,
            "lr_critic": self.lr_critic > 0,
            "gamma": 0.0 <= self.gamma <= 1.0,
            "gae_lambda": 0.0 <= self.gae_lambda <= 1.0,
            "reward_scale": self.reward_scale > 0,
            "clip_coef": self.clip_coef > 0,
            "ent_coef": self.ent_coef >= 0,
            "vf_coef": self.vf_coef > 0,
            "value_clip": self.value_clip > 0,
            "max_grad_norm": self.max_grad_norm > 0,
            "epochs": self.epochs >= 1,
            "minibatches": self.minibatches >= 1,
            "actor_hidden": all(h > 0 for h in self.actor_hidden),
            "critic_hidden": all(h > 0 for h in self.critic_hidden),
        }
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"MAPPOConfig.{key} is out of range: {getattr(self, key)!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MAPPOConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown MAPPOConfig key(s): {', '.join(sorted(unknown))}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------- networks


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, out_gain: float) -> nn.Sequential:
    """Linear-ReLU-…-Linear with orthogonal init (gain √2 inside, ``out_gain`` on the output), as in Yu et al."""
    layers: list[nn.Module] = []
    dims = [in_dim, *hidden]
    for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
        layers += [nn.Linear(d_in, d_out), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(dims[-1], out_dim))
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    for k, lin in enumerate(linears):
        nn.init.orthogonal_(lin.weight, gain=out_gain if k == len(linears) - 1 else float(np.sqrt(2.0)))
        nn.init.zeros_(lin.bias)
    return nn.Sequential(*layers)


# -------------------------------------------------------------------------------------------------------- GAE


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    alive: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Masked GAE over ``[E, T, A]`` arrays; ``values`` is ``[E, T + 1, A]``: V of every row, incl. the final one.

    δ_t = r_t + γ·V_{t+1}·(1 − terminated_t) − V_t; A_t = δ_t + γλ·(1 − done_t)·A_{t+1}, done = terminated or
    truncated. For a truncated agent V_{t+1} is the value of its final observation (the bootstrap). Rows where the
    agent did not act get advantage 0 and are never used. Returns (advantages, returns = advantages + V_t).
    """
    next_values = np.where(terminated, 0.0, values[:, 1:])  # where, not a product: padding may hold anything
    deltas = rewards + gamma * next_values - values[:, :-1]
    chain = alive & ~terminated & ~truncated  # the agent's next step belongs to the same life
    advantages = np.zeros_like(deltas)
    running = np.zeros_like(deltas[:, 0])
    for t in reversed(range(deltas.shape[1])):
        running = deltas[:, t] + gamma * lam * np.where(chain[:, t], running, 0.0)
        advantages[:, t] = running
    advantages = np.where(alive, advantages, 0.0).astype(np.float32)
    returns = np.where(alive, advantages + values[:, :-1], 0.0).astype(np.float32)
    return advantages, returns


# ------------------------------------------------------------------------------------------------------ MAPPO


class MAPPO:
    """Shared actor + centralised critic, their Adam optimisers, and the PPO update."""

    config_class = MAPPOConfig

    def __init__(self, spec: EnvSpec, config: MAPPOConfig, seed: int = 0):
        self.spec = spec
        self.config = config
        torch.manual_seed(seed)  # initial weights depend only on the run seed
        self.actor = mlp(spec.obs_dim, config.actor_hidden, spec.n_actions, out_gain=0.01)
        self.critic = mlp(spec.state_dim + spec.obs_dim, config.critic_hidden, 1, out_gain=1.0)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.lr_actor, eps=config.adam_eps)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic, eps=config.adam_eps)
        self.generator = torch.Generator().manual_seed(seed)  # minibatch shuffling; saved in checkpoints

    def actor_params(self) -> list[np.ndarray]:
        """The actor's weights as numpy arrays [W0, b0, W1, b1, ...] for ``rollout.NumpyActor``."""
        return [p.detach().numpy().copy() for p in self.actor.parameters()]

    def rollout_policy(self) -> NumpyActor:
        """The current actor, compiled without torch, for the rollouts."""
        return NumpyActor(self.actor_params())

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their log-probabilities for a batch of observations ``[n, obs_dim]``, as a rollout plays."""
        return self.rollout_policy().act(obs, rng, deterministic)

    @classmethod
    def policy_from_state(cls, spec: EnvSpec, config: MAPPOConfig, state: dict[str, Any]) -> NumpyActor:
        """The rollout actor of a checkpoint's ``state_dict()``; RuntimeError when its weights do not fit."""
        # the network's initial weights, replaced at once, draw from a copy of torch's generator
        with torch.random.fork_rng(devices=[]):
            actor = mlp(spec.obs_dim, config.actor_hidden, spec.n_actions, out_gain=0.01)
        actor.load_state_dict(state["actor"])
        return NumpyActor([p.detach().numpy().copy() for p in actor.parameters()])

    # --- 1. from trajectories to a flat batch of acting samples ---------------------------------------------
    def prepare(self, trajectories: list[Trajectory]) -> dict[str, torch.Tensor]:
        """Values (behaviour-time critic), GAE and returns; then keep only the samples where an agent acted."""
        cfg = self.config
        batch = EpisodeBatch.stack(trajectories)
        critic_in = batch.critic_inputs()  # [E, T+1, A, state+obs]
        with torch.inference_mode():
            values = self.critic(torch.from_numpy(critic_in.reshape(-1, critic_in.shape[-1]))).numpy()
        values = values.reshape(critic_in.shape[:3])
        advantages, returns = compute_gae(
            batch.rewards / cfg.reward_scale,
            values,
            batch.alive,
            batch.terminated,
            batch.truncated,
            cfg.gamma,
            cfg.gae_lambda,
        )
        m = batch.alive
        return {  # the actor's input, obs_i, is the tail of the critic's: see ``actor_inputs``
            "critic_in": torch.from_numpy(np.ascontiguousarray(critic_in[:, :-1][m])),
            "actions": torch.from_numpy(batch.actions[m]),
            "logp": torch.from_numpy(batch.logp[m]),
            "values": torch.from_numpy(values[:, :-1][m].astype(np.float32)),
            "advantages": torch.from_numpy(advantages[m]),
            "returns": torch.from_numpy(returns[m]),
        }

    def actor_inputs(self, critic_in: torch.Tensor) -> torch.Tensor:
        """obs_i, as the last ``obs_dim`` columns of concat(state, obs_i): a view, so a minibatch gathers once."""
        return critic_in[:, self.spec.state_dim :]

    # --- 2. the losses of one minibatch ------------------------------------------------------------------------
    def losses(self, mb: dict[str, torch.Tensor], advantages: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.config
        logits = self.actor(self.actor_inputs(mb["critic_in"]))
        logp_all = torch.log_softmax(logits, dim=-1)
        logp = logp_all.gather(1, mb["actions"][:, None]).squeeze(1)
        entropy = -(logp_all.exp() * logp_all).sum(dim=-1)
        log_ratio = logp - mb["logp"]
        ratio = log_ratio.exp()
        surrogate = torch.min(
            ratio * advantages, ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef) * advantages
        )
        policy_loss = -surrogate.mean()
        entropy_mean = entropy.mean()

        v = self.critic(mb["critic_in"]).squeeze(1)
        v_loss = (v - mb["returns"]) ** 2
        if cfg.clip_value_loss:
            v_clipped = mb["values"] + (v - mb["values"]).clamp(-cfg.value_clip, cfg.value_clip)
            v_loss = torch.max(v_loss, (v_clipped - mb["returns"]) ** 2)
        value_loss = 0.5 * v_loss.mean()
        with torch.no_grad():
            approx_kl = ((ratio - 1) - log_ratio).mean()  # the low-variance estimator (Schulman 2020)
            clip_frac = ((ratio - 1).abs() > cfg.clip_coef).float().mean()
        return {
            "actor_loss": policy_loss - cfg.ent_coef * entropy_mean,
            "critic_loss": cfg.vf_coef * value_loss,
            "policy_loss": policy_loss,
            "value_loss": value_loss,
            "entropy": entropy_mean,
            "approx_kl": approx_kl,
            "clip_frac": clip_frac,
        }

    # --- 3. the update -------------------------------------------------------------------------------------------
    def update(self, trajectories: list[Trajectory]) -> dict[str, float]:
        """One PPO update on a batch of episodes (all played with the current actor). Returns mean statistics."""
        cfg = self.config
        data = self.prepare(trajectories)
        n = data["critic_in"].shape[0]
        if n == 0:
            return {"samples": 0.0}
        adv = data["advantages"]
        if cfg.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std(unbiased=False) + 1e-8)
        sums: dict[str, float] = {}
        steps = 0
        for _ in range(cfg.epochs):
            perm = torch.randperm(n, generator=self.generator)
            for idx in perm.chunk(cfg.minibatches):
                # index_select: the rows of ``v[idx]``, without advanced indexing's overhead
                mb = {k: v.index_select(0, idx) for k, v in data.items()}
                out = self.losses(mb, adv.index_select(0, idx))
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)
                # One backward pass for both: the networks share no parameters, so the gradients are the same
                # as two separate passes, at less autograd overhead.
                (out["actor_loss"] + out["critic_loss"]).backward()
                actor_norm = nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                critic_norm = nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.actor_opt.step()
                self.critic_opt.step()
                for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac"):
                    sums[k] = sums.get(k, 0.0) + float(out[k].detach())
                sums["actor_grad_norm"] = sums.get("actor_grad_norm", 0.0) + float(actor_norm)
                sums["critic_grad_norm"] = sums.get("critic_grad_norm", 0.0) + float(critic_norm)
                steps += 1
        stats = {k: v / steps for k, v in sums.items()}
        returns, values = data["returns"], data["values"]
        var = float(returns.var(unbiased=False))
        stats["explained_variance"] = (
            float("nan") if var == 0 else 1.0 - float((returns - values).var(unbiased=False)) / var
        )
        stats["samples"] = float(n)
        return stats

    # --- checkpoints -------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.generator.set_state(state["generator"])
