"""The package's one way to write a file: whole or not at all, readable as the user's other files."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from marl_hss_sumo import atomic

PACKAGE = Path(atomic.__file__).parent


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    target = tmp_path / "summary.json"
    atomic.write_json(target, {"speed": 27.4})
    with pytest.raises(RuntimeError), atomic.replacing(target) as tmp:
        tmp.write_text('{"speed": 0')
        raise RuntimeError("interrupted")
    assert json.loads(target.read_text()) == {"speed": 27.4}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_json_is_strict_and_ends_with_a_newline(tmp_path):
    target = tmp_path / "a" / "b.json"  # folders are made
    atomic.write_json(target, {"headway": float("inf"), "n": 1})
    text = target.read_text()
    assert text.endswith("}\n") and json.loads(text) == {"headway": None, "n": 1}


def test_files_get_the_users_umask_not_0600(tmp_path):
    old = os.umask(0o022)
    try:
        atomic.write_text(tmp_path / "t.csv", "a\n1\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "t.csv").stat().st_mode) == 0o644


def test_a_figure_is_saved_in_the_format_of_its_suffix(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, _ = plt.subplots()
    atomic.save_figure(fig, tmp_path / "f.png", dpi=20)
    atomic.save_figure(fig, tmp_path / "f.pdf")
    plt.close(fig)
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "f.pdf").read_bytes()[:5] == b"%PDF-"


def test_nothing_else_in_the_package_renames_files_into_place():
    others = [
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if path != Path(atomic.__file__) and "os.replace(" in path.read_text(encoding="utf-8")
    ]
    assert others == []


def test_the_temporary_file_ends_with_the_targets_suffix(tmp_path):
    # programs that write the temporary file (ffmpeg, netconvert) choose the format by its name
    with atomic.replacing(tmp_path / "episode.mp4") as tmp:
        assert tmp.suffix == ".mp4" and tmp.parent == tmp_path and tmp.name.startswith(".")
        tmp.write_bytes(b"x")
    assert (tmp_path / "episode.mp4").read_bytes() == b"x"
