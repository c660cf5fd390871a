"""Building the on-ramp network with netconvert, cached by the XML inputs and the SUMO version."""

from __future__ import annotations

import hashlib
import re
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from marl_hss_sumo import atomic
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
_ID_ATTRIBUTE = re.compile(r'\b(id|from|to)\s*=\s*(["\'])(.*?)\2')
# attributes that name other elements of the network, which _copied does not rename: the copies would share them
_UNCOPIED_REFERENCE = re.compile(
    r'\b(tl|via|controlledInner|nodes|edges|prohibitor|prohibited|oppositeID|lane)\s*=\s*["\']'
)
_Y_ATTRIBUTE = re.compile(r'\by\s*=\s*(["\'])([-+0-9.eE]+)\1')
_SHAPE_ATTRIBUTE = re.compile(r'\bshape\s*=\s*(["\'])(.*?)\1')


def copy_id(sumo_id: str, copy: int) -> str:
    """The id of edge, node, route or lane ``sumo_id`` in copy ``copy`` of the road (copy 0 keeps the XML's ids)."""
    return f"c{copy}_{sumo_id}" if copy else sumo_id


def copy_of_id(sumo_id: str) -> tuple[int, str]:
    """(copy, id in the XML) of an edge or lane id of a several-copy network (internal lanes: ``:``-prefixed)."""
    internal = sumo_id.startswith(":")
    bare = sumo_id[1:] if internal else sumo_id
    match = re.match(r"c(\d+)_(.*)", bare)
    copy, base = (int(match[1]), match[2]) if match else (0, bare)
    return copy, (":" if internal else "") + base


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


def _cache_key(inputs: list[Path], sumo_version: str, copies: int, spacing: float = 0.0) -> str:
    key = f"{sumo_version} copies={copies}" if copies > 1 else sumo_version
    digest = hashlib.sha256((f"{key} spacing={spacing!r}" if spacing else key).encode())
    digest.update(" ".join(NETCONVERT_OPTIONS).encode())
    for path in inputs:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _shifted(xml: str, dy: float) -> str:
    """``xml`` with every node's ``y`` and every shape point moved by ``dy`` m (nothing changes for 0)."""
    if not dy:
        return xml

    def point(p: str) -> str:
        x, y, *z = p.split(",")
        return ",".join([x, f"{float(y) + dy:.4f}", *z])

    xml = _SHAPE_ATTRIBUTE.sub(lambda m: f"shape={m[1]}{' '.join(map(point, m[2].split()))}{m[1]}", xml)
    return _Y_ATTRIBUTE.sub(lambda m: f"y={m[1]}{float(m[2]) + dy}{m[1]}", xml)


def _copied(path: Path, copies: int, spacing: float = 0.0) -> str:
    """The XML of ``path`` with its elements repeated for each copy, ids, sources and targets renamed by
    :func:`copy_id`. With ``spacing`` 0 the coordinates are unchanged: the copies lie on top of each other, each
    with its own edges and junctions, so that SUMO computes every copy's geometry from the same numbers
    (docs/architecture.md §4). ``spacing`` > 0 moves copy c ``spacing``·c m to the right, for a benchmark to
    compare with (the env's geometry assumes 0)."""
    text = re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)
    match = re.search(r"<(nodes|edges|connections)>(.*)</\1>", text, re.S)
    if match is None:
        raise SumoError(f"{path}: expected one <nodes>, <edges> or <connections> element")
    tag, inner = match.groups()
    shared = _UNCOPIED_REFERENCE.search(inner)
    if shared is not None and copies > 1:
        raise SumoError(
            f'{path}: {shared[1]}="…" names other elements, which the copies of the road would share '
            "(only id, from and to are renamed per copy): extend sumo/network.py's _copied, or use copies=1"
        )
    copied = (
        _shifted(
            _ID_ATTRIBUTE.sub(lambda m, c=c: f"{m[1]}={m[2]}{copy_id(m[3], c)}{m[2]}", inner), -spacing * c
        )
        for c in range(copies)
    )
    return f"<{tag}>{''.join(copied)}</{tag}>\n"


def build_network(
    name: str = NETWORK_NAME,
    *,
    copies: int = 1,
    spacing: float = 0.0,
    force: bool = False,
    install: SumoInstall | None = None,
) -> BuiltNetwork:
    """Return the built ``.net.xml``, running netconvert only when the inputs or SUMO changed.

    ``copies`` > 1: that many copies of the road in one network (:func:`_copied`), for several episodes in one
    simulation; ``spacing``: copy c lies ``spacing``·c m to the right of copy 0 (default 0: all on the same
    coordinates, as the env needs). The result is written to a temporary file and renamed, so parallel workers
    never read half a network.
    """
    if copies < 1:
        raise ValueError(f"copies must be >= 1, got {copies}")
    spacing = float(spacing) if copies > 1 else 0.0
    install = install or find_sumo()
    inputs = network_inputs(name)
    version = install.version_string
    label = (f"{name}-x{copies}" + (f"-{spacing:g}m" if spacing else "")) if copies > 1 else name
    key = _cache_key(inputs, version, copies, spacing)
    target = cache_dir() / "networks" / f"{label}-{version}-{key}.net.xml"
    if target.is_file() and not force:
        return BuiltNetwork(target, version, from_cache=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as folder, atomic.replacing(target) as output:
        if copies > 1:
            sources = [Path(folder) / f"{label}.{path.name.split('.')[1]}.xml" for path in inputs]
            for source, path in zip(sources, inputs, strict=True):
                source.write_text(_copied(path, copies, spacing))
        else:
            sources = inputs
        nod, edg, con = sources
        cmd = [str(install.binary("netconvert")), "-n", str(nod), "-e", str(edg), "-x", str(con)]
        cmd += ["-o", str(output), *NETCONVERT_OPTIONS]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if (
            proc.returncode != 0
        ):  # raised inside the block: the half-written output is removed, the cache untouched
            raise SumoError(
                f"netconvert failed on {inputs[0].parent}/{name}.*.xml:\n{proc.stderr.strip() or proc.stdout}"
            )
    return BuiltNetwork(target, version, from_cache=False)
