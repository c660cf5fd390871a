"""A non-editable install works from any directory: the wheel carries scenarios/ and networks/ as package data."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.sumo
def test_the_wheel_runs_doctor_build_net_and_stress_outside_the_checkout(tmp_path):
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(ROOT)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("marl_hss_sumo-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {"marl_hss_sumo/scenarios/moderate.toml", "marl_hss_sumo/networks/onramp.edg.xml"} <= set(names)
    assert "marl_hss_sumo/py.typed" in names
    target = tmp_path / "site"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(target), "MARL_HSS_SUMO_CACHE": str(tmp_path / "cache")}
    for args in (["doctor"], ["build-net"], ["stress", "--episodes", "1", "--json"]):
        proc = subprocess.run(
            [sys.executable, "-m", "marl_hss_sumo.cli", *args], cwd=elsewhere, env=env,
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert proc.returncode == 0, (args, proc.stderr)
    where = subprocess.run(
        [sys.executable, "-c", "import marl_hss_sumo; print(marl_hss_sumo.__file__)"], cwd=elsewhere, env=env,
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert where.stdout.startswith(str(target))  # the installed copy ran, not the checkout
