"""The rows of a policy step's per-car counters, defined once for the env and its compiled kernel."""

STEP_STATS = ("intervened", "infeasible", "aborted", "refused", "committed_despite_check")
INTERVENED, INFEASIBLE, ABORTED, REFUSED, COMMITTED_DESPITE_CHECK = range(len(STEP_STATS))
"""``committed_despite_check``: SUMO steps in which a lane change went on although its lateral check failed, because
the car's centre had crossed the lane border (the paper's rule: past the border there is no going back)."""
