"""MAPPO in PyTorch for any PettingZoo ParallelEnv with a shared Discrete action space; never imports SUMO.

- ``mappo``:   MAPPOConfig, the networks, masked GAE, the PPO update (torch).
- ``buffer``:  per-episode trajectories over the fixed agent pool, batching (numpy).
- ``rollout``: one episode with a numpy copy of the actor (numpy).
- ``workers``: parallel rollouts, one env per worker process (numpy).
- ``trainer``: TrainConfig, train / resume / evaluate_checkpoint, the run directory (torch, pandas, tensorboard).
- ``toy_env``: a tiny cooperative ParallelEnv for tests and smoke runs.

Nothing is imported here, so that rollout workers (which import ``workers``) never load torch.
"""

import os

# Intel MKL's conditional numerical reproducibility. Without it, torch's threaded MKL GEMMs now and then round
# differently from one run to the next: 2 of 70 runs of the same six MAPPO updates (2 torch threads) ended with other
# weights, against 0 of 30 with AUTO, at no measured cost. MKL reads this once, at its first call: it must be set
# before torch computes anything, hence here, where every module of this package passes first. A user's own value
# wins; the run manifest records what MKL uses (``trainer.blas_reproducibility``).
os.environ.setdefault("MKL_CBWR", "AUTO")
