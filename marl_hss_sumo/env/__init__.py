"""The co-simulation as a PettingZoo ParallelEnv (floor 2)."""

from marl_hss_sumo.env.merge_env import ACTION_NAMES, MergeEnv, make_env

__all__ = ["ACTION_NAMES", "MergeEnv", "make_env"]
