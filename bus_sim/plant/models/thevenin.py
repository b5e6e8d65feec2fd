"""The Thevenin plant: an equivalent-circuit battery pack behind a converter, per BESS.

Parameters: :class:`hil_scenarios.plant_thevenin.TheveninParams` (per cell; the scenario layer
checks them). The pack of n_s cells in series and n_p strings in parallel has

    Q = n_p Q_cell [Ah],  OCV = n_s OCV_cell(E) [V],  R = R_cell(E) n_s / n_p [Ohm],
    C = C_cell(E) n_p / n_s [F] (each RC time constant R C that of the cell),

current and voltage limits n_p i_max and n_s v_min, n_s v_max. The link to the paper's units:
a fixed nominal voltage V_nom per BESS, so that the converter turns the proportional set-point
P [1/h] into P~ [W] = P [1/h] x Q [Ah] x V_nom [V] at the pack terminals, and the SoC follows
dE/dt [1/h] = -I [A] / Q [Ah] (x eta_charge when I < 0, charging). RC time constants are in
seconds, the engine's steps in hours: a sub-step of h_s seconds is h_s / 3600 h.

State x per BESS (columns): E (SoC), v_1, v_2 (the RC branches' voltages, V; v_2 = 0 with one
branch) and p (the converter's output, 1/h). Input u: the set-point, 1/h (clamped to the
converter's rating by the engine). One sub-step of h_s seconds (the model's own sub-step
count per tick, ``[plant] substeps``, default 10: 1 s at Case 1's 10 s period), all held
over the sub-step (zero-order hold):

1. converter: p <- u + (p - u) exp(-h_s / tau), the exact step of the first-order lag
   (tau = 0: p = u), then |p - p_old| <= ramp h_s / (Q V_nom) (ramp in W/s);
2. current from P~ = p Q V_nom with E_v = OCV(E) - v_1 - v_2 and R0 = R0(E): the root of
   R0 I^2 - E_v I + P~ = 0 that stays exact at R0 = 0,
   I = 2 P~ / (E_v + sqrt(E_v^2 - 4 R0 P~));
3. limits (the plant derates, ``limits`` of :class:`~bus_sim.plant.models.output.PlantOutput`):
   no root (E_v^2 < 4 R0 P~: P~ above the pack's maximum power E_v^2 / (4 R0); it delivers
   that maximum, I = E_v / (2 R0)), ``i_max``, ``v_min`` (discharge: I such that
   V = E_v - R0 I = v_min, at most the request, at least 0), ``v_max`` (charge, likewise), and
   the converter's SoC cut-offs ``a2`` / ``a1`` as the ideal plant's (a discharge that would
   cross a2 ends at a2, the current reduced to what gets it there), SoC kept in [0, 1];
4. E <- E - I eta h / Q, and each RC branch by its exact zero-order-hold step with I held,
   v_k <- v_k a_k + R_k (1 - a_k) I, a_k = exp(-h_s / (R_k C_k)) (R_k C_k = 0: v_k = R_k I).

The terminal voltage is V = E_v - R0 I, below E_v while discharging and above it while
charging. With R0 = R_k = 0, OCV flat at V_nom, eta_charge = 1 and no converter lag or ramp,
I = P Q and dE/dt = -P: the ideal plant (tests/test_plant_thevenin.py shows the truth equal).
Not modelled: temperature dynamics (the temperature is fixed, the tables hold it), current
dependence of the resistances, hysteresis, self-discharge, converter losses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus_sim.plant.models.output import PlantOutput
from hil_scenarios.plant_thevenin import DECLARATION, SocTable, TheveninParams

#: What the scenario loader knows of this model (the ``bess_hil.plant`` entry point's object).
declaration = DECLARATION

#: Columns of the state.
SOC, V1, V2, P = 0, 1, 2, 3
NX = 4


class Tables:
    """Functions of SoC, one per BESS, evaluated at every BESS's SoC at once (linear between
    the points, held beyond the ends) and scaled by ``scale`` per BESS."""

    def __init__(self, tables: Sequence[SocTable], scale: np.ndarray) -> None:
        first = tables[0]
        self.shared = all(t == first for t in tables)
        if self.shared:
            self.grid = np.asarray(first.soc if len(first.soc) > 1 else (0.0, 1.0), dtype=float)
            vals = first.values if len(first.values) > 1 else first.values * 2
            self.values = np.asarray(vals, dtype=float)  # (m,)
            self.scale = np.asarray(scale, dtype=float)
            self.constant = len(first.soc) == 1
            return
        self.constant = False
        grid = sorted({s for t in tables for s in t.soc} | {0.0, 1.0})
        self.grid = np.asarray(grid, dtype=float)
        rows = [
            np.interp(self.grid, t.soc, t.values) if len(t.soc) > 1 else np.full(len(grid), t.values[0])
            for t in tables
        ]  # fmt: skip
        self.values = np.asarray(rows, dtype=float) * np.asarray(scale, dtype=float)[:, None]
        self.rows = np.arange(len(tables))
        self.scale = np.ones(len(tables))

    def __call__(self, soc: np.ndarray) -> np.ndarray:
        if self.shared:
            if self.constant:
                return self.values[0] * self.scale
            return np.interp(soc, self.grid, self.values) * self.scale
        g = self.grid
        k = np.clip(np.searchsorted(g, soc, side="right") - 1, 0, g.size - 2)
        w = np.clip((soc - g[k]) / (g[k + 1] - g[k]), 0.0, 1.0)
        v = self.values
        return v[self.rows, k] * (1.0 - w) + v[self.rows, k + 1] * w


@dataclass(frozen=True)
class Pack:
    """Every BESS's pack and converter as arrays (the ``params`` argument), for sub-steps of
    ``h_s`` seconds."""

    n: int
    substeps: int
    h_s: float
    a1: float
    a2: float
    q_ah: np.ndarray  # pack capacity Q, Ah
    energy_wh: np.ndarray  # Q x V_nom, Wh: W per unit of proportional power (1/h)
    eta_charge: np.ndarray
    v_min: np.ndarray  # pack, V
    v_max: np.ndarray
    i_max: np.ndarray  # pack, A
    ocv: Tables  # pack, V
    r0: Tables  # pack, Ohm
    rc_r: tuple[Tables, ...]  # per branch, pack Ohm
    rc_c: tuple[Tables, ...]  # per branch, pack F
    tau_s: np.ndarray  # the converter's time constant, s (0: no lag)
    ramp_w: np.ndarray  # its ramp limit, W/s (inf: none)
    lag: np.ndarray  # exp(-h_s / tau) of the converter (0: no lag)
    ramp: np.ndarray  # largest |dp| per sub-step, 1/h (inf: no ramp limit)
    has_ramp: np.ndarray
    any_ramp: bool
    inv_q: np.ndarray  # 1 / Q, SoC per A h (discharge)

    @property
    def h_h(self) -> float:
        return self.h_s / 3600.0


def _converter_steps(tau: np.ndarray, ramp_w: np.ndarray, energy: np.ndarray, h_s: float):
    """(lag, ramp per sub-step in 1/h, has_ramp) of the converters for sub-steps of h_s s."""
    lag = np.where(tau > 0, np.exp(-h_s / np.where(tau > 0, tau, 1.0)), 0.0)
    has_ramp = np.isfinite(ramp_w)
    ramp = np.where(has_ramp, ramp_w * h_s / energy, np.inf)
    return lag, ramp, has_ramp


def params(spec: Any, scenario: Any) -> Pack:
    """The packs of ``scenario`` (its ``plant.params``, one :class:`TheveninParams` per BESS)
    for the model's own sub-step: the tick period / ``substeps``."""
    cells: tuple[TheveninParams, ...] = tuple(spec.params)
    n_s = np.array([c.n_series for c in cells], dtype=float)
    n_p = np.array([c.n_parallel for c in cells], dtype=float)
    q = np.array([c.capacity_ah for c in cells]) * n_p
    energy = q * np.array([c.v_nom for c in cells])
    substeps = max(c.substeps for c in cells)
    h_s = float(scenario.timing.period_s) / substeps
    tau = np.array([c.converter.tau_s for c in cells], dtype=float)
    ramp_w = np.array([c.converter.ramp_w_per_s or np.inf for c in cells], dtype=float)
    lag, ramp, has_ramp = _converter_steps(tau, ramp_w, energy, h_s)
    branches = max(len(c.rc) for c in cells)
    zero = SocTable.constant(0.0)
    one = SocTable.constant(1.0)
    rc_r = tuple(
        Tables([c.rc[k].r if k < len(c.rc) else zero for c in cells], n_s / n_p)
        for k in range(branches)
    )
    rc_c = tuple(
        Tables([c.rc[k].c if k < len(c.rc) else one for c in cells], n_p / n_s)
        for k in range(branches)
    )
    return Pack(
        n=len(cells),
        substeps=substeps,
        h_s=h_s,
        a1=float(scenario.a1),
        a2=float(scenario.a2),
        q_ah=q,
        energy_wh=energy,
        eta_charge=np.array([c.eta_charge for c in cells]),
        v_min=n_s * np.array([c.v_min for c in cells]),
        v_max=n_s * np.array([c.v_max for c in cells]),
        i_max=n_p * np.array([c.i_max for c in cells]),
        ocv=Tables([c.ocv for c in cells], n_s),
        r0=Tables([c.r0 for c in cells], n_s / n_p),
        rc_r=rc_r,
        rc_c=rc_c,
        tau_s=tau,
        ramp_w=ramp_w,
        lag=lag,
        ramp=ramp,
        has_ramp=has_ramp,
        any_ramp=bool(has_ramp.any()),
        inv_q=1.0 / q,
    )


def with_step(p: Pack, h_h: float) -> Pack:
    """``p`` for sub-steps of ``h_h`` hours (a real-time tick of its measured length)."""
    h_s = h_h * 3600.0
    lag, ramp, _ = _converter_steps(p.tau_s, p.ramp_w, p.energy_wh, h_s)
    return dataclasses.replace(p, h_s=h_s, lag=lag, ramp=ramp)


def substeps(p: Pack) -> int:
    return p.substeps


def initial(p: Pack, soc0: np.ndarray) -> np.ndarray:
    """At rest: the RC branches discharged, the converter at zero."""
    x = np.zeros((p.n, NX))
    x[:, SOC] = soc0
    return x


def reference(t: float, x: np.ndarray, u: np.ndarray, p: Pack) -> np.ndarray:
    """Step 1 alone: the converter's own set-point over the sub-step from ``x`` with ``u``
    (1/h), lagged and ramp-limited (a DC network's droop follows it: bus_sim/plant/network/)."""
    target = np.asarray(u, dtype=float)
    out_p = target + (x[:, P] - target) * p.lag
    if p.any_ramp:
        moved = np.minimum(np.maximum(out_p - x[:, P], -p.ramp), p.ramp)
        out_p = np.where(p.has_ramp, x[:, P] + moved, out_p)
    return out_p


def step(
    t: float, x: np.ndarray, u: np.ndarray, p: Pack, supply: np.ndarray | None = None
) -> tuple[np.ndarray, PlantOutput]:
    """One sub-step (module docstring): the state after it and what the plant did over it.
    ``supply`` (1/h): what the converter delivers instead of its own set-point (a DC
    network's droop, bus_sim/plant/network/); the converter's state still follows the
    set-point."""
    soc = x[:, SOC]
    # 1. the converter
    out_p = reference(t, x, u, p)
    power_w = (out_p if supply is None else np.asarray(supply, dtype=float)) * p.energy_wh
    # 2. the current: the root exact at R0 = 0
    ocv = p.ocv(soc)
    e_v = ocv - x[:, V1] - x[:, V2]
    r0 = p.r0(soc)
    disc = e_v * e_v - 4.0 * r0 * power_w
    current = 2.0 * power_w / (e_v + np.sqrt(np.abs(disc)))
    no_root = disc < 0.0
    if no_root.any():  # the pack's maximum power: I = E_v / (2 R0) (R0 > 0 there)
        current = np.where(no_root, e_v / (2.0 * np.where(no_root, r0, 1.0)), current)
    # 3. the limits (rare: each computed where it binds)
    limit_i = np.abs(current) > p.i_max
    if limit_i.any():
        current = np.minimum(np.maximum(current, -p.i_max), p.i_max)
    low = (current > 0) & (e_v - r0 * current < p.v_min)
    if low.any():  # V = v_min: I = (E_v - v_min) / R0, within [0, I]; R0 = 0: no discharge
        safe = np.where(r0 > 0, r0, 1.0)
        at_min = np.where(r0 > 0, (e_v - p.v_min) / safe, 0.0)
        current = np.where(low, np.minimum(np.maximum(at_min, 0.0), current), current)
    high = (current < 0) & (e_v - r0 * current > p.v_max)
    if high.any():  # V = v_max on charge, likewise
        safe = np.where(r0 > 0, r0, 1.0)
        at_max = np.where(r0 > 0, (e_v - p.v_max) / safe, 0.0)
        current = np.where(high, np.maximum(np.minimum(at_max, 0.0), current), current)
    charging = current < 0
    gain = np.where(charging, p.eta_charge, 1.0) / p.q_ah if charging.any() else p.inv_q
    h_h = p.h_h
    free = soc - current * gain * h_h
    cut_a2 = (current > 0) & (free < p.a2)
    cut_a1 = charging & (free > p.a1)
    new = free
    if cut_a2.any() or cut_a1.any() or free.min() < 0.0 or free.max() > 1.0:
        new = np.where(cut_a2, np.minimum(soc, p.a2), free)
        new = np.where(cut_a1, np.maximum(soc, p.a1), new)
        new = np.minimum(np.maximum(new, 0.0), 1.0)
        cut = new != free  # the current that takes the SoC where it ends
        current = np.where(cut, (soc - new) / (gain * h_h), current)
    voltage = e_v - r0 * current
    # 4. the RC branches, exact zero-order hold (R_k C_k = 0: a_k = exp(-inf) = 0)
    x_new = np.empty_like(x)
    x_new[:, SOC] = new
    x_new[:, V2] = 0.0
    for k, (rt, ct) in enumerate(zip(p.rc_r, p.rc_c)):
        r_k = rt(soc)
        a_k = np.exp(-p.h_s / np.maximum(r_k * ct(soc), 1e-300))
        x_new[:, V1 + k] = x[:, V1 + k] * a_k + r_k * (1.0 - a_k) * current
    x_new[:, P] = out_p
    out = PlantOutput(
        soc=soc,
        delivered=voltage * current / p.energy_wh,
        limits={
            "a2": cut_a2,
            "a1": cut_a1,
            "no_root": no_root,
            "i_max": limit_i,
            "v_min": low,
            "v_max": high,
        },  # fmt: skip
        voltage=voltage,
        ocv=ocv,
        current=current,
    )
    return x_new, out


def pack_loss(t: float, x: np.ndarray, out: PlantOutput, p: Pack) -> np.ndarray:
    """The power dissipated in each pack over the sub-step from ``x`` whose output is
    ``out``, W: R0 I^2 in the series resistance and v_k^2 / R_k in each RC branch's
    resistor (its voltage at the sub-step's start)."""
    soc = x[:, SOC]
    current = out.current if out.current is not None else np.zeros(p.n)
    loss = p.r0(soc) * current * current
    for k, rt in enumerate(p.rc_r):
        r_k = rt(soc)
        v_k = x[:, V1 + k]
        loss = loss + np.where(r_k > 0, v_k * v_k / np.where(r_k > 0, r_k, 1.0), 0.0)
    return loss


def update(t: float, x: np.ndarray, u: np.ndarray, p: Pack) -> np.ndarray:
    """The state after one sub-step (python-control's ``updfcn``)."""
    return step(t, x, u, p)[0]


def output(t: float, x: np.ndarray, u: np.ndarray, p: Pack) -> PlantOutput:
    """What the plant does over the sub-step from ``x`` with ``u`` (``outfcn``)."""
    return step(t, x, u, p)[1]
