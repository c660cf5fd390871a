"""Shared fixtures. Tests that need a real SUMO are marked ``sumo`` and skipped with a reason when it is missing."""

from __future__ import annotations

import pytest

from marl_hss_sumo.scenario import load_scenario


def _sumo_problem() -> str | None:
    from marl_hss_sumo.sumo.locate import SumoError, find_sumo, import_backend, import_sumolib

    try:
        find_sumo().binary("sumo")
        import_backend("libsumo")
        import_sumolib()
    except SumoError as err:
        return str(err)
    return None


def pytest_collection_modifyitems(config, items):
    problem = None
    checked = False
    for item in items:
        if "sumo" in item.keywords:
            if not checked:
                problem, checked = _sumo_problem(), True
            if problem:
                item.add_marker(pytest.mark.skip(reason=f"no SUMO: {problem}"))


@pytest.fixture(scope="session")
def moderate():
    return load_scenario("moderate")


@pytest.fixture(scope="session")
def light():
    return load_scenario("light")
