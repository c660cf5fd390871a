"""The kernels' one switch on the barrier: per row kind, a compiled function that calls the row of the barrier
whose code the constants record carries (``s.barrier``, its place in :data:`.registry.NAMES`).

numba cannot call through a table of functions, so each switch is written out from the registry when this
module loads; with ``paper`` and ``braking`` registered, ``leader_row`` reads

    def leader_row(s, gap, v, lead_v, c, lead_brake):
        if s.barrier == 0:
            return paper_leader_row(s, gap, v, lead_v, c, lead_brake)
        return braking_leader_row(s, gap, v, lead_v, c, lead_brake)

The last barrier answers any other code; :func:`.certify.constants` writes registered codes only.
"""

from __future__ import annotations

from collections.abc import Callable

from marl_hss_sumo.jit import jit

from .registry import BARRIERS, NAMES

ROW_KINDS = {
    "leader_row": "gap, v, lead_v, c, lead_brake",
    "lhs": "k, w, v",
    "barrier_speed": "k, w, bound",
    "rear_row": "gap, v_rear, v, c, v_next",
}
"""Each compiled function of a barrier module, with its arguments after the constants record ``s``."""


def _switch(kind: str) -> Callable:
    arguments = ROW_KINDS[kind]
    lines = [f"def {kind}(s, {arguments}):"]
    for code, name in enumerate(NAMES[:-1]):
        lines += [f"    if s.barrier == {code}:", f"        return {name}_{kind}(s, {arguments})"]
    lines.append(f"    return {NAMES[-1]}_{kind}(s, {arguments})")
    namespace = {"__name__": __name__, **{f"{name}_{kind}": getattr(BARRIERS[name], kind) for name in NAMES}}
    exec(compile("\n".join(lines) + "\n", __file__, "exec"), namespace)
    function = namespace[kind]
    function.__doc__ = f"The selected barrier's ``{kind}(s, {arguments})``."
    return jit(function)


leader_row = _switch("leader_row")
lhs = _switch("lhs")
barrier_speed = _switch("barrier_speed")
rear_row = _switch("rear_row")
