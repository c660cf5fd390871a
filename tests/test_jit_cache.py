"""A kernel's on-disk cache is invalidated when any package file it depends on changes, not only its own file
(numba's own stamp covers one file: a constant or kernel changed in another would load stale machine code)."""

from __future__ import annotations

import shutil

import pytest

from marl_hss_sumo import jit as jit_module
from marl_hss_sumo.env import state


@pytest.fixture
def package_copy(tmp_path, monkeypatch):
    copy = tmp_path / "marl_hss_sumo"
    shutil.copytree(jit_module._PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(jit_module, "_PACKAGE", copy)
    jit_module.kernel_sources_digest.cache_clear()
    yield copy
    jit_module.kernel_sources_digest.cache_clear()


def test_the_digest_follows_the_kernels_imports_and_nothing_else(package_copy):
    before = jit_module.kernel_sources_digest()
    (package_copy / "cli" / "__init__.py").write_text(
        "# not imported by any kernel module\n", encoding="utf-8"
    )
    jit_module.kernel_sources_digest.cache_clear()
    assert jit_module.kernel_sources_digest() == before
    # shield/params.py defines no kernel; shield/barriers/certify.py's kernels use its constants
    params = package_copy / "shield" / "params.py"
    params.write_text(params.read_text(encoding="utf-8") + "\n# changed\n", encoding="utf-8")
    jit_module.kernel_sources_digest.cache_clear()
    assert jit_module.kernel_sources_digest() != before


def test_relative_and_absolute_imports_are_both_followed():
    barriers = jit_module._PACKAGE / "shield" / "barriers" / "certify.py"
    found = {path.relative_to(jit_module._PACKAGE).as_posix() for path in jit_module._imports(barriers)}
    assert "shield/params.py" in found


def test_a_kernels_cache_stamp_holds_the_digest():
    if jit_module._KERNELS[f"{state.__name__}.committed"][1] == "none":
        pytest.skip("kernels are compiled without a cache here")
    stamp = state.committed._cache._impl.locator.get_source_stamp()
    assert stamp[1] == jit_module.kernel_sources_digest()
