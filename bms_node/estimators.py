"""Distributed dynamic-average estimators: one interface, one implementation of each.

Every estimator has the form (paper notation, time in hours)::

    xhat_i = z_i + x_i                                   z_i(0) = 0
    dz_i/dt = -k_r z_i - sum_{j in N_i} c(t, xhat_i - xhat_j)

and differs only in the edge coupling ``c``:

* :class:`PPCEstimator` -- the paper's prescribed-performance estimator, equations (11a)-(11d):
  ``c = k / rho(t) * J_T(xi) * T(xi)`` with ``xi = (xhat_i - xhat_j) / rho(t)``,
  ``T(xi) = atanh(xi)``, ``J_T(xi) = 1 / (1 - xi^2)`` and
  ``rho(t) = (rho0 - rho_inf) exp(-lambda t) + rho_inf``.
* :class:`LinearEstimator` -- linear robust dynamic average consensus: ``c = k * (xhat_i - xhat_j)``.
* :class:`PrescribedTimeEstimator` -- the prescribed-time comparator of reference [9925608].

The same code serves a single node and all nodes at once. :meth:`ConsensusEstimator.derivative`
takes the owners' estimates and, per *directed* edge, the index of its owner and the neighbour's
estimate; a single node passes ``owner = zeros(deg)`` and its neighbours' last received values,
the vectorised reference runner passes both directions of every edge.

Funnel escapes: ``|xi| >= 1`` is outside the domain of ``T``. The coupling never returns NaN or
inf: xi is saturated at ``+-XI_SATURATION`` (0.999) before ``T`` and ``J_T`` are evaluated, which
bounds the coupling of one edge by ``k / rho * J_T(0.999) * T(0.999) ~ 1900 k / rho``. That is the
documented bounded fallback; the escape itself is reported by the caller (see
:func:`funnel_escapes`), never hidden.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

#: Modulated errors are saturated here before T and J_T are evaluated (bounded fallback).
XI_SATURATION = 0.999


class ConsensusEstimator(ABC):
    """Common form ``dz_i/dt = -k_r z_i - sum_j c(t, xhat_i - xhat_j)``; time in hours."""

    #: Name used in scenario files and logs (set by each subclass).
    kind: str
    #: Leak (robustness) gain k_r in 1/h. ``d/dt mean(z) = -k_r mean(z)`` on undirected graphs.
    k_r: float
    #: Integration sub-steps per tick of this estimator; 0 = the scenario's.
    substeps: int

    def substeps_for(self, default: int) -> int:
        """The sub-step count this estimator integrates a tick with."""
        return self.substeps or default

    #: True for estimators with a performance funnel rho(t) (PPC).
    has_funnel = False

    @abstractmethod
    def coupling(self, t: float, diff: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
        """Edge term ``c(t, xhat_i - xhat_j)`` for each directed edge, in estimate units per hour.

        ``rho``: per-edge funnel widths to use instead of ``funnel(t)`` (a re-opened funnel,
        see :func:`reopen_escaped`); ignored by estimators without a funnel.
        """

    @abstractmethod
    def coupling_one(self, t: float, diff: float, rho: float | None = None) -> float:
        """:meth:`coupling` for one edge, in plain floats: the single node's fast path.

        A node has a handful of neighbours, where numpy's per-call overhead dominates; the two
        must agree to rounding (tests/test_estimators.py checks it for every estimator).
        """

    def funnel(self, t: float) -> float:
        """Funnel width rho(t); ``inf`` for estimators without a funnel."""
        return math.inf

    def derivative(
        self,
        t: float,
        z: np.ndarray,
        xhat: np.ndarray,
        neighbour_xhat: np.ndarray,
        owner: np.ndarray,
    ) -> np.ndarray:
        """dz/dt for the owners in ``z``.

        z, xhat         shape (n_owners,): the owners' intermediate states and estimates
        neighbour_xhat  shape (n_edges,): for each directed edge, the neighbour's estimate
        owner           shape (n_edges,), int: index into ``z`` of the edge's owner
        """
        diff = xhat[owner] - neighbour_xhat
        flow = self.coupling(t, diff)
        return -self.k_r * z - np.bincount(owner, weights=flow, minlength=z.shape[0])

    def modulated_error(self, t: float, diff: np.ndarray) -> np.ndarray:
        """xi = diff / rho(t) (zero for estimators without a funnel)."""
        rho = self.funnel(t)
        if math.isinf(rho):
            return np.zeros_like(diff)
        return diff / rho


@dataclass
class PPCEstimator(ConsensusEstimator):
    """The paper's prescribed-performance dynamic average estimator, equations (11a)-(11d).

    k        coupling gain (estimate units^2 per hour)
    k_r      leak gain, 1/h; Theorem 1 needs k_r > lam
    rho0     funnel width at t = 0 (must exceed the initial disagreement)
    rho_inf  steady-state funnel width; steady-state error <= Diam(G) * rho_inf / 2
    lam      funnel decay rate lambda, 1/h
    t0       time (h) at which the funnel starts (rho(t0) = rho0)
    """

    k: float
    k_r: float
    rho0: float
    rho_inf: float
    lam: float
    t0: float = 0.0
    kind: str = "ppc"
    substeps: int = 0

    has_funnel = True

    def funnel(self, t: float) -> float:
        return (self.rho0 - self.rho_inf) * math.exp(
            -self.lam * max(t - self.t0, 0.0)
        ) + self.rho_inf

    def coupling(self, t: float, diff: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
        if rho is None:
            rho = self.funnel(t)
        xi = np.clip(diff / rho, -XI_SATURATION, XI_SATURATION)
        return (self.k / rho) * np.arctanh(xi) / (1.0 - xi * xi)

    def coupling_one(self, t: float, diff: float, rho: float | None = None) -> float:
        if rho is None:
            rho = self.funnel(t)
        xi = min(max(diff / rho, -XI_SATURATION), XI_SATURATION)
        return (self.k / rho) * math.atanh(xi) / (1.0 - xi * xi)


@dataclass
class LinearEstimator(ConsensusEstimator):
    """Linear robust dynamic average consensus: ``dz_i/dt = -k_r z_i - k sum_j (xhat_i - xhat_j)``."""

    k: float
    k_r: float
    kind: str = "linear"
    substeps: int = 0

    def coupling(self, t: float, diff: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
        return self.k * diff

    def coupling_one(self, t: float, diff: float, rho: float | None = None) -> float:
        return self.k * diff


@dataclass
class PrescribedTimeEstimator(ConsensusEstimator):
    """Prescribed-time comparator after reference [9925608] of the paper (Yang, Liang, Wang, Liu).

    The equations of [9925608] are not available to this project; this is the standard
    prescribed-time form, **reconstructed**, not copied::

        dz_i/dt = -k_r z_i - mu(t) * sum_j [ alpha (xhat_i - xhat_j) + beta sign(xhat_i - xhat_j) ]
        mu(t) = (T_p / (T_p - t))^h for t < T_p, capped at mu_max;  mu(t) = mu_max after T_p

    The sign term is what chatters under sampling (the paper's Case 2). ``k_r`` defaults to 0
    (the published form has no leak term).
    """

    alpha: float
    beta: float
    t_p: float
    h: float
    mu_max: float
    k_r: float = 0.0
    kind: str = "prescribed_time"
    substeps: int = 0

    def gain(self, t: float) -> float:
        """Time-varying gain mu(t), dimensionless, in [1, mu_max]."""
        if t >= self.t_p:
            return self.mu_max
        return min((self.t_p / (self.t_p - t)) ** self.h, self.mu_max)

    def coupling(self, t: float, diff: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
        return self.gain(t) * (self.alpha * diff + self.beta * np.sign(diff))

    def coupling_one(self, t: float, diff: float, rho: float | None = None) -> float:
        sign = math.copysign(1.0, diff) if diff else 0.0
        return self.gain(t) * (self.alpha * diff + self.beta * sign)


def funnel_escapes(estimator: ConsensusEstimator, t: float, diff: np.ndarray) -> np.ndarray:
    """Indices of the edges whose modulated error is outside the funnel (``|xi| >= 1``)."""
    xi = estimator.modulated_error(t, diff)
    return np.flatnonzero(np.abs(xi) >= 1.0)


#: A re-opened funnel puts the escaped edge's modulated error back at this |xi|.
XI_REOPEN = 0.9


def reopen_escaped(
    estimator: ConsensusEstimator,
    t: float,
    diff: np.ndarray,
    extra: np.ndarray,
    t_open: np.ndarray,
) -> np.ndarray:
    """The response to a funnel escape: re-open the funnel of the escaped edges (in place).

    Each directed edge may carry a widening ``extra * exp(-lambda (t - t_open))`` on top of
    rho(t). An edge whose |diff| at ``t`` is at or beyond its (widened) funnel gets
    ``extra = |diff| / XI_REOPEN - rho(t)`` and ``t_open = t``: its coupling sees |xi| = 0.9
    again, and the widening decays at the paper's rate lambda back to rho(t). The escape itself
    is still measured against the paper's rho(t) and reported. Returns the escaped edges' mask.
    """
    if not estimator.has_funnel:
        return np.zeros(diff.shape, dtype=bool)
    base = estimator.funnel(t)
    rho = base + extra * np.exp(-estimator.lam * (t - t_open))
    escaped = np.abs(diff) >= rho
    if escaped.any():
        extra[escaped] = np.abs(diff[escaped]) / XI_REOPEN - base
        t_open[escaped] = t
    return escaped


def integrate_held(
    estimator: ConsensusEstimator,
    t0: float,
    dt: float,
    z: np.ndarray,
    x_held: np.ndarray,
    neighbour_xhat: np.ndarray,
    owner: np.ndarray,
    substeps: int,
    widening: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance z over one tick [t0, t0 + dt] (hours) with inputs held (zero-order hold).

    The owners' own measurement ``x_held`` and the neighbours' estimates ``neighbour_xhat`` stay
    at their last received values for the whole tick; the node integrates its own z in
    ``substeps`` explicit-Euler sub-steps (DESIGN.md: the integration step is not the
    communication period). Returns the new z and, per directed edge, the largest ``|xi|`` seen
    at the sub-step points against the paper's funnel rho(t) (zeros without a funnel).

    ``widening``: per-edge ``(extra, t_open)`` arrays of re-opened funnels, updated in place by
    :func:`reopen_escaped` at the start of the tick; ``None`` keeps the bare funnel (escapes
    then only meet the saturation of xi).
    """
    h = dt / substeps
    z = np.array(z, dtype=float)
    worst = np.zeros(owner.shape[0])
    widen = widening is not None and estimator.has_funnel
    if widen:
        extra, t_open = widening
        reopen_escaped(estimator, t0, (z + x_held)[owner] - neighbour_xhat, extra, t_open)
    t = t0
    for _ in range(substeps):
        xhat = z + x_held
        diff = xhat[owner] - neighbour_xhat
        xi = np.abs(estimator.modulated_error(t, diff))
        np.maximum(worst, xi, out=worst)
        rho = estimator.funnel(t) + extra * np.exp(-estimator.lam * (t - t_open)) if widen else None
        flow = estimator.coupling(t, diff, rho)
        z = z + h * (-estimator.k_r * z - np.bincount(owner, weights=flow, minlength=z.shape[0]))
        t += h
    return z, worst


def integrate_node(
    estimator: ConsensusEstimator,
    t0: float,
    dt: float,
    z: float,
    x_held: float,
    neighbour_xhat: list[float],
    substeps: int,
    widening: tuple[list[float], list[float]] | None = None,
) -> tuple[float, list[float]]:
    """:func:`integrate_held` for one node, in plain floats (the node's per-tick work).

    Same scheme: own measurement and neighbours' estimates held over [t0, t0 + dt] (hours),
    ``substeps`` explicit-Euler sub-steps of the node's own z. Returns the new z and the largest
    ``|xi|`` per neighbour seen at the sub-step points.
    """
    h = dt / substeps
    k_r = estimator.k_r
    coupling_one = estimator.coupling_one
    funnel = estimator.funnel
    worst = [0.0] * len(neighbour_xhat)
    widen = widening is not None and estimator.has_funnel
    if widen:
        extra, t_open = widening
        base0 = funnel(t0)
        lam = estimator.lam
        for idx, other in enumerate(neighbour_xhat):
            diff = abs(z + x_held - other)
            if diff >= base0 + extra[idx] * math.exp(-lam * (t0 - t_open[idx])):
                extra[idx] = diff / XI_REOPEN - base0
                t_open[idx] = t0
    t = t0
    for _ in range(substeps):
        xhat = z + x_held
        rho = funnel(t)
        total = 0.0
        for idx, other in enumerate(neighbour_xhat):
            diff = xhat - other
            xi = abs(diff) / rho
            if xi > worst[idx]:
                worst[idx] = xi
            if widen:
                edge_rho = rho + extra[idx] * math.exp(-lam * (t - t_open[idx]))
                total += coupling_one(t, diff, edge_rho)
            else:
                total += coupling_one(t, diff)
        z = z + h * (-k_r * z - total)
        t += h
    return z, worst
