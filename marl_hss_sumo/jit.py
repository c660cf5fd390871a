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

from collections.abc import Callable

import numba
import numpy as np
from numba import njit

from marl_hss_sumo.paths import private_temp_folder

_CACHED = njit(cache=True)
_UNCACHED = njit(cache=False)
# every kernel built here: its qualified name -> (the folder numba caches it in, or None; how it got there)
_KERNELS: dict[str, tuple[str | None, str]] = {}


def jit(func: Callable) -> Callable:
    """``njit(cache=True)`` of ``func``; where numba can cache it nowhere, cached in a private temporary
    folder (``paths.private_temp_folder``), else compiled without a cache (never an error at import)."""
    name = f"{func.__module__}.{func.__qualname__}"
    try:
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
        chosen = {"CACHE_DIR": folder, "CACHE_LOCATOR_CLASSES": ""}
        saved = {key: getattr(numba.config, key) for key in chosen if hasattr(numba.config, key)}
        for key in saved:
            setattr(numba.config, key, chosen[key])
        try:
            return _CACHED(func), "temporary"
        except RuntimeError:
            pass
        finally:
            for key, value in saved.items():
                setattr(numba.config, key, value)
    return _UNCACHED(func), "none"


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
