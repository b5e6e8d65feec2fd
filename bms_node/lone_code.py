"""The sub-step loop of :mod:`bms_node.lone`, written out for one node's edge count.

A node integrates its two channels (power, soc) over the same sub-steps, each over its ``m``
edges. Python spends most of a loop over a handful of floats on the loop itself, so the loop
body is generated once per shape (estimator kind, ``m``, event mode, edge weights, widened
funnel, how arctanh is evaluated) as straight-line code on local variables, compiled and kept
(:func:`substep_loop`). The generated code is the kernel's arithmetic
(:mod:`bms_node.kernel`, :mod:`bms_node.estimators`) term by term, in the kernel's order:

* PPC:             ``xi = d / rho``, saturated at +-XI_SATURATION;
                   ``atanh(xi) * (k / rho) / (1 - xi * xi)``
* linear:          ``k * d``
* prescribed time: ``mu * (alpha * d + beta * sign(d))``

(``d = xhat_i - xhat_j``), then ``* w`` with the resilient rule's weights, summed from 0.0 in
edge order, and ``z = z + h * (-k_r * z - total)``. PPC's funnel figure per edge is the largest
``|d| / rho(t)`` over the sub-step points (the paper's funnel, not a widened one), a NaN kept as
numpy's ``max`` keeps it.

The loop's signature (floats unless said)::

    loop(zp, ze, xp, xe, op, oe, nbr, rows, h, nkp, nke, kp, ke, ww, atanh) -> (zp, ze, worst)

``zp, ze`` z at t0, ``xp, xe`` the held measurements, ``op, oe`` the last-sent estimates
(event mode), ``nbr`` the 2m neighbour values (power edges, then soc), ``rows`` one tuple per
sub-step: the time factor per channel (rho(t) for PPC, mu(t) for prescribed time, unused by
linear) followed, with a widened funnel, by the 2m widened rhos; ``h`` the sub-step length (h),
``nkp, nke`` -k_r (1/h), ``kp, ke`` the gain k (PPC and linear) or the pair (alpha, beta)
(prescribed time), ``ww`` the 2m edge weights (or None), ``atanh`` arctanh of one float
(:data:`ATANH_MATH`) or of a tuple (:data:`ATANH_NUMPY`). ``worst``: PPC's 2m funnel figures
(a list; empty for the other kinds).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from bms_node.estimators import XI_SATURATION

#: How arctanh is evaluated in a generated PPC loop: one numpy call per sub-step over the
#: tuple of the node's saturated xi, or ``math.atanh`` per edge.
ATANH_NUMPY = "numpy"
ATANH_MATH = "math"

PPC, LINEAR, PRESCRIBED = "ppc", "linear", "prescribed_time"

Loop = Callable[..., tuple[float, float, list[float]]]
_loops: dict[tuple, Loop] = {}


def substep_loop(kind: str, m: int, event: bool, weighted: bool, widened: bool, atanh: str) -> Loop:
    """The compiled loop of this shape (see the module docstring), built on first use."""
    key = (kind, m, event, weighted, widened, atanh)
    loop = _loops.get(key)
    if loop is None:
        namespace: dict[str, Any] = {"inf": math.inf}
        exec(compile(source(*key), f"<bms_node.lone_code {key}>", "exec"), namespace)
        loop = _loops[key] = namespace["loop"]
    return loop


def source(kind: str, m: int, event: bool, weighted: bool, widened: bool, atanh: str) -> str:
    """The Python source of the loop of this shape (see the module docstring)."""
    edges = range(2 * m)
    funnel = kind == PPC and m > 0
    head = ["def loop(zp, ze, xp, xe, op, oe, nbr, rows, h, nkp, nke, kp, ke, ww, atanh):"]
    if m:
        head.append(f"{_names('n', edges)}, = nbr")
        if weighted:
            head.append(f"{_names('w', edges)}, = ww")
    if funnel:
        head.append(f"{_names('g', edges)}, = {', '.join(['-inf'] * len(edges))},")
    if kind == PRESCRIBED:
        head += ["ap, bp = kp", "ae, be = ke"]
    if event:
        head += ["bsp = zp + xp", "bse = ze + xe"]
    rho = [("fp" if e < m else "fe") for e in edges]
    if kind == PPC and widened:
        head.append(f"for fp, fe, {_names('r', edges)}, in rows:")
        rho = [f"r{e}" for e in edges]
    else:
        head.append("for fp, fe in rows:")
    body = ["sp = zp + xp", "se = ze + xe"]
    if event:  # the own side starts from the last-sent value (exactly)
        body += ["sp = op + (sp - bsp)", "se = oe + (se - bse)"]
    body += [f"d{e} = {'sp' if e < m else 'se'} - n{e}" for e in edges]
    if funnel:
        for e in edges:
            body += [
                f"q = abs(d{e}) / {'fp' if e < m else 'fe'}",
                f"if not q <= g{e} and g{e} == g{e}:",  # numpy's max: a NaN stays
                f"    g{e} = q",
            ]
        for e in edges:
            body += [
                f"x{e} = d{e} / {rho[e]}",
                f"if x{e} > {XI_SATURATION!r}:",
                f"    x{e} = {XI_SATURATION!r}",
                f"elif x{e} < {-XI_SATURATION!r}:",
                f"    x{e} = {-XI_SATURATION!r}",
            ]
        if atanh == ATANH_NUMPY:
            body.append(f"{_names('a', edges)}, = atanh(({_names('x', edges)},)).tolist()")
        else:
            body += [f"a{e} = atanh(x{e})" for e in edges]
    for lane, first in (("p", 0), ("e", m)):
        body.append(f"t{lane} = 0.0")
        for e in range(first, first + m):
            body.append(f"t{lane} += {_term(kind, e, m, rho[e], weighted)}")
    body += ["zp = zp + h * (nkp * zp - tp)", "ze = ze + h * (nke * ze - te)"]
    tail = f"return zp, ze, [{_names('g', edges) if funnel else ''}]"
    lines = [head[0]] + ["    " + x for x in head[1:]] + ["        " + x for x in body]
    return "\n".join([*lines, "    " + tail]) + "\n"


def _term(kind: str, e: int, m: int, rho: str, weighted: bool) -> str:
    """The coupling term of edge ``e`` (the kernel's ``flow``, times its weight)."""
    if kind == PPC:
        k = "kp" if e < m else "ke"
        term = f"a{e} * ({k} / {rho}) / (1.0 - x{e} * x{e})"
    elif kind == LINEAR:
        term = f"{'kp' if e < m else 'ke'} * d{e}"
    else:
        mu, a, b = ("fp", "ap", "bp") if e < m else ("fe", "ae", "be")
        # numpy.sign: 1.0, -1.0, 0.0 for either zero, NaN for NaN
        sign = f"(1.0 if d{e} > 0.0 else -1.0 if d{e} < 0.0 else 0.0 if d{e} == 0.0 else d{e})"
        term = f"{mu} * ({a} * d{e} + {b} * {sign})"
    return f"({term}) * w{e}" if weighted else term


def _names(prefix: str, edges: range) -> str:
    return ", ".join(f"{prefix}{e}" for e in edges)


__all__ = ["ATANH_MATH", "ATANH_NUMPY", "LINEAR", "PPC", "PRESCRIBED", "Loop", "source"]
__all__ += ["substep_loop"]
