"""The estimator step of one node in plain floats, bit for bit the batched kernel's.

:class:`LoneStep` integrates one :class:`bms_node.batch.SyncStep` exactly as a
:class:`bms_node.batch.SyncBatch` of that one step does (:func:`bms_node.kernel.integrate`), and
writes the same results into it (new z, largest |xi| per channel, escapes, non-finite flags, the
re-opened funnels of its :class:`bms_node.batch.NeighbourState`); it only skips numpy's per-call
overhead, which for one node's handful of edges is most of the kernel's time. A lone
:class:`bms_node.node.BmsNode` (a ``bess-hil node`` process) steps with it; a
:class:`bms_node.group.NodeGroup` batches its nodes through the kernel.

Why the results are the kernel's, bit for bit (tests/test_lone.py checks every shipped scenario):

* the same IEEE operations on the same doubles in the same order: Python floats are IEEE
  doubles, and ``+ - * /`` and comparisons round as numpy's do; the sub-step times are
  accumulated ``t += h``; the time factors are the estimator's own
  :meth:`bms_node.estimators.ConsensusEstimator.time_factors`; a node's edge terms are summed
  from 0.0 in ascending neighbour id, as ``numpy.bincount`` sums them;
* the transcendental functions are numpy's own ufuncs (``arctanh`` once per sub-step over all
  the node's edges, ``exp`` for a re-opened funnel), never ``math``'s, whose last bit may differ
  from numpy's vectorised code on some CPUs; the funnel escape figures (``|diff| / rho``, maxima)
  are computed by numpy from the stored differences, as the kernel computes them;
* NaN and signed zeros go where numpy's ``maximum``/``minimum``/``sign`` send them (the
  saturation compares and keeps a NaN, ``sign(-0.0)`` is ``0.0``).

Estimators: :class:`PPCEstimator`, :class:`LinearEstimator` and
:class:`PrescribedTimeEstimator` (:func:`supports`); any other runs the kernel. Units as in
:mod:`bms_node.kernel`: time in hours, estimates in their channel's units.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from bms_node.batch import CHANNELS, FINITE, KernelSpec, SyncStep
from bms_node.estimators import XI_REOPEN, LinearEstimator, PPCEstimator, PrescribedTimeEstimator
from bms_node.lone_code import ATANH_MATH, ATANH_NUMPY, LINEAR, PPC, PRESCRIBED, substep_loop
from bms_node.wmsr import keep_mask

_KINDS: dict[type, str] = {
    PPCEstimator: PPC,
    LinearEstimator: LINEAR,
    PrescribedTimeEstimator: PRESCRIBED,
}

#: An edge's funnel as never widened: (extra, t_open).
_SHUT = (0.0, 0.0)
#: One re-opened funnel: (channel, edge index, (extra, t_open)).
Reopened = tuple[int, int, tuple[float, float]]


def supports(spec: KernelSpec) -> bool:
    """True when :class:`LoneStep` can integrate steps of ``spec``: both channels one of the
    three estimators, the same one, with the same sub-step count."""
    power, soc = spec.estimators
    return (
        type(power) in _KINDS and type(power) is type(soc) and spec.substeps[0] == spec.substeps[1]
    )


class LoneStep:
    """The scalar step of the nodes of ``spec`` (:func:`supports` true); call it with a step."""

    def __init__(self, spec: KernelSpec) -> None:
        if not supports(spec):
            raise ValueError("the scalar step needs two channels of one estimator kind")
        self.spec = spec
        power, soc = self.estimators = spec.estimators
        self.kind = _KINDS[type(power)]
        self.substeps = spec.substeps[0]
        self.funnel = power.has_funnel
        self.reopen = spec.reopen and power.has_funnel
        self.neg_k_r = (-power.k_r, -soc.k_r)
        self.gains: tuple = (
            ((power.alpha, power.beta), (soc.alpha, soc.beta))  # type: ignore[attr-defined]
            if self.kind == PRESCRIBED
            else (power.k, soc.k)  # type: ignore[attr-defined]
        )
        self.atanh_kind = ATANH_MATH if MATH_ATANH else ATANH_NUMPY
        self.atanh = math.atanh if MATH_ATANH else np.arctanh

    def __call__(self, step: SyncStep) -> None:
        """Integrate ``step`` (``step.integrate`` true): the results of ``SyncBatch(spec)`` with
        this one step, written where it writes them (see the module docstring)."""
        spec = self.spec
        power, soc = self.estimators
        active = step.active
        m = len(active)
        substeps = self.substeps
        t0 = step.t0
        h = step.dt / substeps
        times = []
        t = t0
        for _ in range(substeps):  # accumulated in plain floats, as t += h
            times.append(t)
            t = t + h
        nbr_p = [nb.power for _, nb in active]
        nbr_e = [nb.soc for _, nb in active]
        weights = None
        if spec.trim_f and m:
            own = np.array([[step.z_power + step.x_power], [step.z_soc + step.x_soc]])
            nbr = np.array([nbr_p, nbr_e])
            keep = keep_mask(own, nbr, np.zeros(m, dtype=np.intp), spec.trim_f)
            weights = keep.ravel().tolist()
        f_p, f_e = power.time_factors(times), soc.time_factors(times)
        rows: Iterable = zip(f_p, f_e)
        reopened: list[Reopened] = []
        widened = False
        if self.reopen and m:
            rho_p = self._reopen(0, step, times, f_p, nbr_p, reopened)
            rho_e = self._reopen(1, step, times, f_e, nbr_e, reopened)
            if rho_p is not None or rho_e is not None:
                widened = True  # rows: the paper's rho per channel, then the widened ones
                wide_p = rho_p if rho_p is not None else [[fp] * m for fp in f_p]
                wide_e = rho_e if rho_e is not None else [[fe] * m for fe in f_e]
                rows = [(fp, fe, *rp, *re) for fp, fe, rp, re in zip(f_p, f_e, wide_p, wide_e)]
        loop = substep_loop(self.kind, m, spec.event, weights is not None, widened, self.atanh_kind)
        gp, ge = self.gains
        nkp, nke = self.neg_k_r
        own_p, own_e = step.own
        z_p, z_e, worst = loop(
            step.z_power, step.z_soc, step.x_power, step.x_soc, own_p, own_e,
            nbr_p + nbr_e, rows, h, nkp, nke, gp, ge, weights, self.atanh,
        )  # fmt: skip
        if not worst:
            worst = [0.0] * (2 * m)  # no funnel: the kernel's zeros
        _write_back(step, z_p, z_e, worst, m, reopened)

    def _reopen(
        self,
        ch: int,
        step: SyncStep,
        times: list[float],
        factor: list[float],
        nbr: list[float],
        reopened: list[Reopened],
    ) -> list[list[float]] | None:
        """PPC with ``on_escape = "reopen"``, channel ``ch``: re-open the edges at or beyond
        their (widened) funnel at t0 (appended to ``reopened``) and return the widened rho per
        sub-step and edge, ``rho(t) + extra * exp(-lam (t - t_open))`` with numpy's exp as in
        the kernel; None while no funnel is widened (then that is ``rho(t)`` exactly:
        ``0 * exp(x <= 0)`` adds 0)."""
        lam = self.estimators[ch].lam  # type: ignore[attr-defined]  # (a PPCEstimator)
        active = step.active
        widen = [nb.widen_power if ch == 0 else nb.widen_soc for _, nb in active]
        side = step.z_power + step.x_power if ch == 0 else step.z_soc + step.x_soc
        if self.spec.event:  # the own side at t0 as the kernel computes it: sent + (b - b)
            side = step.own[ch] + (side - side)
        t0, f0 = times[0], factor[0]
        # no funnel widened (and exp(-lam (t - t_open)) finite from t0 on): rho(t0) is the limit
        plain = lam >= 0.0 and (
            (t0 >= 0.0 and widen.count(_SHUT) == len(widen))
            or all(extra == 0.0 and t_open <= t0 for extra, t_open in widen)
        )
        if plain:
            hits = [j for j, n in enumerate(nbr) if abs(side - n) >= f0]
            if not hits:
                return None
            limits = [f0] * len(widen)
        else:
            grow = np.exp([-lam * (t0 - t_open) for _, t_open in widen]).tolist()
            limits = [f0 + extra * g for (extra, _), g in zip(widen, grow)]
        for j, (n, limit) in enumerate(zip(nbr, limits)):
            gap = abs(side - n)
            if gap >= limit:
                widen[j] = (gap / XI_REOPEN - f0, t0)
                reopened.append((ch, j, widen[j]))
        exps = np.exp([[-lam * (t - t_open) for _, t_open in widen] for t in times]).tolist()
        return [
            [f + extra * e for (extra, _), e in zip(widen, row)] for f, row in zip(factor, exps)
        ]


def _write_back(
    step: SyncStep, z_p: float, z_e: float, worst: list[float], m: int, reopened: list[Reopened]
) -> None:
    """The results into ``step`` and the re-opened funnels into the neighbours' states."""
    active = step.active
    largest = []
    escapes = []
    for ch in (0, 1):
        edges = worst[ch * m : (ch + 1) * m]
        top = 0.0
        for w in edges:  # numpy's maximum, from 0.0: a NaN stays
            if not w <= top and top == top:
                top = w
        largest.append(top)
        escapes += [(CHANNELS[ch], active[j][0], w) for j, w in enumerate(edges) if w >= 1.0]
    for ch, j, funnel in reopened:
        nb = active[j][1]
        if ch == 0:
            nb.widen_power = funnel
        else:
            nb.widen_soc = funnel
    bad_p, bad_e = not z_p - z_p == 0.0, not z_e - z_e == 0.0  # inf or NaN: z kept
    if not bad_p:
        step.z_power = z_p
    if not bad_e:
        step.z_soc = z_e
    step.max_xi = (largest[0], largest[1])
    step.escapes = escapes
    step.nonfinite = (bad_p, bad_e) if bad_p or bad_e else FINITE


def numpy_atanh_is_libm() -> bool:
    """True when numpy's float64 ``arctanh`` is, on this machine, the C library's ``atanh``
    that ``math.atanh`` calls: numpy reports that it runs its baseline loop (numpy >= 2's
    :func:`numpy.lib.introspect.opt_func_info`; the vectorised loops of some CPUs round
    differently) and the two agree on a grid of 4001 points of (-1, 1). Otherwise the scalar
    step evaluates arctanh with numpy, once per sub-step over the node's edges."""
    try:
        from numpy.lib.introspect import opt_func_info

        info = opt_func_info(func_name="^arctanh$", signature="float64")["arctanh"]
        current = str(next(iter(info.values()))["current"])
    except Exception:  # an older numpy, or another layout of its report: numpy's own
        return False
    if not current.startswith("baseline"):
        return False
    grid = [i / 2000.0 * 0.9999 for i in range(-2000, 2001)]
    return bool(np.arctanh(grid).tolist() == [math.atanh(x) for x in grid])


#: arctanh by ``math.atanh`` (here the same function as numpy's), not by a numpy call
MATH_ATANH = numpy_atanh_is_libm()


__all__ = ["MATH_ATANH", "LoneStep", "numpy_atanh_is_libm", "supports"]
