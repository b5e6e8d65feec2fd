"""Attacks on the estimators' frames as fault kinds (docs/secoc.md).

Their parameters are rows of the scenario's one fault table (hil_scenarios/faults.py:
:class:`~hil_scenarios.faults.Forge`, :class:`~hil_scenarios.faults.Replay`,
:class:`~hil_scenarios.faults.Compromised`), parsed and range-checked when the scenario is
loaded; :mod:`bus_sim.core.secured` sends them from the specs.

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

from hil_scenarios.faults import ATTACK_MESSAGES, REPLAY_MESSAGES, attack_kinds, of_kinds
from hil_scenarios.model import FaultSpec

__all__ = ["ATTACK_MESSAGES", "REPLAY_MESSAGES", "attack_specs"]


def attack_specs(scenario) -> list[FaultSpec]:
    """The scenario's attack faults (forge, replay, compromised) as the loader parsed and
    checked them (``scenario.fault_specs``; nothing is parsed here)."""
    return of_kinds(scenario, attack_kinds())
