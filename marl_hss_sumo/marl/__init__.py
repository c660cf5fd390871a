"""MAPPO in PyTorch for any PettingZoo ParallelEnv with a shared Discrete action space; never imports SUMO.

- ``mappo``:   MAPPOConfig, the networks, masked GAE, the PPO update (torch).
- ``buffer``:  per-episode trajectories over the fixed agent pool, batching (numpy).
- ``rollout``: one episode with a numpy copy of the actor (numpy).
- ``workers``: parallel rollouts, one env per worker process (numpy).
- ``trainer``: TrainConfig, train / resume / evaluate_checkpoint, the run directory (torch, pandas, tensorboard).
- ``toy_env``: a tiny cooperative ParallelEnv for tests and smoke runs.

Nothing is imported here, so that rollout workers (which import ``workers``) never load torch.
"""
