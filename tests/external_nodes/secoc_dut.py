"""The example DUT (examples/dut_node.py) behind a SecOC endpoint, for tests of ``sim --dut``.

Usage::

    python tests/external_nodes/secoc_dut.py [--bad-mac] [--key-file KEYS] SCENARIO CONFIG
        --interface zmq --channel CHANNEL

The example's node (its frames in the plain layout, from the JSON of ``bess-hil node
--print-config``) sits behind bess-hil's own SecOC endpoint of the node
(:meth:`bus_sim.core.secured.SecurityContext.for_node`: its key share only, from ``--key-file``
or the scenario's ``[security] seed``), as a ``bess-hil node`` process's bus layer: what it
sends is protected, what it receives is verified before the node sees it. ``--bad-mac``: the
one fault, on the way out, after the endpoint: the top bit of the last byte of every secured
Est frame (its MAC's, in either profile) is flipped; nothing else changes.

The loop is the example's own: one boot-up, pre-operational heartbeats every 0.5 s until
Start, every frame handed to the node, until RunEnd, SIGINT or SIGTERM; it prints its drops
and the frames it damaged on stderr and exits 0.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import signal
import sys
import time
from pathlib import Path

import can
import can.cli

from bus_sim.core.faultbus import FaultBus, FaultLayer
from bus_sim.core.secured import SecurityContext
from hil_scenarios.loader import load_scenario

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "dut_node.py"


def _example():
    spec = importlib.util.spec_from_file_location("dut_node", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BadMacBus(can.BusABC):
    """``bus`` with the top bit of the last byte of frames on ``est_id`` flipped on send."""

    def __init__(self, bus: can.BusABC, est_id: int) -> None:
        self.bus = bus
        self.est_id = est_id
        self.flipped = 0
        self.channel_info = f"bad MAC over {getattr(bus, 'channel_info', bus)}"
        super().__init__(channel=getattr(bus, "channel", None))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.bus.recv(timeout), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self.est_id and len(msg.data) >= 8:
            data = bytearray(msg.data)
            data[-1] ^= 0x80
            msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                              is_extended_id=False, is_fd=msg.is_fd,
                              bitrate_switch=msg.bitrate_switch)  # fmt: skip
            self.flipped += 1
        self.bus.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", help="scenario file (TOML): its [security] profile and seed")
    parser.add_argument("config", help="the JSON of bess-hil node --print-config")
    parser.add_argument("--key-file", default=None)
    parser.add_argument("--bad-mac", action="store_true")
    can.cli.add_bus_arguments(parser)
    args = parser.parse_args(argv)
    dut = _example()
    p = json.loads(Path(args.config).read_text(encoding="utf-8"))
    node = dut.Node(p, dut.Frames(dut.DBC))
    scenario = load_scenario(args.scenario)
    security = SecurityContext.for_node(scenario, node.id, args.key_file)
    assert security is not None, "a scenario with a [security] profile"
    filters = [{"can_id": fid, "can_mask": 0x7FF, "extended": False} for fid in node.hears]
    raw = can.cli.create_bus_from_namespace(args, can_filters=filters)
    wire = BadMacBus(raw, p["frames"]["send"]["Est"]) if args.bad_mac else raw
    bus = FaultBus(wire, security.node_layer(FaultLayer(), node.id))
    stop: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda number, _: stop.append(number))
    beat = 0.0
    try:
        bus.send(node.heartbeat(dut.BOOT_UP))
        while not stop and not node.ended:
            if not node.started and node.state == dut.PRE_OPERATIONAL and time.monotonic() >= beat:
                bus.send(node.heartbeat(dut.PRE_OPERATIONAL))
                beat = time.monotonic() + 0.5
            msg = bus.recv(timeout=0.1)
            for out in node.on_frame(msg) if msg is not None else ():
                bus.send(out)
    finally:
        bus.shutdown()
    flipped = wire.flipped if isinstance(wire, BadMacBus) else 0
    drops = dict(security.drops(node.id))
    print(f"secoc_dut {node.id}: frames dropped {node.drops}, SecOC drops {drops}, "
          f"MACs flipped {flipped}", file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
