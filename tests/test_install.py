"""A non-editable install works from any directory: the wheel carries scenarios/ and networks/ as package data."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.e2e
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
    # a fresh venv; its dependencies come from this interpreter's site-packages through a path entry (no .pth
    # of those is run, so this checkout's editable install stays out), and the wheel is installed properly
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site,) = (venv / "lib").glob("python3*/site-packages")
    deps = [p for p in sys.path if p.endswith("-packages") and Path(p).is_dir()]
    (site / "deps.pth").write_text("\n".join(deps) + "\n")
    install = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps",
         str(wheel)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["MARL_HSS_SUMO_CACHE"] = str(tmp_path / "cache")
    command = venv / "bin" / "marl-hss-sumo"  # the wheel's own entry point
    for args in (["doctor"], ["build-net"], ["stress", "--episodes", "1", "--json"]):
        proc = subprocess.run(
            [str(command), *args], cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, (args, proc.stderr)
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import marl_hss_sumo; print(marl_hss_sumo.__file__)"],
        cwd=elsewhere, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert where.stdout.startswith(str(site))  # the installed copy ran, not the checkout
