"""What the benchmarks of ``scripts/bench.py`` and the checks of ``scripts/dev/`` share: seeded random-policy
episodes on the real env, a recorder of the SUMO commands an episode sends and their bare replay, the SUMO command
of a several-copy road, and the memory and time split of a training run. One benchmark per module besides."""
