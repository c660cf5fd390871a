"""What a sweep's Ray cluster lets others do: the cluster a sweep starts listens on the loopback address
only and refuses a client without its token; a sweep refuses, in one line naming Ray's setting, to start or join a
cluster without token authentication unless --allow-unauthenticated-ray.

The refusals before any connection run here; the clusters are real (e2e): each started in a process of the test's
own with its own temporary folder (RAY_TMPDIR) and home (so its token is not ~/.ray's), on ports Ray picks, and
stopped with that process, never by `ray stop`."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import pytest

from marl_hss_sumo import atomic
from marl_hss_sumo import sweep as sw

ray = pytest.importorskip("ray")

CLI = [sys.executable, "-m", "marl_hss_sumo.cli"]
AUTH_VARIABLES = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_ADDRESS", "RAY_TMPDIR")


# ------------------------------------------------------------------------------------- before any connection


def test_the_ray_extra_asks_for_a_ray_that_authenticates_by_default():
    import tomllib

    extra = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert extra["project"]["optional-dependencies"]["ray"] == ["ray>=2.61"]
    assert sw.RAY_MIN_VERSION == (2, 61)


@pytest.mark.parametrize("address", [None, "127.0.0.1:6379"])
def test_ray_auth_mode_disabled_is_refused_in_one_line_naming_the_setting(monkeypatch, address):
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    with pytest.raises(sw.SweepError) as err:
        sw.init_ray(address)
    message = str(err.value)
    assert "\n" not in message and message.startswith("RAY_AUTH_MODE=disabled: the sweep would")
    assert ("join the Ray cluster at 127.0.0.1:6379" if address else "start a Ray cluster") in message
    assert "--allow-unauthenticated-ray" in message
    assert "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ  # refused before anything was changed


def test_an_unknown_ray_auth_mode_and_an_old_ray_are_refused(monkeypatch):
    monkeypatch.setenv("RAY_AUTH_MODE", "tokn")
    with pytest.raises(sw.SweepError, match="RAY_AUTH_MODE='tokn': Ray knows token"):
        sw.init_ray(None)
    monkeypatch.delenv("RAY_AUTH_MODE")
    monkeypatch.setattr(ray, "__version__", "2.60.1")
    with pytest.raises(sw.SweepError, match=r"Ray 2\.60\.1 does not authenticate .* pip install 'ray>=2.61'"):
        sw.init_ray(None)
    assert "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ  # set for the start, put back on the refusal


def test_an_address_where_nothing_listens_is_one_line_at_once():
    """Ray itself retries such an address for minutes."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # free again once closed
    started = time.monotonic()
    with pytest.raises(sw.SweepError, match=rf"--address 127.0.0.1:{port}: nothing answers there"):
        sw.init_ray(f"127.0.0.1:{port}")
    assert time.monotonic() - started < 15


def test_the_sweep_offers_the_override_and_says_what_it_means():
    proc = subprocess.run([*CLI, "sweep", "--help"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "COLUMNS": "200"}, check=False)  # fmt: skip
    assert proc.returncode == 0 and "--allow-unauthenticated-ray" in proc.stdout
    assert "token authentication" in proc.stdout


# ------------------------------------------------------------------------------------------ real clusters, e2e

HOLDER = """
import json, os, sys
from marl_hss_sumo import sweep as sw
ray = sw.init_ray(None, allow_unauthenticated=sys.argv[1] == "allow")  # the sweep's own start of a cluster
print(json.dumps({"gcs": ray.get_runtime_context().gcs_address, "pid": os.getpid()}), flush=True)
sys.stdin.readline()  # until the test closes stdin
sw.shutdown_ray()
"""

CLIENT = """
import sys, ray
try:
    ray.init(address=sys.argv[1], log_to_driver=False, configure_logging=False)
except Exception as err:
    print("REFUSED", type(err).__name__, str(err).splitlines()[0][:300])
else:
    print("CONNECTED", ray.cluster_resources().get("CPU"))
"""


def _env(home: Path, ray_tmp: Path, **extra: str) -> dict[str, str]:
    """A process's environment: its own home (Ray's default token file), Ray's temporary folder, and Ray's
    single-machine switch, without which Ray turns 127.0.0.1 into the machine's network address, where a
    cluster bound to the loopback address is not."""
    env = {k: v for k, v in os.environ.items() if k not in AUTH_VARIABLES}
    home.mkdir(parents=True, exist_ok=True)
    return {**env, "HOME": str(home), "RAY_TMPDIR": str(ray_tmp), "COLUMNS": "250",
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", **extra}  # fmt: skip


@pytest.fixture
def ray_tmp():
    """A short folder of its own (Ray's socket paths must fit 107 characters)."""
    folder = Path(tempfile.mkdtemp(prefix="ray-sec-", dir="/tmp"))
    yield folder
    subprocess.run(["rm", "-rf", str(folder)], check=False)


class Cluster:
    """A cluster started by ``sw.init_ray`` in a process of its own (its session), stopped with that process."""

    def __init__(self, env: dict[str, str], allow: bool = False):
        env = {k: v for k, v in env.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}  # init_ray sets it
        self.proc = subprocess.Popen([sys.executable, "-c", HOLDER, "allow" if allow else "refuse"], env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True)  # fmt: skip
        line = self.proc.stdout.readline()  # blocks until the cluster is up (or the process died)
        if not line:
            raise AssertionError(f"the cluster did not start: {self.proc.stderr.read()[-3000:]}")
        info = json.loads(line)
        self.address, self.pid = info["gcs"], info["pid"]

    def stop(self) -> None:
        self.proc.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(120)
        with contextlib.suppress(ProcessLookupError):  # what is left of this process group: no other cluster
            os.killpg(self.proc.pid, signal.SIGKILL)


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = {pid}, [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _listening(pids: set[int]) -> list[str]:
    """The local addresses of the TCP sockets these processes listen on (from /proc/net/tcp and tcp6)."""
    inodes: dict[str, str] = {}
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A":  # LISTEN
                inodes[fields[9]] = fields[1]
    addresses = []
    for pid in pids:
        try:
            links = [os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")]
        except OSError:
            continue
        for link in links:
            match = re.fullmatch(r"socket:\[(\d+)\]", link)
            if match and match[1] in inodes:
                addresses.append(_address(inodes[match[1]]))
    return addresses


def _address(hex_address: str) -> str:
    """/proc/net's "0100007F:1F90" or its 32-digit IPv6 form -> "127.0.0.1:8080" / "[::ffff:127.0.0.1]:8080"."""
    host, port = hex_address.split(":")
    raw = bytes.fromhex(host)
    words = [raw[i : i + 4][::-1] for i in range(0, len(raw), 4)]  # each 32-bit word in host (little) order
    ip = ipaddress.ip_address(b"".join(words))
    mapped = getattr(ip, "ipv4_mapped", None)
    return f"{mapped or ip}:{int(port, 16)}"


def _client(address: str, env: dict[str, str]) -> str:
    proc = subprocess.run([sys.executable, "-c", CLIENT, address], env=env, capture_output=True, text=True,
                          timeout=120, check=False)  # fmt: skip
    lines = [line for line in proc.stdout.splitlines() if line.startswith(("REFUSED", "CONNECTED"))]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    return lines[-1]


@pytest.mark.xdist_group("ray")  # one Ray cluster at a time: under `--dist loadgroup` on one worker
@pytest.mark.e2e
def test_the_cluster_a_sweep_starts_listens_on_loopback_and_refuses_clients_without_its_token(
    tmp_path, ray_tmp
):
    home = tmp_path / "home"
    cluster = Cluster(_env(home, ray_tmp))
    try:
        assert cluster.address.startswith("127.0.0.1:")
        assert (home / ".ray" / "auth_token").is_file()  # Ray's token, made for this cluster in its home
        addresses = _listening(_descendants(cluster.pid))
        assert any(a.endswith(f":{cluster.address.rsplit(':', 1)[1]}") for a in addresses), (
            addresses
        )  # the GCS
        assert addresses and all(a.startswith("127.0.0.1:") for a in addresses), addresses
        stranger = tmp_path / "stranger"  # a home without the token
        assert _client(cluster.address, _env(stranger, ray_tmp)).startswith("REFUSED AuthenticationError")
        wrong = _env(stranger, ray_tmp, RAY_AUTH_TOKEN="0" * 64)
        assert _client(cluster.address, wrong).startswith("REFUSED AuthenticationError")
        unauthenticated = _env(stranger, ray_tmp, RAY_AUTH_MODE="disabled")
        assert _client(cluster.address, unauthenticated).startswith("REFUSED AuthenticationError")
        assert _client(cluster.address, _env(home, ray_tmp)).startswith("CONNECTED")  # the token's owner
        processes = _descendants(cluster.pid)
    finally:
        cluster.stop()
    deadline = time.monotonic() + 30
    while (alive := [p for p in processes if Path(f"/proc/{p}").exists()]) and time.monotonic() < deadline:
        time.sleep(1)
    assert not alive, f"the cluster's processes outlived it: {alive}"


def _finished_sweep(out: Path) -> list[str]:
    """A sweep directory whose one cell is done, and the sweep options that name it: the sweep connects, finds
    nothing to run and stops, so the test measures the connection and nothing else."""
    (cell,) = sw.expand(["light"], ["none"], [0], {}, ["train.episodes=2"], 1)
    record = {**asdict(cell), "overrides": list(cell.overrides), "key": cell.key(), "name": cell.name(),
              "settings": cell.settings(), "status": "done",
              "heldout": {"avg_speed_mean": 27.0, "crash_count": 0, "min_time_headway_min": 0.6}}  # fmt: skip
    (out / sw.RUNS / cell.name()).mkdir(parents=True)
    atomic.write_json(out / sw.RUNS / cell.name() / sw.CELL_FILE, record)
    return ["--scenarios", "light", "--shields", "none", "--seeds", "0", "--set", "train.episodes=2",
            "--heldout", "1", "--cpus-per-cell", "1", "--out", str(out)]  # fmt: skip


def _sweep(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CLI, "sweep", *args], env=env, capture_output=True, text=True, timeout=300, check=False
    )


def _one_error_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr[-3000:]
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, stderr[-3000:]
    return errors[0]


@pytest.mark.xdist_group("ray")  # one Ray cluster at a time: under `--dist loadgroup` on one worker
@pytest.mark.e2e
def test_a_sweep_refuses_an_unauthenticated_address_unless_told_to_join_it(tmp_path, ray_tmp):
    cluster = Cluster(_env(tmp_path / "head", ray_tmp, RAY_AUTH_MODE="disabled"), allow=True)
    try:
        out = tmp_path / "sweep"
        args = [*_finished_sweep(out), "--address", cluster.address]
        client = tmp_path / "client"
        # this machine in Ray's default mode: the cluster refuses its token
        proc = _sweep(args, _env(client, ray_tmp))
        assert proc.returncode == 2
        line = _one_error_line(proc.stderr)
        assert f"--address {cluster.address}: the Ray cluster refused this machine's token" in line
        assert "RAY_AUTH_MODE=disabled" in line and "--allow-unauthenticated-ray" in line
        # set to join it without authentication, but without the flag: refused before connecting
        proc = _sweep(args, _env(client, ray_tmp, RAY_AUTH_MODE="disabled"))
        assert proc.returncode == 2
        line = _one_error_line(proc.stderr)
        assert f"RAY_AUTH_MODE=disabled: the sweep would join the Ray cluster at {cluster.address}" in line
        assert not (out / sw.SWEEP_FILE).exists()  # neither attempt got as far as the sweep's record
        # both: it joins (one cell, finished already) and records the cluster's resources
        proc = _sweep([*args, "--allow-unauthenticated-ray"], _env(client, ray_tmp, RAY_AUTH_MODE="disabled"))
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        assert "all 1 cells done" in proc.stdout
        meta = json.loads((out / sw.SWEEP_FILE).read_text())
        assert meta["executor"] == "ray" and meta["resources"]["CPU"] >= 1
    finally:
        cluster.stop()
