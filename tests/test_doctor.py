from __future__ import annotations

import json
import sys

import pytest
from typer.testing import CliRunner

from marl_hss_sumo.cli import app
from marl_hss_sumo.sumo import locate

runner = CliRunner()


def _expected_source() -> tuple[str, str]:
    """What doctor should find in this interpreter: the PyPI wheel (1.28) or Debian's SUMO (1.15)."""
    try:
        import sumo  # noqa: F401  (the eclipse-sumo wheel)
    except ImportError:
        return "debian", "1.15"
    return "pypi-wheel", "1.28"


@pytest.mark.sumo
def test_doctor_reports_this_installation(monkeypatch):
    monkeypatch.delenv("SUMO_HOME", raising=False)
    locate.find_sumo.cache_clear()
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    source, version = _expected_source()
    assert report["source"] == source
    assert report["version"].startswith(version)
    assert report["backends"]["libsumo"]["importable"] and report["backends"]["sumolib"]["importable"]
    assert report["binaries"]["sumo"] and report["binaries"]["netconvert"]
    assert report["native_fcd_replay"] is (version == "1.28")
    assert report["python"] == sys.executable


def test_doctor_fails_with_a_one_line_fix_when_sumo_home_is_wrong(monkeypatch, tmp_path):
    monkeypatch.setenv("SUMO_HOME", str(tmp_path))
    locate.find_sumo.cache_clear()
    try:
        result = runner.invoke(app, ["doctor"])
    finally:
        locate.find_sumo.cache_clear()
    assert result.exit_code == 1
    assert "does not look like a SUMO installation" in result.output
    assert "Traceback" not in result.output


def test_missing_backend_is_a_clear_error_not_an_import_error(monkeypatch):
    real_import = locate.importlib.import_module

    def refuse(name, *args):
        if name == "libsumo":
            raise ImportError("no libsumo here")
        return real_import(name, *args)

    monkeypatch.setattr(locate.importlib, "import_module", refuse)
    with pytest.raises(locate.SumoNotFound, match=r"`libsumo` cannot be imported .*pip install libsumo"):
        locate.import_backend("libsumo")


def test_sumo_home_set_by_importing_libsumo_is_looked_past(monkeypatch, tmp_path):
    """`import libsumo` sets SUMO_HOME to the data-only `sumo_data` wheel when it was unset: not an error."""
    data_only = tmp_path / "sumo_data"
    (data_only / "data").mkdir(parents=True)
    monkeypatch.setenv("SUMO_HOME", str(data_only))
    locate.find_sumo.cache_clear()
    try:
        install = locate.find_sumo()
    except locate.SumoNotFound as err:  # no other SUMO on this machine: the search went on past SUMO_HOME
        assert "does not look like a SUMO installation" not in str(err)
    else:
        assert install.source != "SUMO_HOME"
    finally:
        locate.find_sumo.cache_clear()


def test_a_sumo_module_that_prints_at_import_leaves_stdout_to_the_json(tmp_path, monkeypatch, capsys):
    # libsumo 1.28 prints a pyarrow version warning on stdout when ray[rllib]'s pyarrow is installed
    (tmp_path / "noisy_sumo_module.py").write_text("print('Warning! pyarrow is installed with version 26')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    module = locate._import_with_sumo_tools("noisy_sumo_module")
    out = capsys.readouterr()
    assert module.__name__ == "noisy_sumo_module"
    assert out.out == "" and "Warning! pyarrow" in out.err
