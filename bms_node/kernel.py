"""The numerical kernel: one tick of the consensus estimators for a batch of nodes at once.

Every path that integrates estimator states goes through :func:`integrate`: a single
:class:`bms_node.node.BmsNode` (a batch of one), a :class:`bms_node.group.NodeGroup` (all its
nodes at once) and the reference runner's fixed-step mode (:mod:`bus_sim.reference.runner`, the whole
network). Fed the same values they therefore agree bit for bit.

The scheme (paper notation, time in hours; see :mod:`bms_node.estimators`): over the node's step
[t0, t0 + dt] its own measurement ``x`` and its neighbours' estimates stay at their last received
values (zero-order hold) and ``z`` takes ``substeps`` explicit-Euler sub-steps of length
``h = dt / substeps``::

    xhat = z + x
    z <- z + h * (-k_r z - sum_j c(t_s, xhat - xhat_j))          t_s = t0, t0 + h, ...

Why the results do not depend on the batch:

* time: a node's step is [last_tick * P, last_tick * P + (tick - last_tick) * P] with
  ``P = period_ms / 3.6e6`` (:func:`step_times`, the one rule); the sub-step times are
  accumulated ``t += h`` in plain floats, and the time factors (rho(t) of PPC, mu(t) of the
  prescribed-time estimator) are evaluated once per distinct (t0, dt) with ``math`` functions;
* per edge, only IEEE-exact operations (+ - * /, comparisons) and numpy ufuncs, whose value
  for one element does not depend on the length, offset or stride of the array
  (tests/test_kernel.py checks this for the ufuncs used);
* summation order: the edges of a node are summed in the order they are listed, starting from
  0.0 (``numpy.bincount`` adds sequentially); every caller lists a node's edges in ascending
  neighbour id.

Funnel escapes (PPC): the worst ``|xi| = |xhat_i - xhat_j| / rho(t)`` per edge at the sub-step
points is returned, measured against the paper's funnel; ``|xi| >= 1`` is an escape the caller
counts and reports. With ``on_escape = "reopen"`` an edge whose difference at t0 is at or beyond
its (widened) funnel gets ``extra = |diff| / XI_REOPEN - rho(t0)`` and ``t_open = t0``; its
coupling then uses ``rho(t) + extra * exp(-lambda (t - t_open))``. Otherwise xi is saturated at
``XI_SATURATION`` (the bounded coupling). A non-finite new z (which the bounded coupling should
make impossible) is never returned: the previous z is kept and flagged in
:attr:`KernelResult.nonfinite`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bms_node.estimators import XI_REOPEN, ConsensusEstimator

#: Milliseconds per hour: a step of ``period_ms`` lasts ``period_ms / MS_PER_HOUR`` hours.
MS_PER_HOUR = 3.6e6


def step_times(last_tick: int, tick: int, period_ms: float) -> tuple[float, float]:
    """(t0, dt) in hours of the step from ``last_tick`` to ``tick`` at ``period_ms``."""
    period_h = period_ms / MS_PER_HOUR
    return last_tick * period_h, (tick - last_tick) * period_h


@dataclass
class KernelResult:
    """What :func:`integrate` returns for ``c`` channels, ``n`` nodes and ``m`` edges."""

    z: np.ndarray  # (c, n) new z; where not finite, the previous z
    worst: np.ndarray  # (c, m) largest |xi| per edge at the sub-step points (0 without funnel)
    nonfinite: np.ndarray  # (c, n) bool: the integration gave a non-finite z (kept the old one)
    reopened: np.ndarray | None = None  # (c, m) bool: funnels re-opened at t0 (with widening)

    @property
    def escaped(self) -> np.ndarray:
        """(c, m) bool: the edge's modulated error left the paper's funnel (|xi| >= 1)."""
        return self.worst >= 1.0

    @property
    def escapes(self) -> int:
        """How many (channel, edge) pairs escaped the funnel during the step."""
        return int(np.count_nonzero(self.escaped))


def integrate(
    estimators: Sequence[ConsensusEstimator],
    substeps: Sequence[int],
    t0: np.ndarray,
    dt: np.ndarray,
    z: np.ndarray,
    x_held: np.ndarray,
    neighbour: np.ndarray,
    owner: np.ndarray,
    widening: tuple[np.ndarray, np.ndarray] | None = None,
    keep: np.ndarray | None = None,
    own: np.ndarray | None = None,
) -> KernelResult:
    """Advance the z of ``n`` nodes over their steps, ``c`` estimator channels at once.

    estimators  one per channel (e.g. power and SoC), c of them
    substeps    sub-steps per tick of each channel
    t0, dt      (n,) start and length of each node's step, h (:func:`step_times`)
    z, x_held   (c, n) intermediate states and the held own measurements
    neighbour   (c, m) per directed edge, the neighbour's last received estimate
    owner       (m,) int: index of the edge's owner node; a node's edges are summed in the
                order listed (ascending neighbour id by convention)
    widening    re-opened funnels ``(extra, t_open)``, each (c, m), updated in place; ``None``:
                saturate only (``on_escape = "saturate"``, or an estimator without a funnel)
    keep        (c, m) edge weights, 0 where the resilient rule trims the edge
                (:mod:`bms_node.wmsr`); ``None``: every edge counts
    own         (c, n) event-triggered Est (:mod:`bms_node.trigger`): each node's own
                last-sent estimate; its side of every edge is then
                ``own + ((z + x) - (z0 + x))``, exactly ``own`` at t0, so both ends of an edge
                start the step from the same two numbers. ``None`` (periodic): ``z + x``
    """
    z = np.asarray(z, dtype=float)
    c, n = z.shape
    x_held = np.asarray(x_held, dtype=float).reshape(c, n)
    neighbour = np.asarray(neighbour, dtype=float).reshape(c, -1)
    owner = np.asarray(owner, dtype=np.intp)
    t0 = np.asarray(t0, dtype=float).reshape(n)
    dt = np.asarray(dt, dtype=float).reshape(n)
    same = len({type(e) for e in estimators}) == 1 and len(set(substeps)) == 1
    if c > 1 and not same and keep is not None:
        raise ValueError("the resilient rule needs channels of one estimator kind")
    if c > 1 and not same:  # channels that cannot share a pass: one pass each
        parts = [
            integrate(
                [estimators[ch]],
                [substeps[ch]],
                t0,
                dt,
                z[ch : ch + 1],
                x_held[ch : ch + 1],
                neighbour[ch : ch + 1],
                owner,
                None if widening is None else (widening[0][ch : ch + 1], widening[1][ch : ch + 1]),
                own=None
                if own is None
                else np.asarray(own, dtype=float).reshape(c, n)[ch : ch + 1],
            )
            for ch in range(c)
        ]
        reopened = [p.reopened for p in parts if p.reopened is not None]
        return KernelResult(
            np.concatenate([p.z for p in parts]),
            np.concatenate([p.worst for p in parts]),
            np.concatenate([p.nonfinite for p in parts]),
            np.concatenate(reopened) if len(reopened) == len(parts) else None,
        )
    if own is not None:
        own = np.asarray(own, dtype=float).reshape(c, n)
    return _integrate(
        estimators, substeps[0], t0, dt, z, x_held, neighbour, owner, widening, keep, own
    )


def _time_groups(t0: np.ndarray, dt: np.ndarray) -> tuple[list[tuple[float, float]], np.ndarray]:
    """The distinct (t0, dt) pairs and, per node, the index of its pair."""
    starts, lengths = t0.tolist(), dt.tolist()
    n = len(starts)
    if n and starts.count(starts[0]) == n and lengths.count(lengths[0]) == n:
        return [(starts[0], lengths[0])], np.zeros(n, dtype=np.intp)
    index: dict[tuple[float, float], int] = {}
    of_node = [index.setdefault(key, len(index)) for key in zip(starts, lengths)]
    return list(index), np.asarray(of_node, dtype=np.intp)


_CACHE_SIZE = 4096
_plans: dict[tuple, tuple] = {}
_tables: dict[tuple, tuple] = {}


def _plan(estimators, keys: tuple[str, ...], n: int, owner: np.ndarray) -> tuple:
    """The arrays that depend only on the estimators and the edge structure (cached)."""
    key = (keys, n, owner.tobytes())
    plan = _plans.get(key)
    if plan is None:
        c, m = len(estimators), owner.shape[0]
        lane_owner = (owner[None, :] + n * np.arange(c)[:, None]).ravel()
        neg_k_r = np.repeat(np.array([-e.k_r for e in estimators], dtype=float), n)
        names = estimators[0].edge_params()
        params = {
            name: np.repeat(np.array([e.edge_params()[name] for e in estimators]), m)
            for name in names
        }
        lam = None
        if estimators[0].has_funnel:
            lam = np.repeat(np.array([e.lam for e in estimators], dtype=float), m)
        if len(_plans) >= _CACHE_SIZE:
            _plans.clear()
        plan = _plans[key] = _frozen((lane_owner, neg_k_r, params, lam))
    return plan


def _table(estimators, keys, substeps: int, groups: list[tuple[float, float]]) -> tuple:
    """Sub-step times (substeps, groups) and time factors (substeps, c * groups) (cached)."""
    key = (keys, substeps, tuple(groups))
    found = _tables.get(key)
    if found is None:
        times = []
        t_now = [g[0] for g in groups]
        steps = [g[1] / substeps for g in groups]
        for _ in range(substeps):  # accumulated in plain floats, as t += h
            times.append(t_now)
            t_now = [t + h for t, h in zip(t_now, steps)]
        flat = [t for row in times for t in row]
        # per channel its factor at every sub-step time (substeps x groups), then laid out
        # (substeps, c * groups), channel-major
        columns = np.array([e.time_factors(flat) for e in estimators], dtype=float)
        factors = columns.reshape(len(estimators), substeps, len(groups)).transpose(1, 0, 2)
        factors = np.ascontiguousarray(factors).reshape(substeps, -1)
        if len(_tables) >= _CACHE_SIZE:
            _tables.clear()
        found = _tables[key] = _frozen((np.array(times), factors))
    return found


def _keys(estimators) -> tuple:
    """A cache key of the estimators: their class and field values (what their repr shows)."""
    try:
        key = tuple((type(e), tuple(vars(e).items())) for e in estimators)
        hash(key)
    except TypeError:  # an estimator without a plain, hashable state
        return tuple(repr(e) for e in estimators)
    return key


def _frozen(arrays: tuple) -> tuple:
    """Mark cached arrays read-only (they are shared between calls and threads)."""
    for a in arrays:
        for arr in a.values() if isinstance(a, dict) else (a,):
            if isinstance(arr, np.ndarray):
                arr.flags.writeable = False
    return arrays


def _integrate(
    estimators, substeps, t0, dt, z, x_held, neighbour, owner, widening, keep=None, own=None
):
    c, n = z.shape
    m = owner.shape[0]
    est0 = estimators[0]
    keys = _keys(estimators)
    groups, node_group = _time_groups(t0, dt)
    n_groups = len(groups)
    times, table = _table(estimators, keys, substeps, groups)
    lane_owner, neg_k_r, params, lam = _plan(estimators, keys, n, owner)
    # lanes: channel-major (c * n); edges likewise (c * m)
    size = c * n
    lane_h = np.empty(size)
    lane_h.reshape(c, n)[...] = dt / substeps
    # the time factor per sub-step and edge: (substeps, c * groups) -> (substeps, c * m)
    if n_groups == 1:
        factor = np.repeat(table, m, axis=1)
    else:
        edge_group = node_group[owner]
        factor = table[:, (edge_group[None, :] + n_groups * np.arange(c)[:, None]).ravel()]
    funnel = est0.has_funnel
    nbr = neighbour.ravel()
    zz = z.ravel().copy()
    xx = x_held.ravel()
    if own is None:
        own_side = None
    else:  # event-triggered: the own side starts from the last-sent value (exactly)
        sent, base = own.ravel(), zz + xx

        def own_side(zz: np.ndarray) -> np.ndarray:
            return sent + ((zz + xx) - base)

    rho = factor  # the coupling's rho: the funnel, widened where re-opened
    escaped = None
    if funnel and widening is not None:
        extra = np.ascontiguousarray(widening[0], dtype=float).ravel()
        t_open = np.ascontiguousarray(widening[1], dtype=float).ravel()
        if n_groups == 1:
            t_edge = np.repeat(times, c * m, axis=1)
        else:
            t_edge = np.empty((substeps, c, m))
            t_edge[...] = times[:, node_group[owner]][:, None, :]
            t_edge = t_edge.reshape(substeps, c * m)
        # re-open the edges that are at or beyond their (widened) funnel at t0
        gap = np.abs((zz + xx if own_side is None else own_side(zz))[lane_owner] - nbr)
        escaped = gap >= factor[0] + extra * np.exp(-lam * (t_edge[0] - t_open))
        if escaped.any():
            extra[escaped] = gap[escaped] / XI_REOPEN - factor[0][escaped]
            t_open[escaped] = t_edge[0][escaped]
        rho = factor + extra * np.exp(-lam * (t_edge - t_open))
        widening[0][...] = extra.reshape(c, m)
        widening[1][...] = t_open.reshape(c, m)
    coefficients = list(zip(*est0.prepare(rho, **params)))  # per sub-step
    flow = est0.flow
    diffs = np.empty((substeps, c * m))  # the edge differences at the sub-step points
    weight = None if keep is None else np.asarray(keep, dtype=float).ravel()
    for s in range(substeps):
        side = zz + xx if own_side is None else own_side(zz)
        diff = np.subtract(side[lane_owner], nbr, out=diffs[s])
        terms = flow(diff, *coefficients[s])
        if weight is not None:
            terms = terms * weight
        total = np.bincount(lane_owner, weights=terms, minlength=size)
        zz = zz + lane_h * (neg_k_r * zz - total)
    worst = (np.abs(diffs) / factor).max(axis=0) if funnel and m else np.zeros(c * m)
    new = zz.reshape(c, n)
    finite = np.isfinite(new)
    if not finite.all():  # the bounded coupling should make this impossible
        new = np.where(finite, new, z)
    reopened = None if escaped is None else escaped.reshape(c, m)
    return KernelResult(new, worst.reshape(c, m), ~finite, reopened)


__all__ = ["KernelResult", "MS_PER_HOUR", "integrate", "step_times"]
