"""Boot-up detection: the one place that knows what a node's boot-up announcement looks like.

A node process announces itself (CANopen NMT boot-up) until the simulator starts it; the
simulator waits for these announcements before the first tick, then sends NMT "start remote
node" to every node (``[0x01, 0]`` on id 0x000), and never logs or counts them. A boot-up during
the run is a rejoin, handled by the NMT master (bus_sim/core/nmt_master.py).
Every simulator path asks :func:`is_boot_up`, so a change of the announcement's format (e.g.
the CiA 301 one-byte heartbeat) touches this module only.

Two senders of one node id (two ``bess-hil node --node-id 2`` processes, a device and a
process) would both answer every Sync, and the bus would carry two Cmd frames of node 2 per
tick. The boot-up wait tells them apart by time: a node process repeats its announcement every
:data:`ANNOUNCE_PERIOD_S` until it is started, so two announcements of one node id closer than
:data:`DUPLICATE_GAP_S` (by the frames' timestamps) come from two senders. The wait then
refuses to start the run in one line (:class:`DuplicateNodeError`, exit 2); after every node
has announced itself it listens :data:`SETTLE_S` longer (a little over one announcement
period) so that a second sender is heard too. Two senders whose announcements interleave at
nearly half the period apart can still slip through a short wait; a duplicate started after
the run began is the NMT master's to notice (``duplicate_node`` event,
bus_sim/core/nmt_master.py).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable

import can

from dbc.codec import Codec, get_codec
from dbc.errors import BessHilError, DecodeError, RunError
from dbc.nmt import NmtCommand, nmt_frame

#: NodeState of a boot-up Heartbeat (CANopen: boot-up).
BOOT_UP_STATE = 0

#: A ``bess-hil node`` process repeats its boot-up this often until started, s
#: (bus_sim/cli/node_cmd.py).
ANNOUNCE_PERIOD_S = 0.5
#: Two boot-ups of one node id closer than this, s, come from two senders (one sender's are a
#: period apart; the margin covers the jitter of the frames' timestamps).
DUPLICATE_GAP_S = 0.35
#: How long the wait listens on after the last node announced itself, s.
SETTLE_S = 0.6


class DuplicateNodeError(BessHilError, RuntimeError):
    """Two senders announce the same node id: the run is not started (exit code 2)."""

    def __init__(self, node: int, gap_s: float) -> None:
        self.node = node
        self.gap_s = gap_s
        super().__init__(
            f"node {node}: two boot-up announcements {gap_s:.3f} s apart (one node repeats"
            f" its own every {ANNOUNCE_PERIOD_S:g} s): two senders with node id {node} on the"
            f" bus (two 'bess-hil node --node-id {node}'?); the run is not started, stop one"
        )


class BootUpTimes:
    """Duplicate detection by the time of each node's announcements (module docstring)."""

    def __init__(self) -> None:
        self.last: dict[int, float] = {}

    def heard(self, node: int, msg: can.Message) -> None:
        """Note a boot-up of ``node``; :class:`DuplicateNodeError` when it is the second
        sender's. The frame's timestamp is used (the receipt time when it has none)."""
        t = msg.timestamp
        stamped = isinstance(t, (int, float)) and math.isfinite(t) and t > 0
        if not stamped:
            t = time.time()
        before = self.last.get(node)
        self.last[node] = t
        if before is None or (stamped and t == before):  # the first, or one frame twice
            return
        gap = abs(t - before)  # two hosts' clocks may disagree: any order
        if gap < DUPLICATE_GAP_S:
            raise DuplicateNodeError(node, gap)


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
    settle_s: float = SETTLE_S,
) -> None:
    """Receive until every node has announced its boot-up (bounded by ``timeout_s``), listen
    ``settle_s`` longer, then start them all (NMT "start remote node", node id 0).

    ``gone``: called while waiting; returns the ids of nodes that will never boot (e.g. their
    process exited), which are no longer waited for. Two senders of one node id raise
    :class:`DuplicateNodeError` before anything is started (module docstring).
    """
    codec = get_codec()
    wanted = set(node_ids)
    pending = set(wanted)
    times = BootUpTimes()
    deadline = time.monotonic() + timeout_s
    settled: float | None = None  # when the settling ends, once every node was heard
    while True:
        if pending and gone is not None:
            pending.difference_update(gone())
        now = time.monotonic()
        if not pending:
            if settled is None:
                settled = now + max(settle_s, 0.0)
            if now >= settled:
                break
            remaining = settled - now
        else:
            remaining = deadline - now
            if remaining <= 0:
                raise RunError(
                    f"no boot-up heartbeat from node(s) {', '.join(map(str, sorted(pending)))} "
                    f"within {timeout_s:g} s"
                )
        msg = bus.recv(min(remaining, 0.2))
        if msg is None:
            continue
        nid = boot_up_node(codec, msg)
        if nid is not None and nid in wanted:
            times.heard(nid, msg)
            pending.discard(nid)
    bus.send(nmt_frame(NmtCommand.START, 0))
