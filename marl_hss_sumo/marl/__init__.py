"""Learners (MAPPO in PyTorch) for any PettingZoo ParallelEnv with a shared Discrete action space; no SUMO.

- ``learner``: the Learner protocol and the registry, name -> learner class (no torch).
- ``mappo``:   the learner ``mappo``: MAPPOConfig, the networks, masked GAE, the PPO update (torch).
- ``mappo_actor``: MAPPO's rollout policy, the actor compiled without torch (numpy).
- ``buffer``:  per-episode trajectories over the fixed agent pool, batching (numpy).
- ``rollout``: one episode with a learner's rollout policy (numpy).
- ``workers``: parallel rollouts, one env per worker process (numpy).
- ``schedule``: TrainConfig and the seed schedule (no torch).
- ``run_dir``: the run directory: its lock, config.json, manifest.json, the metrics logs (no torch).
- ``checkpoints``: what a checkpoint holds, its provenance, a checkpoint's actor ``load_actor`` (torch).
- ``evaluation``: evaluations on fixed seeds, ``summarize``, ``evaluate_checkpoint`` (pandas).
- ``trainer``: the training loop, ``train`` / ``resume`` (torch, pandas, tensorboard).
- ``toy_env``: a tiny cooperative ParallelEnv for tests and smoke runs.

Nothing is imported here, so that rollout workers (which import ``workers``) never load torch.
"""
