"""The network in the plant's loop: one power flow per plant sub-step, the converters' droop
between the plant model's converter and its battery.

:class:`NetworkRun` has the plant model's ``step(t, x, u, params)`` (bus_sim/core/plantrun.py
calls it instead of the model's): per sub-step

1. the model's ``reference(t, x, u, params)``: each converter's own set-point P*_i (1/h; the
   Thevenin converter's lagged, ramp-limited output, the ideal plant's set-point), in W;
2. the converters' bounds: +-the rating, no discharge at or below a2, no charge at or above
   a1, nothing from a lost node (its load is gone too);
3. the power flow (:class:`bus_sim.plant.network.flow.PowerFlow`) with the loads' profiles at
   t (the node's ``load``, its power at V_nom);
4. the model's ``step(..., supply=P_i)``: the battery delivers what its converter puts on the
   network. Where it delivers less (a derating, a cut-off within the sub-step), that is the
   converter's bound and the flow is solved again (at most :data:`MAX_RESOLVE` times).

Units: V, W, time in hours. The sub-step's figures (bus voltages, converter outputs, loads,
line losses, the packs' own losses) are the :class:`NetworkOutput`; with ``commit`` (the
advance, not the truth's look ahead) they are also counted (:meth:`NetworkRun.summary`) and a
bus leaving the stated limits is a ``bus_voltage`` event at its onset and its end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bus_sim.plant.loads import LoadSet
from bus_sim.plant.models.output import PlantOutput
from bus_sim.plant.network.droop import LoadLaw
from bus_sim.plant.network.flow import FlowResult, PowerFlow
from dbc.errors import BessHilError

#: Flow solves per sub-step at most (one, and one per new battery limit).
MAX_RESOLVE = 8
#: A battery delivering less than its converter's flow share by more than this (relative,
#: of max(|P_i|, 1 W)) bounds the converter at what it delivers.
SHORT_REL = 1e-9
#: Event kind of a bus voltage outside the stated limits.
BUS_VOLTAGE = "bus_voltage"


@dataclass
class NetworkOutput(PlantOutput):
    """A plant sub-step on the network: the model's output and, per bus, ``v_bus`` (V),
    ``p_ref_w`` (the converter's reference P*_i), ``p_out_w`` (what it delivers into the
    bus), ``p_load_w`` (the local load), per line ``p_loss_w`` (W); ``p_loss_batt_w``: each
    pack's own losses (R0, RC; W) for a physical plant, else None."""

    v_bus: np.ndarray | None = None
    p_ref_w: np.ndarray | None = None
    p_out_w: np.ndarray | None = None
    p_load_w: np.ndarray | None = None
    p_loss_w: np.ndarray | None = None
    p_loss_batt_w: np.ndarray | None = None

    def fields(self) -> dict[str, np.ndarray]:
        """The ``/sim/truth`` fields of the network (bus_sim/logs/runlog.py)."""
        out = {"v_bus": self.v_bus, "p_ref_w": self.p_ref_w, "p_out_w": self.p_out_w,
               "p_load_w": self.p_load_w, "p_loss_w": self.p_loss_w}  # fmt: skip
        if self.p_loss_batt_w is not None:
            out["p_loss_batt_w"] = self.p_loss_batt_w
        return {k: v for k, v in out.items() if v is not None}


class _Stats:
    """Running figures of the committed sub-steps (see :meth:`NetworkRun.summary`)."""

    def __init__(self) -> None:
        self.substeps = 0
        self.v_low = (np.inf, None, 0.0)  # (V, node, t_h)
        self.v_high = (-np.inf, None, 0.0)
        self.out_onsets = 0
        self.out_bus_substeps = 0
        self.energy_h = 0.0  # hours summed
        self.e_load = self.e_line = self.e_batt = self.e_out = self.e_ref = 0.0  # Wh
        self.max_line = self.max_batt = 0.0  # W
        self.max_balance = 0.0  # |sum out - sum load - sum loss| / max(sum |load|, 1 W)
        self.max_net = 0.0  # max |sum p_out - sum p_load|, W
        self.max_net_pu = 0.0  # the same in 1/h (each bus's power over its base)
        self.max_droop = 0.0  # max |sum p_out - sum p_ref|, W
        self.iterations = 0
        self.max_iterations = 0
        self.factorisations = 0
        self.resolves = 0
        self.unconverged = 0


class NetworkRun:
    """The network of ``scenario`` (its ``network``) around the plant ``model``; ``rating``:
    the converters' ratings (1/h); ``emit(kind, node, **detail)``: log an event."""

    def __init__(self, scenario: Any, model: Any, rating: np.ndarray, emit: Any) -> None:
        spec = scenario.network
        for fn in ("reference",):
            if not callable(getattr(model, fn, None)):
                raise BessHilError(
                    f"{scenario.source}: [network]: the {scenario.plant.model} plant model has "
                    f"no {fn}(t, x, u, params) (its converter's set-point), which a network needs"
                )
        self.model = model
        self.spec = spec
        self.ids = list(spec.node_ids)
        pos = {nid: i for i, nid in enumerate(self.ids)}
        self.n = n = len(self.ids)
        self.base = np.array([b.base_w for b in spec.buses], dtype=float)  # W per 1/h
        self.rating_w = np.asarray(rating, dtype=float) * self.base
        self.inv_m_all = 1.0 / np.array([b.m_v_per_w for b in spec.buses], dtype=float)  # W/V
        lines = [(pos[ln.a], pos[ln.b], ln.r_ohm) for ln in spec.lines]
        self.flow = PowerFlow(n, lines, spec.v_nom)
        self.law = LoadLaw([b.load for b in spec.buses], spec.v_nom, spec.v_load_min)
        self.profiles = LoadSet(scenario.nodes)
        self.a1, self.a2 = float(scenario.a1), float(scenario.a2)
        self.alive = np.ones(n, dtype=bool)
        self.v = np.full(self.flow.n_g, float(spec.v_nom))  # group voltages, last committed
        self.loss = getattr(model, "pack_loss", None)
        self.emit = emit
        self.stats = _Stats()
        self._low = np.zeros(n, dtype=bool)
        self._high = np.zeros(n, dtype=bool)

    # ------------------------------------------------------------------ the sub-step
    def step(
        self, t: float, x: np.ndarray, u: np.ndarray, p: Any, commit: bool = True
    ) -> tuple[np.ndarray, NetworkOutput]:
        """One plant sub-step on the network from ``x`` with set-points ``u`` (1/h) held
        (module docstring); ``commit`` False: a look ahead that changes nothing."""
        model, base, alive = self.model, self.base, self.alive
        p_ref = np.asarray(model.reference(t, x, u, p), dtype=float) * base
        soc = x[:, 0]
        hi = np.where(alive & (soc > self.a2), self.rating_w, 0.0)
        lo = np.where(alive & (soc < self.a1), -self.rating_w, 0.0)
        inv_m = np.where(alive, self.inv_m_all, 0.0)
        p0 = np.where(alive, self.profiles(t) * base, 0.0)
        v0 = self.v
        limits: dict[str, np.ndarray] = {}
        res: FlowResult | None = None
        resolves = 0
        for _ in range(MAX_RESOLVE):
            res = self.flow.solve(p_ref, inv_m, lo, hi, p0, self.law, v0, commit)
            x_new, out = model.step(t, x, u, p, supply=res.p_out / base)
            for reason, mask in out.limits.items():
                was = limits.get(reason)
                limits[reason] = mask if was is None else was | mask
            got = np.asarray(out.delivered, dtype=float) * base
            short = np.abs(got - res.p_out) > SHORT_REL * np.maximum(np.abs(res.p_out), 1.0)
            if not short.any():
                break
            resolves += 1
            hi = np.where(short & (got < res.p_out), got, hi)
            lo = np.minimum(np.where(short & (got > res.p_out), got, lo), hi)
            v0 = res.v
        assert res is not None
        out.limits = limits
        batt = None if self.loss is None else np.asarray(self.loss(t, x, out, p), dtype=float)
        net = NetworkOutput(
            soc=out.soc, delivered=out.delivered, limits=limits, voltage=out.voltage,
            ocv=out.ocv, current=out.current, v_bus=res.v_bus, p_ref_w=p_ref,
            p_out_w=res.p_out, p_load_w=res.p_load, p_loss_w=res.p_loss, p_loss_batt_w=batt,
        )  # fmt: skip
        if commit:
            self.v = res.v
            self._record(t, p, res, net, resolves)
        return x_new, net

    def output(self, t: float, x: np.ndarray, u: np.ndarray, p: Any) -> NetworkOutput:
        """What the network does over the sub-step from ``x`` (changes nothing)."""
        return self.step(t, x, u, p, commit=False)[1]

    def measured(self, t: float) -> np.ndarray:
        """What each node's load sensor reads at ``t`` (1/h): its bus's load at the bus
        voltage of the last sub-step (a constant-power load above v_load_min: its profile)."""
        d = self.profiles(t)
        v_bus = self.v[self.flow.group] if self.flow.tied else self.v
        if self.law.all_power and float(v_bus.min()) >= self.law.v_low:
            return d
        return d * self.law.factor(v_bus)

    # ------------------------------------------------------------------ the counts
    def _record(self, t: float, p: Any, res: FlowResult, net: NetworkOutput, resolves: int) -> None:
        s = self.stats
        h = float(getattr(p, "h_h", 0.0)) or 0.0
        s.substeps += 1
        s.iterations += res.iterations
        s.max_iterations = max(s.max_iterations, res.iterations)
        s.factorisations += res.factorisations
        s.resolves += resolves
        s.unconverged += 0 if res.converged else 1
        out, load = res.p_out, res.p_load
        assert net.p_ref_w is not None
        batt = 0.0 if net.p_loss_batt_w is None else float(net.p_loss_batt_w.sum())
        loss, sum_out, sum_load, sum_ref, abs_load, net_pu = (
            float(x) for x in (res.p_loss.sum(), out.sum(), load.sum(), net.p_ref_w.sum(),
                               np.abs(load).sum(), ((out - load) / self.base).sum())
        )  # fmt: skip
        s.energy_h += h
        s.e_load += sum_load * h
        s.e_line += loss * h
        s.e_batt += batt * h
        s.e_out += sum_out * h
        s.e_ref += sum_ref * h
        s.max_line = max(s.max_line, loss)
        s.max_batt = max(s.max_batt, batt)
        s.max_balance = max(s.max_balance, abs(sum_out - sum_load - loss) / max(abs_load, 1.0))
        s.max_net = max(s.max_net, abs(sum_out - sum_load))
        s.max_net_pu = max(s.max_net_pu, abs(net_pu))
        s.max_droop = max(s.max_droop, abs(sum_out - sum_ref))
        v = res.v_bus
        on = self.alive
        lo_v, hi_v = (v, v) if on.all() else (np.where(on, v, np.inf), np.where(on, v, -np.inf))
        k_lo, k_hi = int(np.argmin(lo_v)), int(np.argmax(hi_v))
        if on[k_lo] and v[k_lo] < s.v_low[0]:
            s.v_low = (float(v[k_lo]), self.ids[k_lo], t)
        if on[k_hi] and v[k_hi] > s.v_high[0]:
            s.v_high = (float(v[k_hi]), self.ids[k_hi], t)
        spec = self.spec
        if not (
            v[k_lo] < spec.v_min or v[k_hi] > spec.v_max or self._low.any() or self._high.any()
        ):
            return  # every bus within the limits, now and before
        for mask, prev, limit, bound in (
            (on & (v < spec.v_min), self._low, "v_min", spec.v_min),
            (on & (v > spec.v_max), self._high, "v_max", spec.v_max),
        ):
            s.out_bus_substeps += int(mask.sum())
            for i in np.flatnonzero(mask & ~prev):
                s.out_onsets += 1
                self.emit(BUS_VOLTAGE, self.ids[i], phase="start", limit=limit, limit_v=bound,
                          v_bus=float(v[i]), t_substep_h=t)  # fmt: skip
            for i in np.flatnonzero(prev & ~mask):
                self.emit(BUS_VOLTAGE, self.ids[i], phase="end", limit=limit, limit_v=bound,
                          v_bus=float(v[i]), t_substep_h=t)  # fmt: skip
            prev[:] = mask

    def summary(self) -> dict[str, Any]:
        """The run's network figures (the summary's network lines): voltages in V, powers in
        W, energies in Wh; ``mismatch_pu``: max |sum p_out - sum p_load| in 1/h."""
        s, spec = self.stats, self.spec
        return {
            "buses": self.n, "lines": len(spec.lines), "groups": self.flow.n_g,
            "v_nom": spec.v_nom, "v_min": spec.v_min, "v_max": spec.v_max,
            "v_low": list(s.v_low), "v_high": list(s.v_high),
            "out_onsets": s.out_onsets, "out_bus_substeps": s.out_bus_substeps,
            "substeps": s.substeps, "hours": s.energy_h,
            "e_load_wh": s.e_load, "e_line_wh": s.e_line, "e_batt_wh": s.e_batt,
            "e_out_wh": s.e_out, "e_ref_wh": s.e_ref,
            "max_line_w": s.max_line, "max_batt_w": s.max_batt,
            "max_balance": s.max_balance, "max_mismatch_w": s.max_net,
            "max_mismatch_pu": s.max_net_pu, "max_droop_w": s.max_droop,
            "physical": self.loss is not None,
            "iterations": s.iterations, "max_iterations": s.max_iterations,
            "factorisations": s.factorisations, "resolves": s.resolves,
            "unconverged": s.unconverged,
        }  # fmt: skip
