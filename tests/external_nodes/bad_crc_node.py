"""A third-party BESS node whose E2E CRC takes the data ID in the wrong byte order.

Usage::

    python tests/external_nodes/bad_crc_node.py --node-id 3 SCENARIO -i zmq -c CHANNEL

It is bess-hil's own node logic (:class:`bms_node.node.BmsNode` run by
:class:`bms_node.agent.NodeAgent`, as ``bess-hil node`` runs it): one boot-up heartbeat, then its
pre-operational heartbeat every 0.5 s until the simulator starts it, then per Sync its Est and Cmd, every 10 ticks its Heartbeat and Diag, in
bess-hil's order, computed from the Syncs, its Meas and its neighbours' Est it receives. The one
difference is on the way out: the bus it sends on (:class:`SwappedCrcBus`, a python-can bus
wrapper) replaces byte 0 (``Crc``) of every Est, Cmd and Diag frame with the CRC-8 computed
over the 16-bit data ID *big-endian* (the DBC's E2E profile says little-endian) followed by
payload bytes 1..7. Nothing else changes: same id, length, alive counter and signals.

The bus is python-can's own (``can.cli`` options), so any interface works. On SIGINT/SIGTERM
it stops, closes its bus, prints what it sent on stderr and exits 0 (1 if the node failed).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import can
import can.cli

from bms_node.agent import NodeAgent
from bms_node.node import BmsNode, NodeConfig
from dbc import e2e
from dbc.codec import E2E_KINDS, get_codec
from hil_scenarios.loader import load_scenario

#: seconds without Sync after which the node stops by itself (as ``bess-hil node``'s default)
SYNC_TIMEOUT_S = 10.0
#: the CANopen NMT command id: the simulator's "start" comes on it
NMT_ID = 0x000


def swapped_crc(frame_id: int, data: bytes | bytearray) -> int:
    """The E2E CRC of ``data`` with the data ID's two bytes swapped (big-endian)."""
    swapped = ((frame_id & 0xFF) << 8) | (frame_id >> 8)
    return e2e.e2e_crc(swapped, data)  # e2e_crc takes the id little-endian: bytes swapped


class SwappedCrcBus(can.BusABC):
    """``bus`` with the CRC byte of this node's E2E frames recomputed by :func:`swapped_crc`.

    Receiving passes straight through; :attr:`rewritten` counts the changed frames by kind.
    Closing the wrapper closes ``bus``.
    """

    def __init__(self, bus: can.BusABC, e2e_ids: dict[int, str]) -> None:
        self.bus = bus
        self.e2e_ids = e2e_ids  # frame id -> kind
        self.rewritten: dict[str, int] = dict.fromkeys(e2e_ids.values(), 0)
        self.channel_info = f"swapped-data-ID CRC over {getattr(bus, 'channel_info', bus)}"
        super().__init__(channel=getattr(bus, "channel", None))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.bus.recv(timeout), True  # the wrapped bus already filtered

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        kind = self.e2e_ids.get(msg.arbitration_id)
        if kind is not None and not msg.is_extended_id and len(msg.data) == 8:
            data = bytearray(msg.data)
            data[0] = swapped_crc(msg.arbitration_id, data)
            msg = can.Message(
                arbitration_id=msg.arbitration_id,
                is_extended_id=False,
                data=bytes(data),
                timestamp=msg.timestamp,
                channel=msg.channel,
            )
            self.rewritten[kind] += 1
        self.bus.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument("--node-id", type=int, required=True, help="CANopen node id")
    can.cli.add_bus_arguments(parser, filter_arg=False)
    args = parser.parse_args(argv)

    scenario = load_scenario(args.scenario)
    if args.node_id not in scenario.node_ids:
        parser.error(f"--node-id {args.node_id}: not a node of {args.scenario}")
    codec = get_codec()
    node = BmsNode(NodeConfig.from_scenario(scenario, args.node_id))
    node.nmt.hold_for_start()  # wait for the simulator's NMT "start"
    node.announce = True
    sent_kinds = [kind for kind in E2E_KINDS if kind not in ("Meas", "Sense")]  # the simulator's
    e2e_ids = {codec.frame_id(kind, args.node_id): kind for kind in sent_kinds}

    raw = can.cli.create_bus_from_namespace(args)
    # receive what the node listens to (Sync, its Meas, neighbours' Est and heartbeats) and NMT
    raw.set_filters(
        [{"can_id": fid, "can_mask": 0x7FF, "extended": False}
         for fid in sorted(node.listen_ids | {NMT_ID})]
    )  # fmt: skip
    bus = SwappedCrcBus(raw, e2e_ids)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    agent = NodeAgent(node, bus, sync_timeout_s=SYNC_TIMEOUT_S)
    try:
        agent.start()
        bus.send(node.boot_frame())  # one boot-up, then pre-operational heartbeats until started
        while not stop.wait(0.5) and agent.running and node.nmt.held:
            bus.send(node.heartbeat())
        while not stop.wait(0.2) and agent.running:
            pass
    finally:
        agent.stop()
        bus.shutdown()
    name = f"bad_crc_node {args.node_id}"
    if agent.error is not None:
        print(f"{name}: node failed: {agent.error!r}", file=sys.stderr)
        return 1
    counts = " ".join(f"{kind}={n}" for kind, n in bus.rewritten.items())
    print(
        f"{name}: {agent.received} frames received, {agent.sent} sent, "
        f"{sum(node.drops.values())} dropped; swapped-data-ID CRC on {counts}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
