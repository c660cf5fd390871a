"""Where the repository's data folders and the user's cache live."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def data_dir(name: str) -> Path:
    """``networks/`` or ``scenarios/`` of the checkout this package runs from (installed with ``pip install -e``)."""
    override = os.environ.get(f"MARL_HSS_SUMO_{name.upper()}")
    folder = Path(override) if override else REPO_ROOT / name
    if not folder.is_dir():
        raise FileNotFoundError(
            f"the data folder {folder} is missing; install marl-hss-sumo from its git checkout with "
            f"`pip install -e .`, or set MARL_HSS_SUMO_{name.upper()} to a folder holding the {name} files"
        )
    return folder


def cache_dir() -> Path:
    base = os.environ.get("MARL_HSS_SUMO_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "marl-hss-sumo"
    )
    path = Path(base)
    path.mkdir(parents=True, exist_ok=True)
    return path
