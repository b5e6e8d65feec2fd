"""hil_scenarios/node_params.py: what node N needs, resolved, is what the simulator builds.

For every shipped scenario and a few node ids (each estimator kind the scenario names), a node
built from the JSON dict alone (:func:`node_from_params`, which reads nothing but the dict) is
compared field by field with the node a run builds (``NodeGroup.from_scenario``, the in-process
and simulated-bus runs; ``NodeConfig.from_scenario`` in every other runner), and with SecOC the
key IDs with the node's endpoint of the run. A node written from docs/PROTOCOL.md with these
parameters reproduces the stock node's Est and Cmd bit for bit (:func:`test_a_node_written_from_the_contract_is_the_stock_node`).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from types import SimpleNamespace

import can
import pytest

from bms_node.group import NodeGroup
from bms_node.node import BmsNode, NodeConfig
from bms_node.soc_estimator import SocEstimatorConfig
from bms_node.trigger import Communication
from dbc.codec import get_codec
from hil_scenarios import SCENARIO_DIR
from hil_scenarios.loader import load_scenario
from hil_scenarios.node_params import FORMAT, node_params

SHIPPED = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _ids(scenario) -> list[int]:
    ids = scenario.node_ids
    return sorted({ids[0], ids[len(ids) // 2], ids[-1]})


def _kinds(scenario) -> list[str]:
    return [scenario.estimator.kind, *scenario.estimator.compare]


def _estimator_spec(p: dict) -> SimpleNamespace:
    """The estimator section as the node's factory reads it (bms_node/config.py), from the dict."""
    e = p["estimator"]
    kind = e["kind"]
    if kind == "ppc":
        gains = {
            ch: SimpleNamespace(
                k=e[ch]["k"],
                k_r=e[ch]["k_r"],
                rho0=e[ch]["rho0"],
                rho_inf=e[ch]["rho_inf"],
                lam=e[ch]["lambda"],
            )
            for ch in ("power", "soc")
        }
        return SimpleNamespace(kind=kind, on_escape=e["on_escape"], **gains)
    if kind == "linear":
        assert e["power"]["k"] == e["soc"]["k"]
        return SimpleNamespace(
            kind=kind,
            on_escape=e["on_escape"],
            linear_k=e["power"]["k"],
            power=SimpleNamespace(k_r=e["power"]["k_r"]),
            soc=SimpleNamespace(k_r=e["soc"]["k_r"]),
        )
    assert kind == "prescribed_time" and e["power"] == e["soc"]
    c = e["power"]
    pt = SimpleNamespace(
        alpha=c["alpha"], beta=c["beta"], t_p=c["t_p"], h=c["h"], mu_max=c["mu_max"],
        substeps=c["substeps"],
    )  # fmt: skip
    none = SimpleNamespace()  # bms_node.config reads the channel's gain set first
    return SimpleNamespace(
        kind=kind, on_escape=e["on_escape"], prescribed_time=pt, power=none, soc=none
    )


def node_from_params(p: dict) -> BmsNode:
    """A node built from the JSON dict only (no scenario)."""
    t, c, a = p["timing"], p["communication"], p["allocation"]
    assert p["estimator"]["power"]["substeps"] == p["estimator"]["soc"]["substeps"]
    cfg = NodeConfig(
        node_id=p["node_id"],
        neighbours=tuple(p["neighbours"]),
        estimator=_estimator_spec(p),
        kind=p["estimator"]["kind"],
        a1=a["a1"],
        a2=a["a2"],
        rating=a["rating"],
        substeps=p["estimator"]["power"]["substeps"],
        silence_ticks=t["silence_ticks"],
        heartbeat_ticks=t["heartbeat_ticks"],
        trim_f=p["security"]["resilient_f"],
        communication=Communication(c["est"], c["sigma"], c["max_silence"]),
        authenticated=p["security"]["profile"] != "off",
        period_ms=t["period_ms"],
        soc_estimator=_soc_estimator(p["soc_estimator"]),
    )
    return BmsNode(cfg)


def _soc_estimator(d: dict | None) -> SocEstimatorConfig | None:
    if d is None:
        return None
    return SocEstimatorConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _same_estimator(a, b) -> bool:
    # the sub-step count is compared resolved (BmsNode.sub_power / sub_soc)
    return type(a) is type(b) and replace(a, substeps=0) == replace(b, substeps=0)


@pytest.mark.parametrize("name", SHIPPED)
def test_a_node_from_the_params_is_the_node_the_run_builds(name):
    scenario = load_scenario(SCENARIO_DIR / f"{name}.toml")
    for kind in _kinds(scenario):
        group = NodeGroup.from_scenario(scenario, kind)  # what run / sim build
        for nid in _ids(scenario):
            params = node_params(scenario, nid, estimator=kind)
            assert params == json.loads(json.dumps(params, allow_nan=False))  # JSON-ready
            assert params["format"] == FORMAT
            mine, theirs = node_from_params(params), group.nodes[nid]
            assert theirs.config == NodeConfig.from_scenario(scenario, nid, kind)
            where = f"{name} node {nid} {kind}"
            assert _same_estimator(mine.est_power, theirs.est_power), where
            assert _same_estimator(mine.est_soc, theirs.est_soc), where
            for attr in ("sub_power", "sub_soc", "silence_limit", "reopen", "event", "kernel_key"):
                assert getattr(mine, attr) == getattr(theirs, attr), (where, attr)
            assert list(mine.neighbours) == list(theirs.neighbours) == params["neighbours"]
            assert mine.frame_ids == theirs.frame_ids and mine.listen_ids == theirs.listen_ids
            mc, tc = mine.config, theirs.config
            for f in ("node_id", "kind", "a1", "a2", "rating", "silence_ticks",
                      "heartbeat_ticks", "trim_f", "communication", "authenticated",
                      "period_ms", "soc_estimator"):  # fmt: skip
                assert getattr(mc, f) == getattr(tc, f), (where, f)
            # the frame ids of the dict are the node's own
            listen = params["frames"]["listen"]
            flat = {listen["Nmt"], listen["Sync"], listen["Meas"], *listen["Est"]}
            flat |= set(listen["Heartbeat"]) | ({listen["Sense"]} if "Sense" in listen else set())
            assert ("Sense" in listen) == (scenario.sensors is not None), where
            assert flat == theirs.frame_ids, where
            codec = get_codec()
            for k, fid in params["frames"]["send"].items():
                assert fid == codec.frame_id(k, nid)
            # the phase of Diag and Heartbeat: (tick + heartbeat_offset) % heartbeat_ticks == 0
            offset = params["communication"]["heartbeat_offset"]
            hb = params["timing"]["heartbeat_ticks"]
            for tick in (0, 3, 7, 10, 17):
                kinds = _answer_kinds(scenario, kind, nid, tick)
                due = (tick + offset) % hb == 0
                assert ("Diag" in kinds) == ("Heartbeat" in kinds) == due, (where, tick)
                assert kinds[-1] == "Cmd", (where, tick)  # Cmd is the last frame of a tick
            # rho0 is a number, never "auto"
            if kind == "ppc":
                for ch in ("power", "soc"):
                    assert isinstance(params["estimator"][ch]["rho0"], float)


def _answer_kinds(scenario, kind, nid, tick) -> list[str]:
    """The kinds a fresh stock node sends when its first Sync is ``tick`` (a Meas before it)."""
    node = BmsNode(NodeConfig.from_scenario(scenario, nid, kind))
    codec = node.codec
    node.on_frame(codec.encode("Meas", nid, {"SoC": 0.5, "Load": 0.05}, counter=tick))
    own = node.config.soc_estimator
    if own is not None:  # [sensors]: the node's SoC is its own, from its Sense frames
        volts = own.ocv_v[len(own.ocv_v) // 2]
        sense = {"PackVoltage": volts, "PackCurrent": 0.0}
        node.on_frame(codec.encode("Sense", nid, sense, counter=tick))
    sync = codec.encode("Sync", None, {"Tick": tick, "PeriodMs": node.config.period_ms})
    return [codec.parse_id(m.arbitration_id)[0] for m in node.on_frame(sync)]


def test_rho0_auto_is_resolved_over_the_whole_graph():
    """case1: rho0 = "auto" = 2 x the largest initial disagreement over the edges + rho_inf."""
    scenario = load_scenario(SCENARIO_DIR / "case1.toml")
    assert 'rho0 = "auto"' in scenario.text
    e0 = {n.id: n.soc0 for n in scenario.nodes}
    dis = max(abs(e0[a] - e0[b]) for a, b in scenario.edges)
    soc = node_params(scenario, 1)["estimator"]["soc"]
    assert soc["rho0"] == pytest.approx(2 * dis + soc["rho_inf"], rel=1e-12)
    # the same number at every node, though each node sees only its own initial values
    assert {node_params(scenario, n)["estimator"]["soc"]["rho0"] for n in scenario.node_ids} == {
        soc["rho0"]
    }


def test_a_random_graph_is_resolved():
    """kind = "random": the neighbours come from numpy's generator; the dict has them."""
    scenario = load_scenario(SCENARIO_DIR / "fleet127.toml")
    for nid in (1, 64, 127):
        assert node_params(scenario, nid)["neighbours"] == scenario.neighbours(nid)
    # symmetric: j is i's neighbour exactly when i is j's
    sets = {n: set(node_params(scenario, n)["neighbours"]) for n in (1, 2, 3, 64, 127)}
    for i, ni in sets.items():
        for j, nj in sets.items():
            assert (j in ni) == (i in nj)


def test_security_key_ids_are_those_of_the_run_and_never_keys():
    """The key IDs are the node's endpoint's in a run with simulation keys, and the keys derive
    as the module docstring (and docs/PROTOCOL.md) says; no key is in the dict."""
    import hashlib

    from bus_sim.core.secured import SecurityContext
    from dbc.secoc.cmac import Authenticator
    from dbc.secoc.keys import key_id

    scenario = load_scenario(SCENARIO_DIR / "case1_attack.toml")
    ctx = SecurityContext.for_run(scenario)
    for nid in scenario.node_ids:
        sec = node_params(scenario, nid)["security"]
        ep = ctx.endpoint(nid)
        assert sec["profile"] == ep.profile == "classic"
        assert sec["simulation_key_ids"] == ep.keys.ids()
        assert set(sec["keys"]) == set(ep.keys.ids())
        assert sec["simulation_epoch"] == ctx.epoch
        text = json.dumps(sec)
        seed_key = hashlib.sha256(str(sec["simulation_seed"]).encode()).digest()[:16]
        for name in sec["keys"]:
            key = Authenticator(seed_key).mac(f"bess-hil simulation key {name}".encode())
            assert key_id(name, key) == sec["simulation_key_ids"][name]
            assert key.hex()[:12] not in text  # the key itself is nowhere in the dict
    plain = node_params(load_scenario(SCENARIO_DIR / "case1.toml"), 2)["security"]
    assert plain == {"profile": "off", "resilient_f": 0}


def test_an_unknown_node_is_a_value_error():
    scenario = load_scenario(SCENARIO_DIR / "case1.toml")
    with pytest.raises(
        ValueError, match=r"node 9 is not a node of .*case1.toml \(nodes 1, 2, 3, 4\)"
    ):
        node_params(scenario, 9)


# ---------------------------------------------------------------------- an independent node
def _rho(c: dict, t: float) -> float:
    return (c["rho0"] - c["rho_inf"]) * math.exp(-c["lambda"] * max(t - c["t0_h"], 0.0)) + c[
        "rho_inf"
    ]


def _coupling(c: dict, diff: float, rho: float, sat: float) -> float:
    xi = max(-sat, min(sat, diff / rho))
    return (c["k"] / rho) * math.atanh(xi) / (1.0 - xi * xi)


class ContractNode:
    """A periodic PPC node written from docs/PROTOCOL.md section 6 and node_params only (pure
    Python, no bms_node code): own x(t_{k-1}) and the neighbours' Est(k-1) held, explicit Euler
    in ``substeps`` sub-steps, rho at each sub-step's start, xhat = z + x(t_k)."""

    def __init__(self, p: dict) -> None:
        self.p = p
        self.z = {"power": p["initial"]["z_power"], "soc": p["initial"]["z_soc"]}
        self.x_prev: dict | None = None
        self.last_tick: int | None = None

    def step(self, tick: int, meas: dict, est_prev: dict[int, dict]) -> tuple[dict, float, int]:
        p, e = self.p, self.p["estimator"]
        x_now = {"power": meas["Load"], "soc": meas["SoC"]}
        if self.last_tick is not None:
            period_h = p["timing"]["period_ms"] / 3.6e6
            for ch, sig in (("power", "PowerEstimate"), ("soc", "SocEstimate")):
                c = e[ch]
                n = c["substeps"]
                dt = (tick - self.last_tick) * period_h
                h, t, z = dt / n, self.last_tick * period_h, self.z[ch]
                for _ in range(n):
                    rho = _rho(c, t)
                    own = z + self.x_prev[ch]
                    total = 0.0
                    for j in p["neighbours"]:  # ascending id
                        total += _coupling(c, own - est_prev[j][sig], rho, e["xi_saturation"])
                    z = z + h * (-c["k_r"] * z - total)
                    t += h
                self.z[ch] = z
        self.x_prev, self.last_tick = x_now, tick
        phat, ehat = self.z["power"] + x_now["power"], self.z["soc"] + x_now["soc"]
        a = p["allocation"]
        soc = x_now["soc"]
        if phat > 0:
            head, avg = soc - a["a2"], max(ehat - a["a2"], a["denominator_guard"])
        else:
            head, avg = a["a1"] - soc, max(a["a1"] - ehat, a["denominator_guard"])
        power = phat * head / avg if head > 0 else 0.0
        power = min(max(power, -a["rating"]), a["rating"])
        mode = 1 if power > 0 else 2 if power < 0 else 0
        return {"PowerEstimate": phat, "SocEstimate": ehat}, power, mode


def test_a_node_written_from_the_contract_is_the_stock_node():
    """Case 1's four stock nodes on synthetic measurements for 40 ticks; node 2 written from
    the contract and its parameters sends the same Est and Cmd values, frame for frame."""
    scenario = load_scenario(SCENARIO_DIR / "case1.toml")
    group = NodeGroup.from_scenario(scenario)
    codec = get_codec()
    nid = 2
    params = node_params(scenario, nid)
    mine = ContractNode(params)
    period = params["timing"]["period_ms"]
    est_prev: dict[int, dict] = {}
    for tick in range(40):
        out: list[can.Message] = []
        meas = {}
        for n in scenario.nodes:
            meas[n.id] = {
                "SoC": round(n.soc0 - 2e-4 * tick * (1 + n.id / 10), 5),
                "Load": round(0.05 + 0.005 * n.id + 0.003 * math.sin(0.3 * tick + n.id), 5),
            }
            out += group.on_frame(codec.encode("Meas", n.id, meas[n.id], counter=tick))
        out += group.on_frame(codec.encode("Sync", None, {"Tick": tick, "PeriodMs": period}))
        decoded = [codec.decode(m) for m in out]
        est_now = {d.node_id: d.signals for d in decoded if d.kind == "Est"}
        cmd = next(d for d in decoded if d.kind == "Cmd" and d.node_id == nid)
        for m in out:  # the Est frames reach the neighbours after the Sync (the next tick's)
            group.on_frame(m)
        own = meas[nid]
        meas_in = codec.decode(codec.encode("Meas", nid, own, counter=tick)).signals
        est, power, mode = mine.step(tick, meas_in, est_prev)
        sent = codec.decode(codec.encode("Est", nid, est)).signals
        assert sent == est_now[nid], tick
        assert cmd.signals["Mode"] == mode
        want = codec.decode(
            codec.encode("Cmd", nid, {"PowerSetpoint": power, "Mode": mode})
        ).signals
        assert want["PowerSetpoint"] == cmd.signals["PowerSetpoint"], tick
        est_prev = est_now
    assert not group.nodes[nid].violations
