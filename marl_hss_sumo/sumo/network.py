"""Building the on-ramp network with netconvert, cached by the XML inputs and the SUMO version."""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from marl_hss_sumo.paths import cache_dir, data_dir
from marl_hss_sumo.sumo.locate import SumoError, SumoInstall, find_sumo

NETWORK_NAME = "onramp"
NETCONVERT_OPTIONS = (
    # keep the coordinates of the XML: x is the main road's longitudinal coordinate
    "--offset.disable-normalization",
    "--no-turnarounds",
    "--no-warnings",
)

# Edge and lane names of networks/onramp.*.xml: one place for every module that needs them.
MAIN_IN, MERGE, MAIN_OUT, RAMP_IN, RAMP_MERGE = "main_in", "merge", "main_out", "ramp_in", "ramp_merge"
ACCEL_LANE = "merge_0"  # rightmost lane of the merge edge; ends at x = MERGE_END_X
MAIN_LANE_Y, ACCEL_LANE_Y = -2.0, -6.0  # lane centres (4 m lanes to the right of y = 0)
MERGE_START_X, MERGE_END_X, ROAD_END_X = 320.0, 420.0, 1420.0
RAMP_STRAIGHT_END_X = 220.0
LANE_WIDTH = 4.0


@dataclass(frozen=True)
class BuiltNetwork:
    net_file: Path
    sumo_version: str
    from_cache: bool


def network_inputs(name: str = NETWORK_NAME) -> list[Path]:
    folder = data_dir("networks")
    files = [folder / f"{name}.{kind}.xml" for kind in ("nod", "edg", "con")]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"network input files missing: {', '.join(missing)}")
    return files


def _cache_key(inputs: list[Path], sumo_version: str) -> str:
    digest = hashlib.sha256(sumo_version.encode())
    digest.update(" ".join(NETCONVERT_OPTIONS).encode())
    for path in inputs:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def build_network(
    name: str = NETWORK_NAME, *, force: bool = False, install: SumoInstall | None = None
) -> BuiltNetwork:
    """Return the built ``.net.xml``, running netconvert only when the inputs or SUMO changed.

    The result is written to a temporary file and renamed, so parallel workers never read half a network.
    """
    install = install or find_sumo()
    inputs = network_inputs(name)
    version = install.version_string
    target = cache_dir() / "networks" / f"{name}-{version}-{_cache_key(inputs, version)}.net.xml"
    if target.is_file() and not force:
        return BuiltNetwork(target, version, from_cache=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    nod, edg, con = inputs
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, suffix=".net.xml.tmp")
    os.close(fd)
    cmd = [str(install.binary("netconvert")), "-n", str(nod), "-e", str(edg), "-x", str(con)]
    cmd += ["-o", tmp_name, *NETCONVERT_OPTIONS]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        Path(tmp_name).unlink(missing_ok=True)
        raise SumoError(
            f"netconvert failed on {nod.parent}/{name}.*.xml:\n{proc.stderr.strip() or proc.stdout}"
        )
    os.replace(tmp_name, target)
    return BuiltNetwork(target, version, from_cache=False)
