"""The numerical kernel: one path for a node, a batch of nodes and the reference runner.

* the physics did not change: the kernel against a plain-float transcription of the scheme
  (the node's former per-node integration) within 1e-12, per call and over the whole of Case 1;
* batch independence: the numpy ufuncs the kernel uses give an element the same bits whatever
  the array around it, so a batch of n equals n batches of one, bit for bit;
* the three paths agree bit for bit: the reference runner's fixed-step mode, separate
  BmsNodes and one NodeGroup, fed the reference's own values tick by tick.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bms_node.allocation import allocate
from bms_node.config import make_pair
from bms_node.estimators import (
    XI_REOPEN,
    XI_SATURATION,
    LinearEstimator,
    PPCEstimator,
    PrescribedTimeEstimator,
)
from bms_node.group import NodeGroup
from bms_node.kernel import integrate, step_times
from bms_node.node import BmsNode, NodeConfig
from bus_sim.plant.loads import LoadSet
from bus_sim.plant.soc import PlantParams, step_held
from bus_sim.reference.runner import simulate
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario

ESTIMATORS = [
    PPCEstimator(k=3e-3, k_r=5.0, rho0=0.1, rho_inf=0.005, lam=2.0),
    LinearEstimator(k=1.0, k_r=5.0),
    PrescribedTimeEstimator(alpha=1.0, beta=0.01, t_p=1.0, h=1.0, mu_max=20.0),
]


# --------------------------------------------------------------------- the plain-float oracle
def _coupling(est, t: float, diff: float, rho: float | None) -> float:
    if isinstance(est, PPCEstimator):
        rho = est.funnel(t) if rho is None else rho
        xi = min(max(diff / rho, -XI_SATURATION), XI_SATURATION)
        return (est.k / rho) * math.atanh(xi) / (1.0 - xi * xi)
    if isinstance(est, LinearEstimator):
        return est.k * diff
    sign = math.copysign(1.0, diff) if diff else 0.0
    return est.gain(t) * (est.alpha * diff + est.beta * sign)


def _oracle(est, t0, dt, z, x, nbr, substeps, widening=None):
    """One node, one channel, in plain floats: the scheme written out (and the node's former
    code path): zero-order hold, explicit Euler, funnel re-opened at t0."""
    h = dt / substeps
    worst = [0.0] * len(nbr)
    widen = widening is not None and est.has_funnel
    if widen:
        extra, t_open = widening
        base0 = est.funnel(t0)
        for i, other in enumerate(nbr):
            gap = abs(z + x - other)
            if gap >= base0 + extra[i] * math.exp(-est.lam * (t0 - t_open[i])):
                extra[i] = gap / XI_REOPEN - base0
                t_open[i] = t0
    t = t0
    for _ in range(substeps):
        xhat = z + x
        rho = est.funnel(t)
        total = 0.0
        for i, other in enumerate(nbr):
            diff = xhat - other
            worst[i] = max(worst[i], abs(diff) / rho)
            edge_rho = None
            if widen:
                edge_rho = rho + extra[i] * math.exp(-est.lam * (t - t_open[i]))
            total += _coupling(est, t, diff, edge_rho)
        z = z + h * (-est.k_r * z - total)
        t += h
    return z, worst


def _random_batch(rng, n, max_deg=6, t_spread=False):
    deg = rng.integers(0, max_deg + 1, n)
    owner = np.repeat(np.arange(n), deg)
    m = owner.size
    z = rng.uniform(-0.02, 0.02, (2, n))
    x = rng.uniform(0.04, 0.08, (2, n))
    nbr = (z + x)[:, owner] + rng.uniform(-0.05, 0.05, (2, m))
    last = rng.integers(0, 3, n) if t_spread else np.zeros(n, dtype=int)
    times = [step_times(400 + int(a), 401 + int(a) + int(b), 10_000.0) for a, b in zip(last, last)]
    t0 = np.array([a for a, _ in times])
    dt = np.array([b for _, b in times])
    extra = np.where(rng.random((2, m)) < 0.3, rng.uniform(0.0, 0.1, (2, m)), 0.0)
    t_open = np.full((2, m), 0.9)
    return owner, z, x, nbr, t0, dt, (extra, t_open)


@pytest.mark.parametrize("est", ESTIMATORS, ids=lambda e: e.kind)
def test_kernel_matches_the_plain_float_scheme(est):
    rng = np.random.default_rng(5)
    owner, z, x, nbr, t0, dt, (extra, t_open) = _random_batch(rng, 9, t_spread=True)
    widening = (extra.copy(), t_open.copy())
    res = integrate((est, est), (20, 20), t0, dt, z, x, nbr, owner, widening)
    for ch in range(2):
        for i in range(9):
            mine = owner == i
            w = (list(extra[ch][mine]), list(t_open[ch][mine]))
            z_i, worst_i = _oracle(
                est, t0[i], dt[i], z[ch, i], x[ch, i], list(nbr[ch][mine]), 20, w
            )
            assert res.z[ch, i] == pytest.approx(z_i, rel=1e-12, abs=1e-15)
            np.testing.assert_allclose(res.worst[ch][mine], worst_i, rtol=1e-12, atol=1e-15)
            if est.has_funnel:
                np.testing.assert_allclose(widening[0][ch][mine], w[0], rtol=1e-12)
                np.testing.assert_allclose(widening[1][ch][mine], w[1], rtol=0)


def test_kernel_escapes_are_bounded_counted_and_reopened():
    est = ESTIMATORS[0]
    t0, dt = step_times(100, 101, 10_000.0)
    rho = est.funnel(t0)
    # one node, neighbours at 0.5 rho (inside), 3 rho and 1e6 (outside the funnel)
    z = np.zeros((2, 1))
    nbr = np.array([[0.5 * rho, -3.0 * rho, 1e6]] * 2)
    owner = np.zeros(3, dtype=np.intp)
    saturated = integrate((est, est), (20, 20), [t0], [dt], z, z, nbr, owner)
    assert np.isfinite(saturated.z).all() and not saturated.nonfinite.any()
    assert saturated.escaped.tolist() == [[False, True, True]] * 2 and saturated.escapes == 4
    widening = (np.zeros((2, 3)), np.zeros((2, 3)))
    reopened = integrate((est, est), (20, 20), [t0], [dt], z, z, nbr, owner, widening)
    assert np.isfinite(reopened.z).all()
    assert reopened.escaped.tolist() == [[False, True, True]] * 2  # still reported
    # the escaped edges' funnels re-opened at t0 to |xi| = XI_REOPEN
    assert widening[0][0].tolist() == pytest.approx([0.0, 3 * rho / XI_REOPEN - rho, 1e6 / 0.9])
    assert widening[1][0].tolist() == [0.0, t0, t0]


# --------------------------------------------------------------------- batch independence
@pytest.mark.parametrize("ufunc", [np.arctanh, np.exp, np.sign, np.abs], ids=lambda f: f.__name__)
def test_ufuncs_give_an_element_the_same_bits_in_any_array(ufunc):
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.999, 0.999, 4099) if ufunc is np.arctanh else rng.uniform(-60, 3, 4099)
    full = ufunc(x)
    for size in (1, 2, 3, 7, 8, 9, 17, 63):
        for offset in (0, 1, 5, 13):
            part = x[offset : offset + size]
            assert (ufunc(part.copy()) == full[offset : offset + size]).all()
    assert (ufunc(x[::3]) == full[::3]).all()
    assert all(ufunc(np.array([v]))[0] == f for v, f in zip(x[:500], full[:500]))


@pytest.mark.parametrize("est", ESTIMATORS, ids=lambda e: e.kind)
def test_a_batch_equals_its_nodes_one_by_one_bit_for_bit(est):
    rng = np.random.default_rng(11)
    owner, z, x, nbr, t0, dt, (extra, t_open) = _random_batch(rng, 40, t_spread=True)
    wide = (extra.copy(), t_open.copy())
    batch = integrate((est, est), (20, 20), t0, dt, z, x, nbr, owner, wide)
    for i in range(40):
        mine = owner == i
        w = (extra[:, mine].copy(), t_open[:, mine].copy())
        one = integrate(
            (est, est),
            (20, 20),
            t0[i : i + 1],
            dt[i : i + 1],
            z[:, i : i + 1],
            x[:, i : i + 1],
            nbr[:, mine],
            np.zeros(mine.sum(), dtype=np.intp),
            w,
        )
        assert one.z[:, 0].tolist() == batch.z[:, i].tolist()
        assert one.worst.tolist() == batch.worst[:, mine].tolist()
        assert w[0].tolist() == wide[0][:, mine].tolist()
        assert w[1].tolist() == wide[1][:, mine].tolist()
    # channels with different sub-step counts take one pass each, with the same bits
    mixed = integrate((est, est), (20, 7), t0, dt, z, x, nbr, owner, None)
    seven = integrate((est,), (7,), t0, dt, z[1:], x[1:], nbr[1:], owner, None)
    assert mixed.z[1].tolist() == seven.z[0].tolist()


# --------------------------------------------------------------------- the physics over Case 1
def _oracle_case1(scenario):
    """Case 1 fixed-step, each node with the plain-float oracle (old neighbour order)."""
    est_p, est_e = make_pair(scenario.estimator)
    ids = scenario.node_ids
    n, dt = scenario.n, scenario.timing.period_h
    nbrs = {i: [ids.index(j) for j in scenario.neighbours(nid)] for i, nid in enumerate(ids)}
    loads = LoadSet(scenario.nodes)
    rating = np.array([node.rating for node in scenario.nodes])
    soc = np.array([node.soc0 for node in scenario.nodes], dtype=float)
    z = np.zeros((2, n))
    x_prev = np.zeros((2, n))
    sent = np.zeros((2, n))
    widen = {(ch, i): ([0.0] * len(nbrs[i]), [0.0] * len(nbrs[i])) for ch in (0, 1) for i in nbrs}
    phat_out, ehat_out = [], []
    for k in range(scenario.timing.n_ticks + 1):
        load = loads(k * dt)
        if k > 0:
            t0 = (k - 1) * dt
            new = z.copy()
            for ch, est in ((0, est_p), (1, est_e)):
                for i in range(n):
                    other = [float(sent[ch, j]) for j in nbrs[i]]
                    new[ch, i], _ = _oracle(
                        est, t0, dt, z[ch, i], x_prev[ch, i], other, 20, widen[(ch, i)]
                    )
            z = new
        phat, ehat = z[0] + load, z[1] + soc
        power = allocate(phat, ehat, soc, scenario.a1, scenario.a2, rating)
        phat_out.append(phat)
        ehat_out.append(ehat)
        sent = np.stack([phat, ehat])
        x_prev = np.stack([load, soc])
        soc = step_held(soc, power, dt, PlantParams())
    return np.array(phat_out), np.array(ehat_out)


def test_case1_on_the_kernel_matches_the_plain_float_scheme():
    scenario = load_scenario(shipped("case1"))
    trace = simulate(scenario, "fixed")
    phat, ehat = _oracle_case1(scenario)
    assert np.abs(trace.phat - phat).max() <= 1e-12
    assert np.abs(trace.ehat - ehat).max() <= 1e-12


# --------------------------------------------------------------------- the three paths agree
def _shortened(name: str, hours: float, **changes: str):
    """A shipped case cut to ``hours``, with text replacements (old -> new)."""
    text = shipped(name).read_text().replace("duration_h = 10.0", f"duration_h = {hours}")
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new, 1)
    return loads_scenario(text, source=f"{name}.toml", name=f"{name}_{hours}h")


def _reversed_nodes(name: str, hours: float):
    """A shipped case with its [[nodes]] listed in reverse id order (ids no longer ascending
    with the position: the summation order is by neighbour id, not by position)."""
    head, *nodes = shipped(name).read_text().split("[[nodes]]")
    text = head + "".join("[[nodes]]" + block.rstrip() + "\n\n" for block in reversed(nodes))
    text = text.replace("duration_h = 10.0", f"duration_h = {hours}")
    scenario = loads_scenario(text, source=f"{name}.toml", name=f"{name}_reversed")
    assert scenario.node_ids == sorted(scenario.node_ids, reverse=True)
    return scenario


# each case cut to the hours that hold what it tests (the tick cost is the nodes')
SCENARIOS = {
    "case4-reversed-ids": lambda: (_reversed_nodes("case4", 0.5), None),
    "case1": lambda: (_shortened("case1", 2.0), None),
    # node 3 lost at 1 h: its neighbours drop it after 3 silent ticks
    "case3-node-loss": lambda: (_shortened("case3", 1.5, **{"t_h = 5.0": "t_h = 1.0"}), None),
    "case2-linear": lambda: (_shortened("case2", 1.0), "linear"),
    "case2-prescribed": lambda: (_shortened("case2", 1.5), "prescribed_time"),
    # node 1's load steps 1.8 x at 1 h: funnel escapes, re-opened funnels
    "escape-reopen": lambda: (
        _shortened(
            "case1",
            2.0,
            **{
                'load = { kind = "sine", offset = 0.06, amplitude = 0.01, omega = 1.0, '
                "phase = 0.0 }": 'load = { kind = "steps", times = [0.0, 1.0], '
                "values = [0.06, 0.168] }"
            },
        ),
        None,
    ),
}


@pytest.mark.parametrize("name", SCENARIOS)
def test_reference_nodes_and_group_agree_bit_for_bit(name):
    """Each node is handed the reference runner's own values (its measurement and its live
    neighbours' estimates of the previous tick) and stepped; its estimates and set-point equal
    the reference's to the last bit, alone (BmsNode) and in a NodeGroup."""
    scenario, kind = SCENARIOS[name]()
    ref = simulate(scenario, "fixed", kind)
    period_ms = scenario.timing.period_s * 1000.0
    ids = scenario.node_ids
    pos = {nid: i for i, nid in enumerate(ids)}
    singles = {nid: BmsNode(NodeConfig.from_scenario(scenario, nid, kind)) for nid in ids}
    group = NodeGroup.from_scenario(scenario, kind)
    escapes = 0
    for k in range(ref.t.size):
        live = [nid for nid in ids if ref.alive[k, pos[nid]]]
        for nodes in (singles, group.nodes):
            for nid in live:
                node, i = nodes[nid], pos[nid]
                node.soc, node.load = float(ref.soc[k, i]), float(ref.load[k, i])
                for j, nb in node.neighbours.items():
                    if k > 0 and ref.alive[k - 1, pos[j]]:  # j sent at tick k - 1
                        nb.power = float(ref.phat[k - 1, pos[j]])
                        nb.soc = float(ref.ehat[k - 1, pos[j]])
                        nb.tick = k - 1
        for nid in live:
            singles[nid].step(k, period_ms)
        group.step(k, period_ms, to=live)
        for nid in live:
            i = pos[nid]
            expected = (ref.phat[k, i], ref.ehat[k, i], ref.power[k, i])
            for node in (singles[nid], group.nodes[nid]):
                assert (node.phat, node.ehat, node.power) == expected, (name, k, nid)
    for nid in ids:
        assert singles[nid].violations == group.nodes[nid].violations
        assert singles[nid].neighbour_drops == group.nodes[nid].neighbour_drops
        escapes += len(singles[nid].violations)
    if name == "escape-reopen":
        assert escapes and len(ref.violations) > 0
    if name == "case3-node-loss":
        assert sum(n.neighbour_drops for n in singles.values()) == 2  # node 3's two neighbours


def test_kernel_never_returns_a_non_finite_z():
    """An overflowing coupling (a linear gain of 1e300) gives inf/NaN inside the kernel: the
    previous z is kept and the lane flagged; the other lanes are untouched."""
    est = LinearEstimator(k=1e300, k_r=5.0)
    owner = np.array([0], dtype=np.intp)
    z = np.array([[0.01, 0.02]])
    with np.errstate(over="ignore", invalid="ignore"):
        res = integrate((est,), (20,), [0.0, 0.0], [1.0, 1.0], z, [[0.0, 0.0]], [[1e300]], owner)
    assert res.nonfinite.tolist() == [[True, False]]
    assert res.z[0, 0] == 0.01 and np.isfinite(res.z).all()
    assert res.z[0, 1] == pytest.approx(0.02 * (1 - 5.0 / 20) ** 20)
