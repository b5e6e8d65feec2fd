"""The network's figures per tick during a ``bess-hil sim --dut`` run, as a :class:`Trace`.

The bounds-only checks (:mod:`bus_sim.conformance.bounds`) need what the log's metrics rest
on (:func:`bus_sim.logs.log_trace.load_run`), before the log is finished: the Meas the
simulator sent (E_i, D_i of tick k), the Est, Cmd and Diag frames it took (a node is live at
tick k when its Cmd(k) was taken). :class:`NetworkSeries` keeps them and
:meth:`NetworkSeries.trace` builds the same :class:`bus_sim.logs.trace.Trace` the log gives:
values held between frames, a node's first Meas standing for the ticks before it, the funnel
figures per edge |xhat_i - xhat_j| / rho(t_k) where both ends sent an Est in the tick, raised
to the MaxXi their Diag frames report for the interval the Diag covers.
"""

from __future__ import annotations

import numpy as np

from bms_node.config import make_pair
from bus_sim.logs.trace import FunnelEscape, Trace
from dbc.codec import Decoded, get_codec
from dbc.errors import DecodeError


class NetworkSeries:
    """Per tick: Meas values sent, Est / Cmd / Diag values taken (see the module docstring)."""

    def __init__(self, scenario) -> None:
        self.scenario = scenario
        self.ids = list(scenario.node_ids)
        self.pos = {nid: i for i, nid in enumerate(self.ids)}
        self.codec = get_codec()
        self.rows: dict[int, dict[tuple[str, int], float]] = {}
        self._est_counter: dict[int, int | None] = {}

    def _row(self, tick: int) -> dict[tuple[str, int], float]:
        return self.rows.setdefault(tick, {})

    def meas(self, tick: int, msg) -> None:
        """A Meas frame the simulator sent for ``tick``."""
        try:
            d = self.codec.decode(msg)
        except DecodeError:  # pragma: no cover - the simulator's own frame
            return
        i = self.pos.get(d.node_id)
        if i is None or d.signals["SoC"] is None or d.signals["Load"] is None:
            return
        row = self._row(tick)
        row[("soc", i)], row[("load", i)] = d.signals["SoC"], d.signals["Load"]

    def accepted(self, tick: int, d: Decoded) -> None:
        """A node's frame the simulator took in ``tick``."""
        i = self.pos.get(d.node_id)
        if i is None:
            return
        s, row = d.signals, self._row(tick)
        if d.kind == "Est":
            if self._est_counter.get(i) == d.counter:
                return  # a repeated alive counter is no new estimate (as the log's reader)
            self._est_counter[i] = d.counter
            if s["PowerEstimate"] is not None and s["SocEstimate"] is not None:
                row[("phat", i)], row[("ehat", i)] = s["PowerEstimate"], s["SocEstimate"]
                row[("fresh", i)] = 1.0
        elif d.kind == "Cmd":
            row[("power", i)] = s["PowerSetpoint"] or 0.0
            row[("alive", i)] = 1.0
        elif d.kind == "Diag":
            row[("diag", i)] = 1.0
            row[("maxxi_p", i)] = s["MaxXiPower"] or 0.0
            row[("maxxi_e", i)] = s["MaxXiSoc"] or 0.0

    def trace(self) -> Trace | None:
        """The run so far as a trace (None: no tick with a Cmd taken)."""
        sc, n = self.scenario, len(self.ids)
        ticks = sorted(k for k, row in self.rows.items() if any(key[0] == "alive" for key in row))
        if not ticks:
            return None
        K = len(ticks)

        def column(name: str, k: int) -> tuple[np.ndarray, np.ndarray]:
            row = self.rows[k]
            has = np.array([(name, i) in row for i in range(n)])
            return np.array([row.get((name, i), 0.0) for i in range(n)]), has

        arrays = {
            name: np.zeros((K, n))
            for name in ("soc", "load", "phat", "ehat", "power", "maxxi_p", "maxxi_e")
        }
        flags = {name: np.zeros((K, n), dtype=bool) for name in ("alive", "fresh", "diag")}
        last = {name: np.zeros(n) for name in ("soc", "load", "phat", "ehat")}
        first = {name: np.zeros(n) for name in ("soc", "load")}
        got = {name: np.zeros(n, dtype=bool) for name in ("soc", "load")}
        for k in ticks:  # a node's first Meas stands for the ticks before it
            for name in first:
                values, has = column(name, k)
                new = has & ~got[name]
                first[name][new], got[name][new] = values[new], True
        seen = {name: np.zeros(n, dtype=bool) for name in first}
        for r, k in enumerate(ticks):
            for name in last:
                values, has = column(name, k)
                last[name] = np.where(has, values, last[name])
                arrays[name][r] = last[name]
                if name in seen:
                    seen[name] |= has
                    arrays[name][r] = np.where(seen[name], arrays[name][r], first[name])
            for name in ("power", "maxxi_p", "maxxi_e"):
                arrays[name][r] = column(name, k)[0]
            for name in flags:
                flags[name][r] = column(name, k)[1]
        t = np.array(ticks, dtype=float) * sc.timing.period_h
        est_p, est_e = make_pair(sc.estimator, sc.estimator.kind)
        rho_p = np.array([est_p.funnel(x) for x in t])
        rho_e = np.array([est_e.funnel(x) for x in t])
        edges = [(a, b) for a, b in sc.edges]
        xi = {"phat": np.zeros((K, len(edges))), "ehat": np.zeros((K, len(edges)))}
        cover = {}
        for name, key in (("phat", "maxxi_p"), ("ehat", "maxxi_e")):
            carry, cover[name] = np.zeros(n), np.zeros((K, n))
            for r in range(K - 1, -1, -1):  # a Diag covers the ticks up to its own
                beat = flags["diag"][r]
                carry[beat] = arrays[key][r, beat]
                cover[name][r] = carry
        alive, fresh = flags["alive"], flags["fresh"]
        violations = []
        for e, (a, b) in enumerate(edges):
            ia, ib = self.pos[a], self.pos[b]
            on = alive[:, ia] & alive[:, ib]
            for name, rho in (("phat", rho_p), ("ehat", rho_e)):
                sampled = np.abs(arrays[name][:, ia] - arrays[name][:, ib]) / rho
                sampled = np.where(on & fresh[:, ia] & fresh[:, ib], sampled, 0.0)
                reported = np.maximum(cover[name][:, ia], cover[name][:, ib])
                xi[name][:, e] = np.where(on, np.maximum(sampled, reported), 0.0)
        for r in range(K):
            for channel, name in (("power", "phat"), ("soc", "ehat")):
                for j in np.flatnonzero(xi[name][r] >= 1.0):
                    violations.append(
                        FunnelEscape(float(t[r]), channel, edges[j], float(xi[name][r, j]))
                    )
        return Trace(
            kind=sc.estimator.kind,
            node_ids=list(self.ids),
            edges=edges,
            t=t,
            soc=arrays["soc"],
            power=arrays["power"],
            load=arrays["load"],
            phat=arrays["phat"],
            ehat=arrays["ehat"],
            alive=alive,
            rho_power=rho_p,
            rho_soc=rho_e,
            xi_power=xi["phat"],
            xi_soc=xi["ehat"],
            violations=violations,
            mode="bus",
        )
