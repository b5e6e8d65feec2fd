"""Time series of one run, whatever produced it (reference runner, CAN-in-the-loop log).

All arrays are sampled at the tick times; shape (K,) or (K, n) for n nodes, (K, m) for m
undirected edges. Units: t in hours, SoC as a fraction, powers and loads proportional (1/h).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FunnelEscape:
    """A funnel escape: |xi| >= 1 on ``edge`` (node ids) of ``channel`` ("power"/"soc") at t (h)."""

    t: float
    channel: str
    edge: tuple[int, int]
    value: float


@dataclass
class Trace:
    kind: str  # estimator kind that produced it
    node_ids: list[int]
    edges: list[tuple[int, int]]  # undirected, node ids
    t: np.ndarray  # (K,) h
    soc: np.ndarray  # (K, n) E_i
    power: np.ndarray  # (K, n) P_i applied to the plant
    load: np.ndarray  # (K, n) D_i
    phat: np.ndarray  # (K, n) Phat_i
    ehat: np.ndarray  # (K, n) Ehat_i
    alive: np.ndarray  # (K, n) bool: node communicating and supplying power
    rho_power: np.ndarray  # (K,) funnel of the power channel (inf without funnel)
    rho_soc: np.ndarray  # (K,)
    xi_power: np.ndarray  # (K, m) max |xi| per edge over the tick (0 where the edge is down)
    xi_soc: np.ndarray  # (K, m)
    violations: list[FunnelEscape] = field(default_factory=list)
    mode: str = "fixed"  # "fixed" (sample-and-hold), "continuous" or "bus"
    #: event-triggered Est: (K, n) bool, the node sent its Est at the tick (None: periodic)
    est_sent: np.ndarray | None = None
    #: event-triggered Est whose log has no ``/node/state`` (nodes started elsewhere report
    #: none): the estimates between a node's events are unknown, the figures resting on
    #: them n/a (never computed from the held values)
    state_missing: bool = False
    #: simulated bus: offered load of the inter-node channel per tick (wire time / slot)
    bus_offered: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.node_ids)

    def save(self, path: str) -> None:
        """Write the time series as .npz (arrays) or .csv (one row per tick, wide format)."""
        if str(path).endswith(".npz"):
            np.savez_compressed(
                path,
                node_ids=np.array(self.node_ids),
                edges=np.array(self.edges).reshape(-1, 2),
                t=self.t,
                soc=self.soc,
                power=self.power,
                load=self.load,
                phat=self.phat,
                ehat=self.ehat,
                alive=self.alive,
                rho_power=self.rho_power,
                rho_soc=self.rho_soc,
                xi_power=self.xi_power,
                xi_soc=self.xi_soc,
            )
            return
        columns = ["t_h"]
        blocks = [self.t[:, None]]
        for name, arr in (
            ("soc", self.soc),
            ("power", self.power),
            ("load", self.load),
            ("phat", self.phat),
            ("ehat", self.ehat),
        ):
            columns += [f"{name}_{i}" for i in self.node_ids]
            blocks.append(arr)
        columns += ["rho_power", "rho_soc"]
        blocks += [self.rho_power[:, None], self.rho_soc[:, None]]
        columns += [f"xi_power_{a}_{b}" for a, b in self.edges]
        columns += [f"xi_soc_{a}_{b}" for a, b in self.edges]
        blocks += [self.xi_power, self.xi_soc]
        table = np.hstack(blocks)
        np.savetxt(path, table, delimiter=",", header=",".join(columns), comments="", fmt="%.9g")


def clip_trace(trace: Trace, t_end: float) -> Trace:
    """``trace`` up to and including ``t_end`` (h), e.g. to match a truncated log's span."""
    keep = trace.t <= t_end + 1e-9
    arrays = {
        name: getattr(trace, name)[keep]
        for name in (
            "t", "soc", "power", "load", "phat", "ehat", "alive",
            "rho_power", "rho_soc", "xi_power", "xi_soc",
        )
    }  # fmt: skip
    violations = [v for v in trace.violations if v.t <= t_end + 1e-9]
    return dataclasses.replace(trace, violations=violations, **arrays)
