"""`python -m marl_hss_sumo.cli`, as the `marl-hss-sumo` console script."""

from marl_hss_sumo.cli import run

if __name__ == "__main__":
    run()
