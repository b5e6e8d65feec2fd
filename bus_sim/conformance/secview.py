"""What the SecOC endpoints make of the wire frames, for the watcher of ``bess-hil sim --dut``.

With a ``[security]`` profile the frames on the wire are secured (:mod:`dbc.secoc_layout`):
the watcher's tap (:mod:`bus_sim.conformance.bustap`) sees them as they cross. The simulator is
the master and holds every key (the scenario's simulation keys or ``--key-file``), so

* what it sent is read back in the plain layout it protected (:meth:`SecureView.sent_plain`:
  the tick of its Sync, the NMT command, the Meas values), from its own endpoint;
* each DUT gets an endpoint of its own key share (:meth:`SecurityContext.for_node`, as a
  ``bess-hil node`` process holds it): the shadow reference takes the wire frames through it
  (:meth:`bus_sim.conformance.monitor.DutWatch.feed`), so it is fed what the DUT's endpoint
  would accept and hand its node.

The DUT's own frames are verified by the simulator's endpoint, as every received frame
(its verdicts reach the watcher through :class:`bus_sim.conformance.dutfaults.DutFaultLayer`).
Security off: every frame is its own plain frame and no DUT has an endpoint.
"""

from __future__ import annotations

from collections.abc import Iterable

import can

from bus_sim.core.secured import SecurityContext


class SecureView:
    """The run's SecOC context ``ctx`` (None: security off) seen from the watcher."""

    def __init__(self, ctx: SecurityContext | None) -> None:
        self.ctx = ctx
        self.sim = ctx.endpoint(None) if ctx is not None and ctx.keys is not None else None

    @property
    def on(self) -> bool:
        """A SecOC profile is on (frames carry MACs)."""
        return self.sim is not None

    def sent_plain(self, wire: can.Message) -> can.Message | None:
        """The plain frame the simulator protected into ``wire`` (``wire`` itself when it is
        not secured); None: not the simulator's own (an attack frame sent past its endpoint)."""
        if self.sim is None or not self.sim.handles(wire.arbitration_id) or wire.is_extended_id:
            return wire
        return self.sim.plain_of(wire)

    def secured(self, frame_id: int) -> bool:
        """True if ``frame_id`` carries a MAC in the run's profile."""
        return self.sim is not None and self.sim.handles(frame_id)

    @staticmethod
    def dut_endpoints(scenario, duts: Iterable[int], key_file: str | None) -> dict:
        """Node-ID -> its endpoint (its own key share, its keys' stored epoch), for the DUTs
        of a run with SecOC or attack faults; empty otherwise."""
        out = {}
        for nid in duts:
            ctx = SecurityContext.for_node(scenario, nid, key_file)
            if ctx is not None:
                out[nid] = ctx.endpoint(nid)
        return out
