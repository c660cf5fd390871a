"""The house's rules that the code itself can check (docs/architecture.md): what may read what."""

from __future__ import annotations

import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "marl_hss_sumo"


def _lines_matching(pattern: str, *, outside: str) -> list[str]:
    return [
        f"{path.relative_to(PACKAGE)}:{number}: {line.strip()}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if path.relative_to(PACKAGE).parts[0] != outside
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if re.search(pattern, line)
    ]


def test_no_module_outside_the_env_reads_an_envs_private_state():
    """The renderer, the audit and the telemetry read MergeEnv.view() and its command listeners."""
    readers = _lines_matching(r"\benv\._[a-z]", outside="env")
    assert not readers, "\n".join(readers)


def test_no_module_outside_sumo_reads_a_simulations_private_state():
    readers = _lines_matching(r"\bsim\._[a-z]", outside="sumo")
    assert not readers, "\n".join(readers)
