"""Attacks on the estimators' frames as fault kinds (docs/secoc.md), parameters checked.

=============  =================================================================================
forge          an outsider (no key) sends ``count`` frames per tick (default 1) of ``messages``
               (default ["Est"]; any of Est, Cmd, Meas, Sync, Diag, Heartbeat) of ``node``, each
               carrying the next tick's freshness and the alive counter the victim will use
               (the tick; an event-triggered Est: the victim's last counter + 1) and a MAC
               drawn from a generator seeded by (``seed``, fault index); the values are
               ``power`` / ``soc`` (default: the victim's last genuine values) plus ``offset``
               (e.g. 0.9 rho_inf: inside the funnel). Sent at the start of each tick, ahead of
               the genuine frames. Heartbeat (no MAC in any profile: CiA 301, DLC 1): the
               victim's last genuine NodeState, every tick, also after the victim is gone.
               Diag: sent in the victim's Diag ticks only (every 10 ticks), with the alive
               counter of its Diag; ``max_xi_power`` / ``max_xi_soc`` (0..4.094, the signals'
               range) are the MaxXiPower / MaxXiSoc it reports (default: the victim's last
               genuine values); its other signals are the victim's last genuine ones. Diag
               has no MAC in the classic profile (CRC and counter only): there the forgery is
               accepted, as every forgery is with security off; the fd profile refuses it.
replay         the recorded wire frames of ``messages`` (default ["Est"]) of ``node`` (of every
               node without it) of tick k - ``ticks_back`` (default 1) are sent again at tick k;
               with ``earlier_run = true`` the frames are those of an earlier run of the same
               scenario and keys (the previous epoch), as an old log replayed onto the bus
               (security off: the frames of ``ticks_back`` before with the counters of now).
compromised    ``node`` holds its valid keys and lies: its Est values get ``offset`` added
               (``power_offset``, ``soc_offset``; 1/h and SoC fraction); with ``as_node`` it
               also sends that neighbour's Est under the neighbour's key it holds (the key
               model's stated limitation).
=============  =================================================================================

Windows (``t_h`` / ``t_start_h``, ``t_end_h``) as for the other faults. Without a SecOC profile
(``[security] profile = "off"``) forge and replay frames carry a valid CRC and the counter the
receivers expect (the attacks of the table in docs/secoc.md, security off).
"""

from __future__ import annotations

from bms_node.node import MAX_XI_LIMIT
from bus_sim.faults.kinds import FaultSpec, _window, fault_rows

ATTACK_PARAMS: dict[str, tuple[str, ...]] = {
    "forge": ("messages", "power", "soc", "offset", "count", "seed", "max_xi_power", "max_xi_soc"),
    "replay": ("messages", "ticks_back", "earlier_run"),
    "compromised": ("power_offset", "soc_offset", "as_node"),
}
#: The messages ``forge`` may forge; ``replay`` takes the same but Diag and Heartbeat.
ATTACK_MESSAGES = ("Est", "Cmd", "Meas", "Sync", "Diag", "Heartbeat")
REPLAY_MESSAGES = ("Est", "Cmd", "Meas", "Sync")
MAX_COUNT = 100


def attack_specs(scenario) -> list[FaultSpec]:
    """The scenario's attack faults, parameters checked (:class:`ScenarioError` in one line)."""
    out = []
    for i, f, row in fault_rows(scenario, ATTACK_PARAMS):
        fail, number, p = row.fail, row.number, row.params
        params: dict = {}
        if "messages" in row.allowed:
            choices = ATTACK_MESSAGES if f.kind == "forge" else REPLAY_MESSAGES
            params["messages"] = row.messages(choices)
        if f.kind == "forge":
            for key in ("power", "soc"):
                if key in p:
                    params[key] = float(number(key, 0.0, -5.0, 5.0))
            for key in ("max_xi_power", "max_xi_soc"):
                if key in p:
                    params[key] = float(number(key, 0.0, 0.0, MAX_XI_LIMIT))
                    if "Diag" not in params["messages"]:
                        fail(key, 'the MaxXi of a forged Diag: add "Diag" to messages')
            params["offset"] = float(number("offset", 0.0, -5.0, 5.0))
            params["count"] = number("count", 1, 1, MAX_COUNT, integer=True)
            params["seed"] = number("seed", 0, 0, 2**63 - 1, integer=True)
        elif f.kind == "replay":
            params["ticks_back"] = number("ticks_back", 1, 1, 1000, integer=True)  # HISTORY_TICKS
            early = p.get("earlier_run", False)
            if not isinstance(early, bool):
                fail("earlier_run", f"expected true or false, got {early!r}")
            params["earlier_run"] = early
        else:
            params["power_offset"] = float(number("power_offset", 0.0, -5.0, 5.0))
            params["soc_offset"] = float(number("soc_offset", 0.0, -5.0, 5.0))
            if "as_node" in p:
                victim = number("as_node", 0, 1, 127, integer=True)
                if victim not in scenario.neighbours(f.node):
                    fail("as_node", f"node {victim} is not a neighbour of node {f.node}")
                params["as_node"] = victim
        k0, k1 = _window(f, scenario.timing.period_h)
        out.append(FaultSpec(i, f.kind, f.node, k0, k1, params))
    return out
