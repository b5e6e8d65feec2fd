"""Boot-up detection: the one place that knows what a node's boot-up announcement looks like.

A node process announces itself (CANopen NMT boot-up) until the simulator starts it; the
simulator waits for these announcements before the first tick, then sends NMT "start remote
node" to every node (``[0x01, 0]`` on id 0x000), and never logs or counts them. A boot-up during
the run is a rejoin, handled by the NMT master (bus_sim/core/nmt_master.py).
Every simulator path asks :func:`is_boot_up`, so a change of the announcement's format (e.g.
the CiA 301 one-byte heartbeat) touches this module only.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import can

from bms_node.codec import Codec, get_codec
from bms_node.errors import DecodeError, RunError
from bms_node.nmt import NmtCommand, nmt_frame

#: NodeState of a boot-up Heartbeat (CANopen: boot-up).
BOOT_UP_STATE = 0


def boot_up_node(codec: Codec, msg: can.Message) -> int | None:
    """The node id of a boot-up announcement, or None for any other frame."""
    parsed = codec.parse_id(msg.arbitration_id)
    if not parsed or parsed[0] != "Heartbeat":
        return None
    try:
        state = codec.decode(msg).signals["NodeState"]
    except DecodeError:
        return None
    return parsed[1] if state == BOOT_UP_STATE else None


def is_boot_up(codec: Codec, msg: can.Message) -> bool:
    """True for a node's boot-up announcement (not part of the run: neither logged nor counted)."""
    return boot_up_node(codec, msg) is not None


def wait_for_boot_ups(
    bus: can.BusABC,
    node_ids: Iterable[int],
    timeout_s: float,
    gone: Callable[[], list[int]] | None = None,
) -> None:
    """Receive until every node has announced its boot-up (bounded by ``timeout_s``), then
    start them all (NMT "start remote node", node id 0).

    ``gone``: called while waiting; returns the ids of nodes that will never boot (e.g. their
    process exited), which are no longer waited for.
    """
    codec = get_codec()
    pending = set(node_ids)
    deadline = time.monotonic() + timeout_s
    while pending:
        if gone is not None:
            pending.difference_update(gone())
            if not pending:
                break
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise RunError(
                f"no boot-up heartbeat from node(s) {', '.join(map(str, sorted(pending)))} "
                f"within {timeout_s:g} s"
            )
        msg = bus.recv(min(remaining, 0.2))
        if msg is None:
            continue
        nid = boot_up_node(codec, msg)
        if nid is not None:
            pending.discard(nid)
    bus.send(nmt_frame(NmtCommand.START, 0))
