"""Distributed dynamic-average estimators: one interface, one implementation of each.

Every estimator has the form (paper notation, time in hours)::

    xhat_i = z_i + x_i                                   z_i(0) = 0
    dz_i/dt = -k_r z_i - sum_{j in N_i} c(t, xhat_i - xhat_j)

and differs only in the edge coupling ``c``:

* :class:`PPCEstimator` -- the paper's prescribed-performance estimator, equations (9a)-(9d):
  ``c = k / rho(t) * J_T(xi) * T(xi)`` with ``xi = (xhat_i - xhat_j) / rho(t)``,
  ``T(xi) = atanh(xi)``, ``J_T(xi) = 1 / (1 - xi^2)`` and
  ``rho(t) = (rho0 - rho_inf) exp(-lambda t) + rho_inf``.
* :class:`LinearEstimator` -- linear robust dynamic average consensus: ``c = k * (xhat_i - xhat_j)``.
* :class:`PrescribedTimeEstimator` -- the prescribed-time comparator of reference [9925608].

Each estimator states its coupling once, elementwise (:meth:`ConsensusEstimator.flow`), as a
function of the edge difference, a time factor (:meth:`ConsensusEstimator.time_factor`: the
funnel width rho(t) of PPC, the gain mu(t) of the prescribed-time estimator) and its constant
gains. The tick integration of every path (one node, a batch of nodes, the reference runner's
fixed-step mode) is :func:`bms_node.kernel.integrate`; :meth:`ConsensusEstimator.derivative`
serves the reference runner's continuous mode with the same coupling.

Funnel escapes: ``|xi| >= 1`` is outside the domain of ``T``. The coupling never returns NaN or
inf: xi is saturated at ``+-XI_SATURATION`` (0.999) before ``T`` and ``J_T`` are evaluated, which
bounds the coupling of one edge by ``k / rho * J_T(0.999) * T(0.999) ~ 1900 k / rho``. That is the
documented bounded fallback; the escape itself is reported by the caller (see
:func:`funnel_escapes`), never hidden.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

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

    def time_factor(self, t: float) -> float:
        """The coupling's time-varying factor at ``t`` (h): rho(t), mu(t), or 1.0 if none.

        A plain float (``math`` functions): evaluated once per time point, never per edge.
        """
        return 1.0

    def time_factors(self, times: Sequence[float]) -> list[float]:
        """:meth:`time_factor` at each of ``times`` (h): the kernel's sub-step table."""
        return list(map(self.time_factor, times))

    @abstractmethod
    def edge_params(self) -> dict[str, float]:
        """The constant gains :meth:`flow` takes as keywords (per channel)."""

    # ``*args: Any, **kwargs: Any`` in the two signatures below: each estimator names its own
    # gains and coefficients (PPC's rho and k / rho, the linear k, ...), so an override's own
    # parameters are compatible with them

    @staticmethod
    @abstractmethod
    def prepare(factor: np.ndarray, *args: Any, **params: Any) -> tuple[np.ndarray, ...]:
        """The coupling's coefficients that do not depend on the state, elementwise.

        factor  :meth:`time_factor` per edge (any shape; the kernel passes all sub-steps of
                a tick at once); for PPC a re-opened funnel's widened rho
        params  :meth:`edge_params`, floats or arrays of factor's shape
        """

    @staticmethod
    @abstractmethod
    def flow(diff: np.ndarray, *coefficients: Any, **kwargs: Any) -> np.ndarray:
        """Edge term ``c`` elementwise, in estimate units per hour, from ``diff`` =
        ``xhat_i - xhat_j`` and :meth:`prepare`'s coefficients (same shape as diff).

        :meth:`prepare` and :meth:`flow` use only IEEE-exact operations and numpy ufuncs, so
        a value does not depend on the shape or position of the array it is computed in.
        """

    def coupling(self, t: float, diff: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
        """Edge term ``c(t, xhat_i - xhat_j)`` for each directed edge, in estimate units per hour.

        ``rho``: per-edge funnel widths to use instead of ``funnel(t)`` (a re-opened funnel);
        ignored by estimators without a funnel.
        """
        diff = np.asarray(diff, dtype=float)
        factor = rho if rho is not None and self.has_funnel else self.time_factor(t)
        factor = np.broadcast_to(np.asarray(factor, dtype=float), diff.shape)
        return self.flow(diff, *self.prepare(factor, **self.edge_params()))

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
    """The paper's prescribed-performance dynamic average estimator, equations (9a)-(9d).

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

    def time_factor(self, t: float) -> float:
        return self.funnel(t)

    def time_factors(self, times: Sequence[float]) -> list[float]:
        # funnel(t) written out once for the whole list (the same operations, in the same order)
        span, neg_lam, start, rho_inf = self.rho0 - self.rho_inf, -self.lam, self.t0, self.rho_inf
        exp = math.exp
        # ``0.0 if 0.0 > d else d`` is ``max(d, 0.0)`` (a NaN and -0.0 included), without the call
        return [
            span * exp(neg_lam * (0.0 if 0.0 > (d := t - start) else d)) + rho_inf for t in times
        ]

    def edge_params(self) -> dict[str, float]:
        return {"k": self.k}

    @staticmethod
    def prepare(factor: np.ndarray, *, k) -> tuple[np.ndarray, ...]:
        return factor, k / factor  # rho, k / rho

    @staticmethod
    def flow(diff: np.ndarray, rho: np.ndarray, gain: np.ndarray) -> np.ndarray:
        # xi saturated at +-XI_SATURATION; c = (k / rho) J_T(xi) T(xi)
        xi = diff / rho
        np.maximum(xi, -XI_SATURATION, out=xi)
        np.minimum(xi, XI_SATURATION, out=xi)
        out = np.arctanh(xi)
        out *= gain
        xi *= xi
        np.subtract(1.0, xi, out=xi)
        out /= xi
        return out


@dataclass
class LinearEstimator(ConsensusEstimator):
    """Linear robust dynamic average consensus: ``dz_i/dt = -k_r z_i - k sum_j (xhat_i - xhat_j)``."""

    k: float
    k_r: float
    kind: str = "linear"
    substeps: int = 0

    def edge_params(self) -> dict[str, float]:
        return {"k": self.k}

    @staticmethod
    def prepare(factor: np.ndarray, *, k) -> tuple[np.ndarray, ...]:
        return (np.broadcast_to(np.asarray(k, dtype=float), factor.shape),)

    @staticmethod
    def flow(diff: np.ndarray, k: np.ndarray) -> np.ndarray:
        return k * diff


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
        try:
            return min((self.t_p / (self.t_p - t)) ** self.h, self.mu_max)
        except OverflowError:  # just before t_p with a large h: the cap applies
            return self.mu_max

    def time_factor(self, t: float) -> float:
        return self.gain(t)

    def edge_params(self) -> dict[str, float]:
        return {"alpha": self.alpha, "beta": self.beta}

    @staticmethod
    def prepare(factor: np.ndarray, *, alpha, beta) -> tuple[np.ndarray, ...]:
        shape = factor.shape
        return (
            factor,  # mu(t)
            np.broadcast_to(np.asarray(alpha, dtype=float), shape),
            np.broadcast_to(np.asarray(beta, dtype=float), shape),
        )

    @staticmethod
    def flow(diff: np.ndarray, mu: np.ndarray, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
        return mu * (alpha * diff + beta * np.sign(diff))


def funnel_escapes(estimator: ConsensusEstimator, t: float, diff: np.ndarray) -> np.ndarray:
    """Indices of the edges whose modulated error is outside the funnel (``|xi| >= 1``)."""
    xi = estimator.modulated_error(t, diff)
    return np.flatnonzero(np.abs(xi) >= 1.0)


#: A re-opened funnel puts the escaped edge's modulated error back at this |xi|.
XI_REOPEN = 0.9
