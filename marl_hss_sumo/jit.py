"""The one compiler setting of every kernel: numba's ``njit``, cached on disk, no ``fastmath``.

Kernels compile on first use and are cached (``cache=True``) where numba finds a writable folder
(``$NUMBA_CACHE_DIR``, next to their module in ``__pycache__``, or the user's ``~/.cache/numba``), so a new
process or rollout worker only loads them. Where none is writable (a read-only filesystem: a container's
``readOnlyRootFilesystem``, a read-only package folder and home), numba refuses to build the kernel at import;
here it is cached in a folder of this user's own under the temporary folder instead, or, where that cannot be
written either, compiled in every process without a cache. The compiled code is the same in every case;
``marl-hss-sumo doctor`` says where the kernels are cached (:func:`cache_status`). There is no second,
uncompiled implementation to keep in step.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
from collections.abc import Callable
from functools import cache
from pathlib import Path

import numba
import numpy as np
from numba import njit
from numba.core import caching

from marl_hss_sumo.paths import private_temp_folder

_PACKAGE = Path(__file__).resolve().parent


def _module_file(dotted: str) -> Path | None:
    """The package file of ``marl_hss_sumo.a.b`` (a module or a package's __init__), or None."""
    path = _PACKAGE.joinpath(*dotted.split(".")[1:])
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(path: Path) -> set[Path]:
    """The package files that the module at ``path`` imports (absolute or relative; a module or names from it)."""
    package = ["marl_hss_sumo", *path.parent.relative_to(_PACKAGE).parts]
    dotted_names = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            dotted_names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(filter(None, [*package[: len(package) - node.level + 1], base]))
            dotted_names += [base, *(f"{base}.{alias.name}" for alias in node.names)]
    return {
        file
        for dotted in dotted_names
        if dotted.startswith("marl_hss_sumo") and (file := _module_file(dotted)) is not None
    }


@cache
def kernel_sources_digest() -> str:
    """sha256 over the source of every package module that defines a kernel or that such a module imports,
    transitively. numba invalidates a cached kernel when its own file changes, not when a kernel or a constant
    it uses from another file does; this digest in every kernel's cache stamp makes any such change recompile."""
    seeds = {path for path in _PACKAGE.rglob("*.py") if "@jit" in path.read_text(encoding="utf-8")}
    seen, todo = set(), list(seeds)
    while todo:
        path = todo.pop()
        if path not in seen:
            seen.add(path)
            todo += _imports(path) - seen
    digest = hashlib.sha256()
    for path in sorted(seen):
        digest.update(path.relative_to(_PACKAGE).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


class _PackageStamp:
    """A cache locator whose source stamp also holds :func:`kernel_sources_digest`."""

    def get_source_stamp(self):
        return (super().get_source_stamp(), kernel_sources_digest())  # type: ignore[misc]


class UserProvidedLocator(_PackageStamp, caching.UserProvidedCacheLocator):
    """numba's ``$NUMBA_CACHE_DIR`` locator, with the package's stamp."""


class InTreeLocator(_PackageStamp, caching.InTreeCacheLocator):
    """numba's ``__pycache__``-next-to-the-module locator, with the package's stamp."""


class UserWideLocator(_PackageStamp, caching.UserWideCacheLocator):
    """numba's user-wide cache locator (``~/.cache/numba``), with the package's stamp."""


_LOCATORS = ",".join(
    f"{__name__}.{cls.__name__}" for cls in (UserProvidedLocator, InTreeLocator, UserWideLocator)
)
_CACHED = njit(cache=True)
_UNCACHED = njit(cache=False)
# every kernel built here: its qualified name -> (the folder numba caches it in, or None; how it got there)
_KERNELS: dict[str, tuple[str | None, str]] = {}


def jit(func: Callable) -> Callable:
    """``njit(cache=True)`` of ``func``; where numba can cache it nowhere, cached in a private temporary
    folder (``paths.private_temp_folder``), else compiled without a cache (never an error at import)."""
    name = f"{func.__module__}.{func.__qualname__}"
    try:
        with _numba_config(CACHE_LOCATOR_CLASSES=numba.config.CACHE_LOCATOR_CLASSES or _LOCATORS):
            kernel = _CACHED(func)
        how = "cache"
    except RuntimeError as err:  # numba: "cannot cache function …: no locator available for file …"
        if "no locator available" not in str(err):
            raise
        kernel, how = _without_a_writable_cache(func)
    _KERNELS[name] = (getattr(getattr(kernel, "_cache", None), "cache_path", None), how)
    return kernel


def _without_a_writable_cache(func: Callable) -> tuple[Callable, str]:
    folder = private_temp_folder("numba")
    if folder is not None:
        # numba's user-provided cache folder (NUMBA_CACHE_DIR) and its default locators, for this kernel only:
        # numba reads them when the kernel's cache is set up, here, and they are put back at once
        try:
            with _numba_config(CACHE_DIR=folder, CACHE_LOCATOR_CLASSES=f"{__name__}.UserProvidedLocator"):
                return _CACHED(func), "temporary"
        except RuntimeError:
            pass
    return _UNCACHED(func), "none"


@contextlib.contextmanager
def _numba_config(**values: str):
    """numba's configuration values set while a kernel's cache is set up (numba reads them then), put back at once."""
    saved = {key: getattr(numba.config, key) for key in values}
    for key, value in values.items():
        setattr(numba.config, key, value)
    try:
        yield
    finally:
        for key, value in saved.items():
            setattr(numba.config, key, value)


def cache_status() -> dict[str, object]:
    """Where the kernels built so far are cached: ``how`` is ``cache`` (where numba chose: NUMBA_CACHE_DIR,
    next to the modules, the user's cache), ``temporary`` (a private temporary folder: nothing else was
    writable), ``none`` (compiled in every process) or ``mixed``; ``folders`` the distinct cache folders;
    ``uncached`` the kernels without a cache."""
    hows = {how for _, how in _KERNELS.values()}
    return {
        "how": hows.pop() if len(hows) == 1 else ("mixed" if hows else "none"),
        "folders": sorted({folder for folder, _ in _KERNELS.values() if folder}),
        "kernels": len(_KERNELS),
        "uncached": sorted(name for name, (folder, _) in _KERNELS.items() if folder is None),
    }


def record_dtype(fields: list[tuple[str, str]]) -> np.dtype:
    """A structured dtype whose elements are ``np.record``: fields read as attributes (``cars[i].x``) both in
    compiled kernels and in plain Python, while arrays stay plain ndarrays (numba dispatches a ``np.recarray``
    several times slower). Python code indexes whole fields as ``cars["x"]``."""
    return np.dtype((np.record, fields))


def record(dtype: np.dtype, **values) -> np.void:
    """One record of a plain structured ``dtype`` with every field given: a kernel's constants. (A plain
    ``np.void`` dispatches in half the time of an ``np.record``, whose attribute lookup runs in Python.)"""
    missing = set(dtype.names) - set(values)
    if missing:
        raise TypeError(f"record: missing field(s) {', '.join(sorted(missing))}")
    out = np.zeros(1, dtype)[0]
    for name, value in values.items():
        out[name] = value
    return out
