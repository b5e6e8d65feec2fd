"""Which fault rows at a device under test (``bess-hil sim --dut N``) the simulator applies.

A DUT applies no fault row of its own (a third-party node knows nothing of the scenario's
faults; a stock node run as DUT is started with ``bess-hil node --dut``): the simulator owns
every row at a DUT's node-ID and applies, at its own bus, what a simulator can do to the
frames it exchanges with a device (:class:`bus_sim.conformance.dutfaults.DutFaultLayer`):

=============== ===========================================================================
bad_crc,        applied to the DUT's frames as the simulator receives them. The other nodes
corrupt,        get the original: the bus is a broadcast medium (the ZeroMQ broker forwards
wrong_dlc       every frame to every subscriber, a CAN bus is one wire), so a neighbour of
                the DUT takes its Est undamaged
frame_loss      its Meas to the DUT lost before it is sent (the simulator's own loss, and the
                DUT's reception loss of it, drawn as a stock node's layer draws it); the
                DUT's neighbours' Est reach it as the bus carries them (one warning line)
reboot          the NMT "reset node" sent to the DUT at the fault's tick, before its Meas
delay           of the DUT's own Est: its stock neighbours hold them (receiver side, as in
                every run); of a neighbour's Est at the DUT: refused (:data:`RX_DELAY`)
node_loss,      refused (:data:`OWN`): the node's own behaviour, its power supply or its
stuck_estimate, firmware, which a device under test brings along
frozen_counter,
compromised
=============== ===========================================================================

:func:`dut_features` names the refused rows for the capability table
(:mod:`bus_sim.runners.capabilities`, features ``dut_own_faults`` and ``dut_rx_delay``);
:func:`dut_warnings` gives the lines of the rows applied in part; :func:`without_faults` is
the scenario of a stock node run as DUT (``bess-hil node --dut``: it applies no row, whichever
node a row names, so it is fed and answers as a third-party DUT is and does).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

from hil_scenarios.model import FaultSpec

#: Kinds of the node's own behaviour: refused at a DUT.
OWN = ("node_loss", "stuck_estimate", "frozen_counter", "compromised")
#: The feature of a ``delay`` of a neighbour's Est at a DUT (the DUT would have to hold it).
RX_DELAY = "dut_rx_delay"
#: The feature of a row of :data:`OWN` at a DUT.
OWN_FAULTS = "dut_own_faults"
#: Kinds damaging the DUT's frames, applied as the simulator receives them.
DAMAGE = ("bad_crc", "corrupt", "wrong_dlc")


def own_rows(scenario, dut: int) -> list[FaultSpec]:
    """The rows of :data:`OWN` at node ``dut``."""
    return [s for s in scenario.fault_specs if s.kind in OWN and s.hits(dut)]


def rx_delay_rows(scenario, dut: int) -> list[FaultSpec]:
    """The ``delay`` rows of a neighbour's Est at node ``dut`` (the receiver would hold it)."""
    nbrs = scenario.neighbours(dut)
    return [s for s in scenario.fault_specs if s.kind == "delay" and any(s.hits(j) for j in nbrs)]


def dut_features(scenario, duts: Iterable[int]) -> dict[str, str]:
    """Feature -> what names it (the first such row and its DUT), of the rows at ``duts`` the
    simulator cannot apply."""
    out: dict[str, str] = {}
    for dut in duts:
        for feature, rows in ((OWN_FAULTS, own_rows), (RX_DELAY, rx_delay_rows)):
            found = rows(scenario, dut)
            if found and feature not in out:
                s = found[0]
                out[feature] = f"faults[{s.index}] {s.kind} at DUT {dut}"
    return out


def dut_warnings(scenario, duts: Iterable[int]) -> list[str]:
    """One line per ``frame_loss`` row at a DUT: applied to the simulator's Meas only."""
    out = []
    for dut in duts:
        for s in scenario.fault_specs:
            if s.kind == "frame_loss" and s.hits(dut):
                out.append(
                    f"faults[{s.index}] frame_loss at DUT {dut}: the simulator loses its Meas to "
                    "it before sending; the DUT takes its neighbours' Est straight from the bus, "
                    "so none of them is lost at it"
                )
    return out


def without_faults(scenario):
    """``scenario`` with no fault rows (``bess-hil node --dut``: the simulator owns them)."""
    return dataclasses.replace(scenario, faults=(), fault_specs=())
