"""What a training run costs: the split its own TensorBoard scalars give, and the memory of a process tree."""

from __future__ import annotations

import os
from pathlib import Path

PERF_TAGS = ("perf/rollout_s", "perf/update_s", "perf/eval_s")


def perf_split(run_dir: Path) -> dict[str, float]:
    """Seconds of rollouts, updates and evaluations of a run, summed from its ``perf/*`` scalars."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    return {tag: sum(e.value for e in events.Scalars(tag)) for tag in PERF_TAGS}


def tree_rss_mb(pid: int | None = None) -> float:
    """Resident memory of a process and all its descendants, from /proc (MB)."""
    pid = pid or os.getpid()
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                total += next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except (FileNotFoundError, ProcessLookupError, StopIteration):
            continue
    return total / 1024
