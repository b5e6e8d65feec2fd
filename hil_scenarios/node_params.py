"""What node N of a scenario needs to know, resolved: :func:`node_params`, JSON-ready.

A node written by a third party (docs/PROTOCOL.md) cannot derive all of its parameters from
the scenario file alone: ``rho0 = "auto"`` is a maximum over every edge of the graph (every
node's initial values), and ``[graph] kind = "random"`` edges come from numpy's generator. The
loader resolves both; :func:`node_params` reads the loaded :class:`hil_scenarios.model.Scenario`
(public fields only) and :mod:`bms_node.config` (which estimator a kind is, its sub-steps) and
returns everything node N runs with: numbers, never ``"auto"``; frame ids as integers; key IDs,
never keys. ``bess-hil node --node-id N SCENARIO --print-config`` prints it.
``tests/test_node_params.py`` checks, for every shipped scenario, that a node built from this
dict is the node the simulator builds (:meth:`bms_node.node.NodeConfig.from_scenario`).

Format (:data:`FORMAT`, the ``format`` key; a change of meaning increments it)::

    format            1
    scenario          name and source path of the scenario
    node_id, node_ids this node and every node of the run (ascending)
    neighbours        the node's neighbours, ascending (the order of its coupling sum)
    estimator         kind, on_escape, the two channels (power, soc) with the gains of the
                      estimator the node runs and its sub-steps per tick; ppc: k, k_r, rho0
                      (resolved), rho_inf, lambda, t0_h (the funnel starts at t = 0, tick 0);
                      linear: k, k_r; prescribed_time: alpha, beta, t_p, h, mu_max, k_r = 0;
                      xi_saturation, xi_reopen (the node's bounded coupling and re-opening)
    timing            period_s, period_ms (what Sync carries), period_h, n_ticks (the run's
                      last tick), silence_ticks, heartbeat_ticks, liveness_ticks (a neighbour
                      silent this long is dropped), max_counter_step (receivers' alive rule)
    allocation        a1, a2, rating (1/h), denominator_guard
    initial           z of both channels at boot (0) and the node's own soc0 (what its first
                      Meas carries at tick 0); the funnel's origin is t0_h of each channel
    communication     est ("periodic" or "event"), sigma, max_silence; heartbeat_offset (the
                      node sends Diag and Heartbeat at ticks with (tick + offset) % 10 == 0)
    frames            ids it sends (Est, Cmd, Diag, Heartbeat) and listens to (Nmt, Sync, its
                      Meas, its neighbours' Est and, event mode without SecOC, Heartbeats;
                      RunEnd, the simulator's end of the run)
    security          profile, resilient_f, and with a profile: the key names the node holds,
                      their IDs when the run uses simulation keys (no --key-file), the epoch

Simulation keys (``[security] seed``, a run without ``--key-file``; :mod:`dbc.secoc.keys`):
seed key = the first 16 bytes of SHA-256 of the seed's decimal text (``"0"``); key ``name`` =
AES-CMAC(seed key, ``"bess-hil simulation key " + name``) (16 bytes). A key ID is
``<name>:<6 hex digits>``, the first 3 bytes of AES-CMAC(key, 16 zero bytes). Anyone who
reads the scenario can derive these keys: they are for simulation only. Epoch of a run with
simulation keys: :data:`dbc.secoc.freshness.SIMULATION_EPOCH`.
"""

from __future__ import annotations

from typing import Any

from bms_node.allocation import DENOMINATOR_GUARD
from bms_node.config import make_pair
from bms_node.estimators import XI_REOPEN, XI_SATURATION
from bms_node.trigger import HEARTBEAT_TICKS, liveness_ticks
from dbc import layout
from dbc.secoc import keys as K
from dbc.secoc.freshness import SIMULATION_EPOCH

#: Version of the dict :func:`node_params` returns.
FORMAT = 1
#: Receivers accept alive-counter steps of 1..this (dbc.codec.FrameChecker's default).
MAX_COUNTER_STEP = 3


def _fid(kind: str, node_id: int | None = None) -> int:
    return layout.BY_KIND[kind].frame_id(node_id)


def _channel(spec: Any, kind: str, channel: str, est: Any, substeps: int) -> dict[str, Any]:
    """The parameters of one channel's estimator, as the node builds it."""
    out: dict[str, Any] = {"substeps": est.substeps_for(substeps)}
    if kind == "ppc":
        g = getattr(spec, channel)
        out.update(
            k=float(g.k),
            k_r=float(g.k_r),
            rho0=float(g.rho0),
            rho_inf=float(g.rho_inf),
            **{"lambda": float(g.lam)},
            t0_h=float(est.t0),
        )
    elif kind == "linear":
        out.update(k=float(spec.linear_k), k_r=float(getattr(spec, channel).k_r))
    else:  # prescribed_time: one gain set for both channels, no leak term
        pt = spec.prescribed_time
        out.update(
            alpha=float(pt.alpha),
            beta=float(pt.beta),
            t_p=float(pt.t_p),
            h=float(pt.h),
            mu_max=float(pt.mu_max),
            k_r=float(est.k_r),
        )
    return out


def node_params(scenario: Any, node_id: int, *, estimator: str | None = None) -> dict[str, Any]:
    """Everything node ``node_id`` of ``scenario`` needs (see the module docstring).

    ``estimator``: another estimator kind than the scenario's (``bess-hil node --estimator``).
    ``ValueError`` when ``node_id`` is not a node of the scenario."""
    spec = next((n for n in scenario.nodes if n.id == node_id), None)
    if spec is None:
        ids = ", ".join(map(str, scenario.node_ids))
        raise ValueError(f"node {node_id} is not a node of {scenario.source} (nodes {ids})")
    est_spec = scenario.estimator
    kind = estimator or est_spec.kind
    timing = scenario.timing
    neighbours = sorted(scenario.neighbours(node_id))
    power, soc = make_pair(est_spec, kind)
    comm = scenario.communication
    security = scenario.security
    on = bool(security.on)
    period_ms = round(timing.period_s * 1000)
    listen_heartbeats = comm.event and not on
    out: dict[str, Any] = {
        "format": FORMAT,
        "scenario": {"name": scenario.name, "source": str(scenario.source)},
        "node_id": node_id,
        "node_ids": sorted(scenario.node_ids),
        "neighbours": neighbours,
        "estimator": {
            "kind": kind,
            "on_escape": est_spec.on_escape,
            "xi_saturation": XI_SATURATION,
            "xi_reopen": XI_REOPEN,
            "power": _channel(est_spec, kind, "power", power, timing.substeps),
            "soc": _channel(est_spec, kind, "soc", soc, timing.substeps),
        },
        "timing": {
            "period_s": float(timing.period_s),
            "period_ms": period_ms,
            "period_h": period_ms / 3.6e6,
            "n_ticks": timing.n_ticks,
            "silence_ticks": timing.silence_ticks,
            "heartbeat_ticks": HEARTBEAT_TICKS,
            "liveness_ticks": liveness_ticks(comm, timing.silence_ticks, HEARTBEAT_TICKS, on),
            "max_counter_step": MAX_COUNTER_STEP,
        },
        "allocation": {
            "a1": float(scenario.a1),
            "a2": float(scenario.a2),
            "rating": float(spec.rating),
            "denominator_guard": DENOMINATOR_GUARD,
        },
        "initial": {
            "z_power": 0.0,
            "z_soc": 0.0,
            "soc0": float(spec.soc0),
        },
        "communication": {
            "est": comm.est,
            "sigma": float(comm.sigma),
            "max_silence": int(comm.max_silence),
            "heartbeat_offset": node_id % HEARTBEAT_TICKS if comm.event else 0,
        },
        "frames": {
            "send": {kind_: _fid(kind_, node_id) for kind_ in ("Est", "Cmd", "Diag", "Heartbeat")},
            "listen": {
                "Nmt": layout.NMT_ID,
                "RunEnd": layout.RUN_END_ID,
                "Sync": _fid("Sync"),
                "Meas": _fid("Meas", node_id),
                "Est": [_fid("Est", j) for j in neighbours],
                "Heartbeat": [_fid("Heartbeat", j) for j in neighbours]
                if listen_heartbeats
                else [],
            },
        },
        "security": _security(scenario, node_id, neighbours),
        "soc_estimator": _soc_estimator(scenario, node_id),
    }
    if out["soc_estimator"] is not None:  # [sensors]: Sense in, the own estimate out
        out["frames"]["listen"]["Sense"] = _fid("Sense", node_id)
        out["frames"]["send"]["Soc"] = _fid("Soc", node_id)
    return out


def _soc_estimator(scenario: Any, node_id: int) -> dict[str, Any] | None:
    """With ``[sensors]``: what the node's own SoC estimate needs (bms_node/soc_estimator.py:
    capacity in Ah, charge efficiency, the pack's OCV table in V, the rest threshold in A and
    time in s, the current bias it corrects in A); None without."""
    from bms_node.soc_estimator import SocEstimatorConfig

    config = SocEstimatorConfig.from_scenario(scenario, node_id)
    if config is None:
        return None
    return {
        "q_ah": config.q_ah,
        "eta_charge": config.eta_charge,
        "ocv_soc": list(config.ocv_soc),
        "ocv_v": list(config.ocv_v),
        "rest_current_a": config.rest_current_a,
        "rest_s": config.rest_s,
        "bias_a": config.bias_a,
    }


def _security(scenario: Any, node_id: int, neighbours: list[int]) -> dict[str, Any]:
    sec = scenario.security
    out: dict[str, Any] = {"profile": sec.profile, "resilient_f": int(sec.resilient_f)}
    if not sec.on:
        return out
    names = K.node_keys(node_id, neighbours)
    out["keys"] = names
    out["simulation_seed"] = int(sec.seed)
    out["simulation_key_ids"] = K.simulation_keys(sec.seed, names).ids()
    out["simulation_epoch"] = SIMULATION_EPOCH
    out["note"] = (
        "with bess-hil run --key-file the keys (and their IDs) are the file's and the epoch "
        "comes from the keys' epoch state (docs/secoc.md); the simulation keys derive from "
        "the seed (hil_scenarios/node_params.py)"
    )
    return out


__all__ = ["FORMAT", "node_params"]
