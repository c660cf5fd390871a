"""Every script runs on a tiny input (a script nobody runs is broken)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.sumo
def test_sweep_braking_eta_on_a_tiny_input():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "sweep_braking_eta.py"), "--etas", "1.0", "--episodes", "1",
         "--policies", "adversarial", "--rollouts", "10", "--steps", "20", "--workers", "1"],
        capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = [
        line
        for line in proc.stdout.splitlines()
        if line.startswith("| braking") or line.startswith("| paper")
    ]
    assert len(rows) == 2 and "0.576 s" in rows[1]  # the braking barrier at eta 1: the paper's efficiency
