"""Reference runner: all nodes at once, no CAN.

Two modes over the same model (:mod:`bus_sim.plant.soc`), estimators (:mod:`bms_node.estimators`)
and allocation (:mod:`bms_node.allocation`):

``continuous``
    The closed loop as the paper writes it, integrated with ``scipy.integrate.solve_ivp`` (a stiff
    method, BDF), split at fault times and load steps; outputs sampled at the tick times.

``fixed``
    Sample-and-hold at the communication period: the information pattern of the CAN bus. At tick
    k (time t_k = k * period) every live node

    1. integrates its own z over [t_{k-1}, t_k] in ``substeps`` sub-steps, holding its own last
       measurement x(t_{k-1}) and its neighbours' estimates sent at tick k-1, with the
       nodes' numerical kernel (:func:`bms_node.kernel.integrate`): fed the same values, a
       :class:`bms_node.node.BmsNode` computes the same bits;
    2. forms xhat(t_k) = z(t_k) + x(t_k) from its new measurement and sends it;
    3. computes its set-point P_i(t_k), which the plant holds over [t_k, t_{k+1}].

    A neighbour silent for ``timing.silence_ticks`` ticks is dropped from the sum (as the node on
    the bus does); until then its last value is held.

    With ``[communication] est = "event"`` the nodes send their estimates through the
    trigger of :mod:`bms_node.trigger` (:mod:`bus_sim.reference.event`): neighbours hold the
    last value sent, each node's own side of the coupling is its own last-sent value, and
    |xi| per edge is the larger of the coupled and the estimates' own differences.

Faults used here: ``node_loss`` (the node stops communicating and supplying power at t_start_h,
and its load leaves the network: the averages are over the remaining nodes).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from bms_node.allocation import allocate
from bms_node.config import make_pair
from bms_node.estimators import ConsensusEstimator
from bms_node.graph import directed_edge_arrays
from bms_node.kernel import integrate, step_times
from bms_node.trigger import PERIODIC
from bms_node.wmsr import keep_mask
from bus_sim.logs.trace import FunnelEscape, Trace
from bus_sim.plant.loads import LoadSet
from bus_sim.plant.soc import PlantParams, step_held
from bus_sim.reference.event import EventComm
from dbc.errors import BessHilError, ResourceError
from hil_scenarios.model import Scenario

MODES = ("fixed", "continuous")
#: Estimators whose right-hand side is discontinuous (sign term): fixed mode only.
DISCONTINUOUS_KINDS = ("prescribed_time",)


@dataclass(frozen=True)
class _Topology:
    ids: list[int]
    edges: list[tuple[int, int]]
    src: np.ndarray  # directed edges: owner index
    dst: np.ndarray  # neighbour index
    undirected: np.ndarray  # undirected edge index of each directed edge


def _topology(scenario: Scenario) -> _Topology:
    ids = scenario.node_ids
    edges = [(a, b) for a, b in scenario.edges]
    src, dst = directed_edge_arrays(ids, edges)
    # by owner, then ascending neighbour id: the kernel's summation order (as in the node)
    order = np.lexsort((np.asarray(ids)[dst], src))
    src, dst = src[order], dst[order]
    pos = {i: p for p, i in enumerate(ids)}
    index = {(pos[a], pos[b]): e for e, (a, b) in enumerate(edges)}
    index.update({(pos[b], pos[a]): e for e, (a, b) in enumerate(edges)})
    undirected = np.array([index[(int(s), int(d))] for s, d in zip(src, dst)], dtype=int)
    return _Topology(ids, edges, np.asarray(src), np.asarray(dst), undirected)


def loss_times(scenario: Scenario) -> np.ndarray:
    """Per node, the time (h) it is lost (``inf`` if never): the continuous mode's breaks.
    The ticks of the losses are :attr:`hil_scenarios.model.Scenario.loss_ticks`."""
    out = np.full(scenario.n, math.inf)
    pos = {i: p for p, i in enumerate(scenario.node_ids)}
    for spec in scenario.fault_specs:
        if spec.kind == "node_loss" and spec.node in pos:
            out[pos[spec.node]] = min(out[pos[spec.node]], spec.t_start_h)
    return out


def _edge_max(values: np.ndarray, undirected: np.ndarray, m: int) -> np.ndarray:
    out = np.zeros(m)
    np.maximum.at(out, undirected, values)
    return out


def _violations(
    t: float, channel: str, xi: np.ndarray, edges: list[tuple[int, int]]
) -> list[FunnelEscape]:
    return [FunnelEscape(t, channel, edges[e], float(xi[e])) for e in np.flatnonzero(xi >= 1.0)]


def trace_bytes(scenario: Scenario) -> int:
    """Bytes of one :class:`Trace` of ``scenario``: per sample t, five float channels and
    ``alive`` per node, two funnel widths and two margins per edge."""
    n, m = scenario.n, len(scenario.edges)
    per_sample = 8 * (1 + 5 * n + 2 + 2 * m) + n
    return (scenario.timing.n_ticks + 1) * per_sample


def available_memory() -> int | None:
    """Bytes the machine can still give us (``MemAvailable``), or None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


#: The traces are computed into working arrays and then the metrics copy them: about twice
#: the traces' own size at the peak (measured on Case 1 with tracemalloc: 1.7x).
WORKING_FACTOR = 2.0


def check_memory(scenario: Scenario, traces: int = 1, available: int | None = None) -> int:
    """Refuse, before anything is allocated, a horizon whose ``traces`` time series would not
    fit in the memory the machine has; returns the estimate, bytes."""
    need = int(WORKING_FACTOR * traces * trace_bytes(scenario))
    have = available_memory() if available is None else available
    if have is not None and need > have:
        raise ResourceError(
            f"{scenario.source}: timing: {scenario.timing.n_ticks:,} ticks of {scenario.n} "
            f"nodes need about {_size(need)} of memory for the time series; "
            f"{_size(have)} is available (shorten duration_h or lengthen period_s)"
        )
    return need


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} EB"  # pragma: no cover


def simulate(scenario: Scenario, mode: str = "fixed", kind: str | None = None) -> Trace:
    """Run ``scenario`` with estimator ``kind`` (default: the scenario's) in ``mode``.

    Raises :class:`dbc.errors.ResourceError` if the horizon does not fit in memory.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
    refuse_physical(scenario)
    check_memory(scenario)
    kind = kind or scenario.estimator.kind
    est_p, est_e = make_pair(scenario.estimator, kind)
    if mode == "fixed":
        return _simulate_fixed(scenario, kind, est_p, est_e)
    if kind in DISCONTINUOUS_KINDS:
        raise ValueError(
            f"the {kind} estimator's sign term has no classical solution for solve_ivp "
            "(it chatters at the solver's step); run it in fixed mode"
        )
    return _simulate_continuous(scenario, kind, est_p, est_e)


def refuse_physical(scenario: Scenario) -> None:
    """The reference runner steps the ideal plant only (equation (2)): a scenario with a
    physical ``[plant]`` model is refused in one line (:class:`dbc.errors.BessHilError`)."""
    plant = getattr(scenario, "plant", None)
    if plant is not None and plant.physical:
        raise BessHilError(
            f"{scenario.source}: [plant] model = {plant.model!r}: the reference runner "
            "(simulate, report of a scenario, reference campaigns) runs the ideal plant only; "
            "run it on the bus with bess-hil run"
        )
    if getattr(scenario, "network", None) is not None:
        raise BessHilError(
            f"{scenario.source}: [network]: the reference runner (simulate, report of a "
            "scenario, reference campaigns) has no DC network; run it on the bus with bess-hil run"
        )


def simulate_all(scenario: Scenario, mode: str = "fixed") -> dict[str, Trace]:
    """The scenario's estimator and every ``compare`` estimator, each in its own closed loop.

    In continuous mode an estimator with a discontinuous right-hand side runs in fixed mode
    (its ``Trace.mode`` says so).
    """
    kinds = [scenario.estimator.kind, *scenario.estimator.compare]
    refuse_physical(scenario)
    check_memory(scenario, len(set(kinds)))  # every trace is held at once
    return {
        k: simulate(scenario, "fixed" if k in DISCONTINUOUS_KINDS else mode, k)
        for k in dict.fromkeys(kinds)
    }


def _simulate_fixed(
    scenario: Scenario, kind: str, est_p: ConsensusEstimator, est_e: ConsensusEstimator
) -> Trace:
    topo = _topology(scenario)
    n, m = scenario.n, len(topo.edges)
    timing = scenario.timing
    dt = timing.period_h
    n_ticks = timing.n_ticks
    loads = LoadSet(scenario.nodes)
    rating = np.array([node.rating for node in scenario.nodes])
    params = PlantParams()
    # a node lost at t_loss sends nothing from the first tick at or after t_loss
    lost = scenario.loss_ticks
    dead_from = np.array(
        [n_ticks + 1 if math.isinf(lost[nid]) else lost[nid] for nid in scenario.node_ids],
        dtype=int,
    )

    reopen = getattr(scenario.estimator, "on_escape", "reopen") == "reopen"
    n_dir = topo.src.shape[0]
    # re-opened funnels per channel (power, SoC) and directed edge: (extra, t_open)
    widen = (np.zeros((2, n_dir)), np.zeros((2, n_dir)))
    subs = (est_p.substeps_for(timing.substeps), est_e.substeps_for(timing.substeps))
    period_ms = timing.period_s * 1000.0
    K = n_ticks + 1
    out = {name: np.zeros((K, n)) for name in ("soc", "power", "load", "phat", "ehat")}
    alive_out = np.zeros((K, n), dtype=bool)
    xi_p_out = np.zeros((K, m))
    xi_e_out = np.zeros((K, m))
    violations: list[FunnelEscape] = []

    soc = np.array([node.soc0 for node in scenario.nodes], dtype=float)
    z_p = np.zeros(n)
    z_e = np.zeros(n)
    x_prev_p = np.zeros(n)
    x_prev_e = np.zeros(n)
    sent_p = np.zeros(n)  # last estimate each node sent
    sent_e = np.zeros(n)
    last_sent = np.full(n, -(10**9))  # tick of each node's last estimate frame
    comm = getattr(scenario, "communication", PERIODIC)
    event = EventComm(comm, topo.ids, timing.silence_ticks) if comm.event else None
    node_xi = None
    pos = {nid: i for i, nid in enumerate(topo.ids)}
    ends = tuple(np.array([pos[e[side]] for e in topo.edges], dtype=int) for side in (0, 1))

    for k in range(K):
        t = k * dt
        alive = k < dead_from
        load = loads(t)
        if k > 0:
            t0, step = step_times(k - 1, k, period_ms)
            if event is None:
                edge_on = alive[topo.src] & ((k - 1) - last_sent[topo.dst] < timing.silence_ticks)
            else:
                edge_on = event.edge_on(k, topo.src, topo.dst, alive)
                sent_p, sent_e = event.sent
            src, dst, und = topo.src[edge_on], topo.dst[edge_on], topo.undirected[edge_on]
            sub_widen = (widen[0][:, edge_on], widen[1][:, edge_on]) if reopen else None
            held = np.stack([sent_p[dst], sent_e[dst]])
            keep = None
            if scenario.security.resilient_f:  # the W-MSR-style rule, as the nodes apply it
                own = np.stack([z_p, z_e]) + np.stack([x_prev_p, x_prev_e])
                keep = keep_mask(own, held, src, scenario.security.resilient_f)
            res = integrate(
                (est_p, est_e),
                subs,
                np.full(n, t0),
                np.full(n, step),
                np.stack([z_p, z_e]),
                np.stack([x_prev_p, x_prev_e]),
                held,
                src,
                sub_widen,
                keep,
                own=None if event is None else event.sent,
            )
            if sub_widen is not None:
                widen[0][:, edge_on], widen[1][:, edge_on] = sub_widen
            if event is not None:  # per node and channel, the largest coupled |xi| of the step
                node_xi = np.zeros((2, n))
                for ch in range(2):
                    np.maximum.at(node_xi[ch], src, res.worst[ch])
            z_p = np.where(alive, res.z[0], z_p)
            z_e = np.where(alive, res.z[1], z_e)
            xi_p_out[k] = _edge_max(res.worst[0], und, m)
            xi_e_out[k] = _edge_max(res.worst[1], und, m)
            if event is None:
                violations += _violations(t, "power", xi_p_out[k], topo.edges)
                violations += _violations(t, "soc", xi_e_out[k], topo.edges)
        phat = z_p + load
        ehat = z_e + soc
        if event is not None:
            _true_xi(
                k, ends, alive, phat, ehat, est_p.funnel(t), est_e.funnel(t), xi_p_out, xi_e_out
            )
            event.after_tick(k, phat, ehat, alive, (est_p.funnel(t), est_e.funnel(t)), node_xi)
        if event is not None:  # escapes of the coupled and of the true differences
            violations += _violations(t, "power", xi_p_out[k], topo.edges)
            violations += _violations(t, "soc", xi_e_out[k], topo.edges)
        power = np.where(alive, allocate(phat, ehat, soc, scenario.a1, scenario.a2, rating), 0.0)
        out["soc"][k], out["power"][k], out["load"][k] = soc, power, load
        out["phat"][k], out["ehat"][k] = phat, ehat
        alive_out[k] = alive
        sent_p = np.where(alive, phat, sent_p)
        sent_e = np.where(alive, ehat, sent_e)
        last_sent = np.where(alive, k, last_sent)
        x_prev_p = np.where(alive, load, x_prev_p)
        x_prev_e = np.where(alive, soc, x_prev_e)
        soc = step_held(soc, power, dt, params)

    t_grid = np.arange(K) * dt
    trace = Trace(
        kind=kind,
        node_ids=topo.ids,
        edges=topo.edges,
        t=t_grid,
        alive=alive_out,
        rho_power=np.array([est_p.funnel(t) for t in t_grid]),
        rho_soc=np.array([est_e.funnel(t) for t in t_grid]),
        xi_power=xi_p_out,
        xi_soc=xi_e_out,
        violations=violations,
        mode="fixed",
        soc=out["soc"],
        power=out["power"],
        load=out["load"],
        phat=out["phat"],
        ehat=out["ehat"],
    )
    if event is not None:
        trace.est_sent = np.array(event.sent_log)
    return trace


def _true_xi(k, ends, alive, phat, ehat, rho_p, rho_e, xi_p, xi_e) -> None:
    """Event mode: raise tick ``k``'s |xi| per edge to that of the estimates themselves,
    |xhat_i - xhat_j| / rho(t_k) (the coupled, held differences may be smaller)."""
    ia, ib = ends
    on = alive[ia] & alive[ib]
    xi_p[k] = np.maximum(xi_p[k], np.where(on, np.abs(phat[ia] - phat[ib]) / rho_p, 0.0))
    xi_e[k] = np.maximum(xi_e[k], np.where(on, np.abs(ehat[ia] - ehat[ib]) / rho_e, 0.0))


def _simulate_continuous(
    scenario: Scenario, kind: str, est_p: ConsensusEstimator, est_e: ConsensusEstimator
) -> Trace:
    topo = _topology(scenario)
    n, m = scenario.n, len(topo.edges)
    timing = scenario.timing
    loads = LoadSet(scenario.nodes)
    rating = np.array([node.rating for node in scenario.nodes])
    lost_at = loss_times(scenario)
    duration = timing.n_ticks * timing.period_h
    t_grid = np.arange(timing.n_ticks + 1) * timing.period_h

    breaks = {0.0, duration}
    breaks.update(float(t) for t in lost_at if 0.0 < t < duration)
    breaks.update(float(t) for _, t in loads.discontinuities() if 0.0 < t < duration)
    breaks_sorted = sorted(breaks)

    def rhs(t: float, y: np.ndarray, alive: np.ndarray, edge_on: np.ndarray) -> np.ndarray:
        soc, z_p, z_e = y[:n], y[n : 2 * n], y[2 * n :]
        phat = z_p + loads(t)
        ehat = z_e + soc
        power = np.where(alive, allocate(phat, ehat, soc, scenario.a1, scenario.a2, rating), 0.0)
        src, dst = topo.src[edge_on], topo.dst[edge_on]
        dz_p = np.where(alive, est_p.derivative(t, z_p, phat, phat[dst], src), 0.0)
        dz_e = np.where(alive, est_e.derivative(t, z_e, ehat, ehat[dst], src), 0.0)
        # the plant model: dE/dt = -P (bus_sim.plant.soc.update with T = 1)
        return np.concatenate([-power, dz_p, dz_e])

    y = np.concatenate([[node.soc0 for node in scenario.nodes], np.zeros(2 * n)])
    samples = np.zeros((t_grid.size, 3 * n))
    for a, b in zip(breaks_sorted[:-1], breaks_sorted[1:]):
        alive = lost_at > a + 1e-12
        edge_on = alive[topo.src] & alive[topo.dst]
        idx = np.flatnonzero((t_grid >= a - 1e-12) & (t_grid < b - 1e-12))
        t_eval = np.append(np.clip(t_grid[idx], a, b), b)  # b last: the next segment's start
        sol = _solve_ivp()(
            rhs,
            (a, b),
            y,
            method="BDF",
            t_eval=t_eval,
            args=(alive, edge_on),
            rtol=1e-8,
            atol=1e-11,
        )
        if not sol.success:  # pragma: no cover - reported, not hidden
            raise RuntimeError(f"solve_ivp failed on [{a}, {b}] h: {sol.message}")
        samples[idx] = sol.y[:, :-1].T
        y = sol.y[:, -1]
    samples[-1] = y  # the run's end, t_grid[-1] == duration

    soc, z_p, z_e = samples[:, :n], samples[:, n : 2 * n], samples[:, 2 * n :]
    load = loads.evaluate_many(t_grid)
    if load.shape != (t_grid.size, n):
        load = load.T
    phat = z_p + load
    ehat = z_e + soc
    alive = lost_at[None, :] > t_grid[:, None]
    power = np.where(alive, allocate(phat, ehat, soc, scenario.a1, scenario.a2, rating), 0.0)
    xi_p = np.zeros((t_grid.size, m))
    xi_e = np.zeros((t_grid.size, m))
    violations: list[FunnelEscape] = []
    for e, (a_id, b_id) in enumerate(topo.edges):
        ia, ib = topo.ids.index(a_id), topo.ids.index(b_id)
        on = alive[:, ia] & alive[:, ib]
        for arr, est, vals in ((xi_p, est_p, phat), (xi_e, est_e, ehat)):
            rho = np.array([est.funnel(t) for t in t_grid])
            arr[:, e] = np.where(on, np.abs(vals[:, ia] - vals[:, ib]) / rho, 0.0)
    for k, t in enumerate(t_grid):
        violations += _violations(float(t), "power", xi_p[k], topo.edges)
        violations += _violations(float(t), "soc", xi_e[k], topo.edges)
    return Trace(
        kind=kind,
        node_ids=topo.ids,
        edges=topo.edges,
        t=t_grid,
        soc=soc,
        power=power,
        load=load,
        phat=phat,
        ehat=ehat,
        alive=alive,
        rho_power=np.array([est_p.funnel(t) for t in t_grid]),
        rho_soc=np.array([est_e.funnel(t) for t in t_grid]),
        xi_power=xi_p,
        xi_soc=xi_e,
        violations=violations,
        mode="continuous",
    )


def _solve_ivp():
    """scipy's ``solve_ivp``, imported when the continuous mode runs (scipy costs a node
    process, which imports this module for :func:`loss_times`, about 0.3 s and 40 MB)."""
    from scipy.integrate import solve_ivp

    return solve_ivp
