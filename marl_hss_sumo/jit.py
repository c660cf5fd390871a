"""The one compiler setting of every kernel: numba's ``njit``, cached on disk, no ``fastmath``.

Kernels compile on first use and are cached next to their module (``cache=True``), so a new process or rollout
worker only loads them. There is no second, uncompiled implementation to keep in step.
"""

import numpy as np
from numba import njit

jit = njit(cache=True)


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
