"""Where the repository's data folders and the user's cache live."""

from __future__ import annotations

import os
import stat
import tempfile
from importlib import resources
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def data_dir(name: str) -> Path:
    """``networks/`` or ``scenarios/``: the checkout's (a source tree or ``pip install -e``), else the copy shipped
    inside the installed package (``pip install .``, a wheel, a git URL), read through importlib.resources."""
    override = os.environ.get(f"MARL_HSS_SUMO_{name.upper()}")
    if override:
        folder = Path(override)
    elif (REPO_ROOT / name).is_dir() and (REPO_ROOT / "pyproject.toml").is_file():
        folder = REPO_ROOT / name
    else:
        folder = Path(str(resources.files("marl_hss_sumo") / name))  # a real folder inside an installed wheel
    if not folder.is_dir():
        raise FileNotFoundError(
            f"the data folder {folder} is missing; reinstall marl-hss-sumo, or set MARL_HSS_SUMO_{name.upper()} "
            f"to a folder holding the {name} files"
        )
    return folder


def cache_dir() -> Path:
    """``$MARL_HSS_SUMO_CACHE``, else ``~/.cache/marl-hss-sumo``: the built networks and the route files.
    Where it cannot be written (a read-only home), :func:`private_temp_folder` ``("cache")``; where neither
    can, the folder itself, whose files are still read (an image built them), a write failing in one line."""
    base = os.environ.get("MARL_HSS_SUMO_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "marl-hss-sumo"
    )
    path = Path(base)
    if _writable(path):
        return path
    temp = private_temp_folder("cache")
    return Path(temp) if temp is not None else path


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError:
        return False
    return True


def private_temp_folder(name: str) -> str | None:
    """``<tmp>/marl-hss-sumo-<name>-<uid>``, a folder only this user can write (mode 0700, owned by them,
    not a link), shared by this user's processes (rollout workers load what the first one wrote); None where
    it cannot be made or written, or where someone else made it (its files could be code this process
    runs)."""
    try:
        folder = os.path.join(tempfile.gettempdir(), f"marl-hss-sumo-{name}-{os.getuid()}")
        os.makedirs(folder, mode=0o700, exist_ok=True)
        info = os.lstat(folder)
        if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o077:
            return None
        tempfile.TemporaryFile(dir=folder).close()  # writable: root "owns" a folder on a read-only mount too
    except OSError:  # also tempfile's FileNotFoundError: no usable temporary folder at all
        return None
    return folder
