"""Where the repository's data folders and the user's cache live."""

from __future__ import annotations

import os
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
    base = os.environ.get("MARL_HSS_SUMO_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "marl-hss-sumo"
    )
    path = Path(base)
    path.mkdir(parents=True, exist_ok=True)
    return path
