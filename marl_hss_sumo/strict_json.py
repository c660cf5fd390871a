"""Strict JSON: what every JSON file and ``--json`` output of the tool goes through.

JSON (RFC 8259) has no NaN or Infinity; Python's ``json`` writes them anyway, and ``jq`` or JavaScript's
``JSON.parse`` then reject the whole document. Here a float that is not finite becomes ``null``: a value that is
undefined (NaN: the speed of the leader of a car that has none) or unbounded (inf: the time headway of a car with
no leader, the minimum over no pairs). The human tables keep printing ``inf`` and ``nan``.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def finite_or_null(value: Any) -> Any:
    """``value`` with every float that is not finite replaced by None, through dicts, lists and tuples; numpy
    scalars become Python numbers."""
    if isinstance(value, np.generic) and not isinstance(value, np.str_ | np.bytes_):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite_or_null(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_null(item) for item in value]
    return value


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite_or_null` (``obj``), with ``allow_nan=False``: a value that would still write
    NaN or Infinity is an error, never invalid JSON. ``kwargs`` go to ``json.dumps`` (``indent``, ``default``)."""
    return json.dumps(finite_or_null(obj), allow_nan=False, **kwargs)
