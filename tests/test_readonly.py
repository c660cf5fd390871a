"""Read-only filesystems: where numba can cache a kernel nowhere, it is cached in a private temporary
folder, or compiled without a cache; `doctor` says which; no command dies.

The first tests build one small kernel in this process, with its module's ``__pycache__`` and the user's cache
folder made unwritable by a regular file standing where the folder must be (unwritable for root too, unlike a
chmod). The e2e test installs the wheel and runs `doctor` and a one-episode `stress` with the package folder, the
home folder, the cache of networks and routes and (second pass) every temporary folder mounted read-only, each in
a mount namespace of its own (`unshare -m`: root or a user namespace is needed; skipped otherwise)."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import numba
import pytest
from numba import njit
from typer.testing import CliRunner

from marl_hss_sumo import jit as jit_module
from marl_hss_sumo import paths
from marl_hss_sumo.cli import app

ROOT = Path(__file__).resolve().parents[1]
KERNEL = "from marl_hss_sumo.jit import jit\n\n\n@jit\ndef plus_one(x):\n    return x + 1\n"


@pytest.fixture
def nowhere_to_cache(tmp_path, monkeypatch):
    """A module folder whose ``__pycache__`` is a file, a user cache below a file, no NUMBA_CACHE_DIR: numba's
    own ``cache=True`` finds no locator. Returns the module's source path."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    folder = tmp_path / "module"
    folder.mkdir()
    (folder / "__pycache__").write_text("not a folder\n")
    source = folder / "kernel_module.py"
    source.write_text(KERNEL)
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker / "cache"))
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    if hasattr(numba.config, "CACHE_LOCATOR_CLASSES"):
        monkeypatch.setattr(numba.config, "CACHE_LOCATOR_CLASSES", "")
    namespace: dict = {}
    exec(compile("def probe(x):\n    return x\n", str(source), "exec"), namespace)
    with pytest.raises(
        RuntimeError, match="no locator available"
    ):  # what numba alone does on a read-only package folder
        njit(cache=True)(namespace["probe"])
    return source


def _import(source: Path):
    name = f"kernel_module_{uuid.uuid4().hex}"
    spec = importlib.util.spec_from_file_location(name, source)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, f"{name}.plus_one"


def test_a_kernel_numba_can_cache_nowhere_is_cached_in_a_private_temporary_folder(
    nowhere_to_cache, tmp_path, monkeypatch
):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    module, name = _import(nowhere_to_cache)
    assert module.plus_one(41) == 42
    folder, how = jit_module._KERNELS[name]
    private = tmp_path / "tmp" / f"marl-hss-sumo-numba-{os.getuid()}"
    assert how == "temporary" and Path(folder).parent == private
    assert list(Path(folder).glob("*plus_one*.nbi")), "the compiled kernel was not cached there"
    assert (private.stat().st_mode & 0o777) == 0o700
    assert numba.config.CACHE_DIR == ""  # put back: the rest of the process keeps its own setting


def test_a_kernel_is_compiled_without_a_cache_where_no_temporary_folder_is_writable(
    nowhere_to_cache, tmp_path, monkeypatch
):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "a-file" / "tmp"))
    module, name = _import(nowhere_to_cache)
    assert module.plus_one(1) == 2
    assert jit_module._KERNELS[name] == (None, "none")
    status = jit_module.cache_status()
    assert name in status["uncached"]


def test_a_temporary_folder_others_could_write_or_a_link_is_not_used(tmp_path, monkeypatch):
    """Its cache files would be code this process runs: a folder open to others, or a link, is refused."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    private = tmp_path / f"marl-hss-sumo-numba-{os.getuid()}"
    private.mkdir()
    private.chmod(0o777)
    assert paths.private_temp_folder("numba") is None
    private.rmdir()
    (tmp_path / "elsewhere").mkdir(mode=0o700)
    private.symlink_to(tmp_path / "elsewhere")
    assert paths.private_temp_folder("numba") is None
    private.unlink()
    assert paths.private_temp_folder("numba") == str(private)


def test_the_network_and_route_cache_falls_back_to_a_private_temporary_folder(tmp_path, monkeypatch):
    """A read-only cache folder: networks and route files go to a private temporary folder; where none can be
    written either, the folder itself (what an image built there is still read)."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    monkeypatch.setenv("MARL_HSS_SUMO_CACHE", str(blocker / "cache"))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert paths.cache_dir() == tmp_path / f"marl-hss-sumo-cache-{os.getuid()}"
    monkeypatch.setattr(tempfile, "tempdir", str(blocker / "tmp"))
    assert paths.cache_dir() == blocker / "cache"
    monkeypatch.setenv("MARL_HSS_SUMO_CACHE", str(tmp_path / "cache"))
    assert paths.cache_dir() == tmp_path / "cache" and (tmp_path / "cache").is_dir()


def test_doctor_reports_where_the_kernels_are_cached(monkeypatch):
    """Said once: one row of the table and one key of --json, not a problem (the exit code stays 0 where SUMO
    is fine)."""
    runner = CliRunner()
    status = {"how": "none", "folders": [], "kernels": 33, "uncached": ["every kernel"]}
    monkeypatch.setattr(jit_module, "cache_status", lambda: dict(status))
    from marl_hss_sumo.sumo.locate import SumoError, find_sumo

    try:
        find_sumo().binary("sumo")
    except SumoError:
        pytest.skip("no SUMO: doctor stops before its other checks")
    result = runner.invoke(app, ["doctor", "--json"], catch_exceptions=False)
    report = json.loads(result.stdout)
    assert report["numba_cache"]["how"] == "none" and "NUMBA_CACHE_DIR" in report["numba_cache"]["note"]
    table = runner.invoke(app, ["doctor"], catch_exceptions=False, env={"COLUMNS": "300"})
    assert table.stdout.count("numba cache") == 1 and "every process compiles" in table.stdout
    assert table.exit_code == result.exit_code == (1 if report["problems"] else 0)


# ------------------------------------------------------------------------------------------ the wheel, e2e


def _can_mount_read_only(tmp_path: Path) -> bool:
    probe = tmp_path / "probe"
    probe.mkdir()
    script = f"mount --bind {probe} {probe} && mount -o remount,ro,bind {probe} && ! touch {probe}/x"
    try:
        proc = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                              capture_output=True, timeout=30, check=False)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


def _read_only_run(
    args: list[str], read_only: list[Path], env: dict, cwd: Path
) -> subprocess.CompletedProcess:
    """``args`` in a mount namespace of its own in which every folder of ``read_only`` is mounted read-only."""
    mounts = " && ".join(f"mount --bind {p} {p} && mount -o remount,ro,bind {p}" for p in read_only)
    check = " && ".join(f"! touch {p}/.writable 2>/dev/null" for p in read_only)
    script = f'{mounts} && {check} && exec "$@"'
    return subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script, "sh", *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=900, check=False)  # fmt: skip


@pytest.mark.e2e
@pytest.mark.sumo
def test_the_wheel_runs_doctor_and_stress_with_the_package_and_home_read_only(tmp_path):
    if shutil.which("unshare") is None or not _can_mount_read_only(tmp_path):
        pytest.skip("read-only bind mounts need `unshare -m` (root or user namespaces)")
    wheels, source = (
        tmp_path / "wheels",
        tmp_path / "source",
    )  # a copy: setuptools leaves build/ where it builds
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".*", "build", "runs", "docs", "tests", "*.egg-info",
                                                                 "__pycache__", "examples"))  # fmt: skip
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(source)],
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("marl_hss_sumo-*.whl")
    venv = tmp_path / "venv"  # its dependencies through a path entry, as in tests/test_install.py
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site,) = (venv / "lib").glob("python3*/site-packages")
    deps = [p for p in sys.path if p.endswith("-packages") and Path(p).is_dir()]
    (site / "deps.pth").write_text("\n".join(deps) + "\n")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install",
                              "-q", "--no-deps", "--no-compile", str(wheel)],
                             capture_output=True, text=True, timeout=600)  # fmt: skip
    assert install.returncode == 0, install.stderr
    home, cache, work = tmp_path / "home", tmp_path / "cache", tmp_path / "work"
    for folder in (home, cache, work):
        folder.mkdir()
    env = {
        k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR", "XDG_CACHE_HOME")
    }
    env.update(HOME=str(home), MARL_HSS_SUMO_CACHE=str(cache), TMPDIR=str(tmp_path / "tmp"), COLUMNS="200")
    (tmp_path / "tmp").mkdir()
    command = str(venv / "bin" / "marl-hss-sumo")
    # what the Dockerfile does when it builds the image: the network, the route file and the compiled kernels
    for args in (["build-net"], ["stress", "--episodes", "1"]):
        built = subprocess.run(
            [command, *args], env=env, cwd=work, capture_output=True, text=True, timeout=600
        )
        assert built.returncode == 0, built.stderr
    read_only = [site / "marl_hss_sumo", home, cache, work]  # read-only from here on
    # 1: a writable temporary folder: the kernels (and a network, a route file) are written there; 2: none
    # (TMPDIR and every other folder Python's tempfile tries read-only too): compiled in each process, the
    # network and the route file read from the image's cache
    for extra, how in (([], "temporary"), ([tmp_path / "tmp", Path("/tmp"), Path("/var/tmp")], "none")):
        doctor = _read_only_run([command, "doctor", "--json"], read_only + extra, env, work)
        assert doctor.returncode == 0, doctor.stdout[-2000:] + doctor.stderr[-2000:]
        status = json.loads(doctor.stdout)["numba_cache"]
        assert status["how"] == how, status
        stress = _read_only_run(
            [command, "stress", "--episodes", "1", "--json"], read_only + extra, env, work
        )
        assert stress.returncode == 0 and "Traceback" not in stress.stderr, stress.stderr[-3000:]
        report = json.loads(stress.stdout, parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))
        assert report["episodes"] == 1 and report["sim_steps"] > 0
    assert list((tmp_path / "tmp").glob("marl-hss-sumo-numba-*/*/*.nbi")), "pass 1 cached nothing"
