"""Build a node's two estimators (power and SoC channel) from a scenario's estimator section."""

from __future__ import annotations

from typing import Any

from bms_node.estimators import (
    ConsensusEstimator,
    LinearEstimator,
    PPCEstimator,
    PrescribedTimeEstimator,
)

ESTIMATOR_KINDS = ("ppc", "linear", "prescribed_time")


def make_estimator(spec: Any, kind: str, channel: str) -> ConsensusEstimator:
    """One estimator for ``channel`` ("power" or "soc") of the scenario's ``spec``.

    ``spec`` is a :class:`hil_scenarios.model.EstimatorSpec` (duck-typed so that the node does
    not depend on the scenario package). The comparators reuse the channel's k_r (linear) and the
    shared prescribed-time gains (which have no leak term).
    """
    gains = getattr(spec, channel)
    if kind == "ppc":
        return PPCEstimator(
            k=gains.k, k_r=gains.k_r, rho0=gains.rho0, rho_inf=gains.rho_inf, lam=gains.lam
        )
    if kind == "linear":
        return LinearEstimator(k=spec.linear_k, k_r=gains.k_r)
    if kind == "prescribed_time":
        pt = spec.prescribed_time
        return PrescribedTimeEstimator(
            alpha=pt.alpha,
            beta=pt.beta,
            t_p=pt.t_p,
            h=pt.h,
            mu_max=pt.mu_max,
            substeps=pt.substeps,
        )
    raise ValueError(f"unknown estimator kind {kind!r}; expected one of {ESTIMATOR_KINDS}")


def make_pair(spec: Any, kind: str | None = None) -> tuple[ConsensusEstimator, ConsensusEstimator]:
    """(power estimator, SoC estimator) of ``kind`` (default: the scenario's own kind)."""
    kind = kind or spec.kind
    return make_estimator(spec, kind, "power"), make_estimator(spec, kind, "soc")
