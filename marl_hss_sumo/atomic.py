"""Files written whole or not at all: the one way the package writes a file that someone may read meanwhile (a
checkpoint, a summary, a network in the cache) or that an interrupt must not leave half written.

Everything is written to a temporary file beside the target, flushed to disk, and renamed over the target in one
step, so a reader sees the old file or the new one; on an error the temporary file is removed and the target is
untouched. The temporary file is created with the user's umask (not ``mkstemp``'s 0600), so results stay as
readable as any other file the user writes.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from marl_hss_sumo import strict_json


@contextlib.contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` for the caller (or a program it runs) to write; when the block ends without
    an error it is flushed to disk and renamed to ``path``, and otherwise removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the target's suffix last: programs that write it (ffmpeg) choose the format by the name
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: str | Path, data: bytes) -> None:
    with replacing(path) as tmp, open(tmp, "xb") as handle:
        handle.write(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any, **dumps: Any) -> None:
    """Strict JSON (:mod:`marl_hss_sumo.strict_json`), indented by 2, with a final newline; ``dumps`` go to
    ``strict_json.dumps`` (e.g. ``sort_keys=True``)."""
    write_text(path, strict_json.dumps(obj, **{"indent": 2, "default": str, **dumps}) + "\n")


def save_figure(figure: Any, path: str | Path, **savefig: Any) -> None:
    """A matplotlib figure, in the format its suffix names (``.png``, ``.pdf``)."""
    with replacing(path) as tmp:
        figure.savefig(tmp, format=Path(path).suffix.lstrip("."), **savefig)
