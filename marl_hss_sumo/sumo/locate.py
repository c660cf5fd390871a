"""Finding SUMO: its home, binaries, version and Python bindings.

Search order (first hit wins): ``$SUMO_HOME``, the PyPI wheel (``eclipse-sumo``), Debian's ``/usr/share/sumo``,
``sumo`` on ``PATH``. Errors are :class:`SumoNotFound` with a one-line fix, never a raw ImportError.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

DEBIAN_SUMO_HOME = Path("/usr/share/sumo")
# sumo-gui replays FCD natively (--device.fcd-replay.files) from this version on.
NATIVE_FCD_REPLAY_VERSION = (1, 20)

INSTALL_HINT = (
    "install SUMO with `pip install eclipse-sumo libsumo sumolib traci` or `apt-get install sumo sumo-tools`"
)


class SumoError(RuntimeError):
    """Something about SUMO went wrong; the message says what and how to fix it."""


class SumoNotFound(SumoError):
    """SUMO, one of its binaries, or its Python bindings are missing. The message says how to fix it."""


@dataclass(frozen=True)
class SumoInstall:
    home: Path | None
    source: str  # "SUMO_HOME", "pypi-wheel", "debian", "PATH"
    binaries: dict[str, Path | None] = field(default_factory=dict)

    def binary(self, name: str) -> Path:
        path = self.binaries.get(name)
        if path is None:
            raise SumoNotFound(
                f"the SUMO binary `{name}` was not found (SUMO from {self.source}); {INSTALL_HINT}"
            )
        return path

    @functools.cached_property
    def version_string(self) -> str:
        """E.g. '1.28.0' (from `sumo --version`)."""
        out = subprocess.run(
            [str(self.binary("sumo")), "--version"], capture_output=True, text=True, check=False
        ).stdout
        match = re.search(r"Version\s+v?(\d+[\w.+~-]*)", out) or re.search(r"sumo\s+v?(\d+\.\d+\.\d+)", out)
        if not match:
            raise SumoNotFound(f"could not read the SUMO version from `{self.binary('sumo')} --version`")
        return match.group(1)

    @property
    def version(self) -> tuple[int, int, int]:
        numbers = re.findall(r"\d+", self.version_string)[:3]
        return tuple(int(n) for n in numbers + ["0"] * (3 - len(numbers)))  # type: ignore[return-value]

    @property
    def native_fcd_replay(self) -> bool:
        return self.version[:2] >= NATIVE_FCD_REPLAY_VERSION


def _binaries(bin_dir: Path | None) -> dict[str, Path | None]:
    found: dict[str, Path | None] = {}
    for name in ("sumo", "netconvert", "sumo-gui"):
        candidate = bin_dir / name if bin_dir else None
        if candidate is not None and candidate.is_file() and os.access(candidate, os.X_OK):
            found[name] = candidate
        else:
            on_path = shutil.which(name)
            found[name] = Path(on_path) if on_path else None
    return found


def _wheel_home() -> Path | None:
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        return None
    home = getattr(sumo, "SUMO_HOME", None)
    return Path(home) if home else None


def _is_sumo_data_wheel(home: Path) -> bool:
    """The ``sumo-data`` wheel's folder (``data/`` only, no ``bin/`` or ``tools/``): ``import libsumo`` puts it
    into SUMO_HOME when SUMO_HOME is unset, so a process that imported libsumo first would otherwise reject it."""
    return home.name == "sumo_data" and (home / "data").is_dir() and not (home / "bin").is_dir()


@functools.cache
def find_sumo() -> SumoInstall:
    """Locate SUMO; raises :class:`SumoNotFound` with the fix when none is installed."""
    env_home = os.environ.get("SUMO_HOME")
    if env_home and _is_sumo_data_wheel(Path(env_home)):
        env_home = None  # set by `import libsumo` when SUMO_HOME was unset: not the user's choice, look on
    if env_home:
        home = Path(env_home)
        if not (home / "bin").is_dir() and not (home / "tools").is_dir():
            raise SumoNotFound(
                f"SUMO_HOME={env_home} does not look like a SUMO installation (no bin/ or tools/); "
                "unset it or point it at SUMO's root folder"
            )
        return SumoInstall(home, "SUMO_HOME", _binaries(home / "bin"))
    wheel = _wheel_home()
    if wheel is not None:
        return SumoInstall(wheel, "pypi-wheel", _binaries(wheel / "bin"))
    if (DEBIAN_SUMO_HOME / "tools").is_dir():
        return SumoInstall(DEBIAN_SUMO_HOME, "debian", _binaries(Path("/usr/bin")))
    on_path = shutil.which("sumo")
    if on_path:
        home = Path(on_path).resolve().parent.parent / "share" / "sumo"
        return SumoInstall(home if home.is_dir() else None, "PATH", _binaries(None))
    raise SumoNotFound(
        f"SUMO was not found (no SUMO_HOME, no PyPI wheel, no /usr/share/sumo, no `sumo` on PATH); {INSTALL_HINT}"
    )


def _import_quietly(name: str) -> ModuleType:
    """Import with what the module prints sent to stderr: libsumo 1.28 prints a pyarrow version warning on stdout
    when another pyarrow is installed (ray[rllib] brings one), which broke every ``--json`` output."""
    with contextlib.redirect_stdout(sys.stderr):
        return importlib.import_module(name)


def _import_with_sumo_tools(name: str) -> ModuleType:
    """Import a SUMO Python module, adding ``$SUMO_HOME/tools`` to sys.path if it is not importable as is."""
    try:
        return _import_quietly(name)
    except ImportError:
        pass
    install = find_sumo()
    tools = install.home / "tools" if install.home else None
    if tools and tools.is_dir() and str(tools) not in sys.path:
        sys.path.append(str(tools))
        try:
            return _import_quietly(name)
        except ImportError:
            pass
    hint = (
        "`pip install libsumo` (or use traci: --set simulation.backend=traci)"
        if name == "libsumo"
        else f"`pip install {name}`"
    )
    if install.source == "debian" and sys.executable != "/usr/bin/python3":
        hint += (
            "; Debian's bindings import only in /usr/bin/python3 (make the venv with --system-site-packages)"
        )
    raise SumoNotFound(f"the Python module `{name}` cannot be imported in {sys.executable}; {hint}")


def import_backend(name: str = "libsumo") -> ModuleType:
    """The TraCI API module: ``libsumo`` (in-process, fast) or ``traci`` (TCP; sumo-gui, several sims)."""
    if name not in ("libsumo", "traci"):
        raise ValueError(f"unknown SUMO backend {name!r}; use 'libsumo' or 'traci'")
    return _import_with_sumo_tools(name)


def import_sumolib() -> ModuleType:
    return _import_with_sumo_tools("sumolib")


def backend_available(name: str) -> tuple[bool, str]:
    """(importable, where-or-why) without raising."""
    try:
        module = import_backend(name)
    except SumoNotFound as err:
        return False, str(err)
    return True, str(Path(module.__file__).parent) if getattr(module, "__file__", None) else name
