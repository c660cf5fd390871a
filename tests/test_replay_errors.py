"""Bad FCD files give a clear replay error naming what is wrong, never a KeyError or IndexError traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from marl_hss_sumo.sumo.locate import SumoError
from marl_hss_sumo.sumo.replay import parse_vehicle, read_fcd

GOOD = {"id": "cav_0.1", "x": "10.0", "y": "-2.0", "angle": "90.0", "speed": "25.0", "lane": "main_in_0"}


def test_a_good_record_parses():
    assert parse_vehicle(GOOD, Path("f.xml"), 0.0) == ("cav_0.1", "main_in", 0, 10.0, -2.0, 90.0, 25.0)


@pytest.mark.parametrize(
    ("record", "words"),
    [
        ({k: v for k, v in GOOD.items() if k != "x"}, "lacks x"),
        ({k: v for k, v in GOOD.items() if k not in ("lane", "angle")}, "lacks angle, lane"),
        ({**GOOD, "speed": "fast"}, "not a number"),
        ({**GOOD, "lane": "main_in"}, "not a number or a lane id"),
    ],
)
def test_a_bad_record_names_what_is_wrong(record, words):
    with pytest.raises(SumoError, match=words):
        parse_vehicle(record, Path("f.xml"), 1.5)


def test_a_timestep_without_a_time_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.xml"
    path.write_text('<fcd-export><timestep time="x"><vehicle id="a"/></timestep></fcd-export>')
    with pytest.raises(SumoError, match="no valid time"):
        list(read_fcd(path))


@pytest.mark.sumo
def test_replaying_a_truncated_fcd_file_is_one_line(tmp_path):
    path = tmp_path / "cut.xml"
    path.write_text(
        '<fcd-export>\n<timestep time="0.00">\n<vehicle id="a" x="1" y="-2" angle="90" speed="20" lane="main_in_0"/>\n'
        '</timestep>\n<timestep time="0.07">\n<vehicle id="a" x="2'
    )
    proc = subprocess.run(
        [sys.executable, "-m", "marl_hss_sumo.cli", "replay", str(path), "--exact", "--no-gui"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0 and "not a complete FCD XML file" in proc.stderr
    assert "Traceback" not in proc.stderr
