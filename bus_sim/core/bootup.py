"""The start-up of a run (CiA 302-2 master, CiA 301 nodes): reset communication, boot-ups, start.

The simulator is the NMT master. Before the first tick (:func:`wait_for_boot_ups`) it

1. sends NMT "reset communication" to every node (``[0x82, 0]`` on id 0x000), once: a node that
   booted before the simulator listened (its boot-up lost) boots again, so it is heard whichever
   of node and simulator started first;
2. listens until every node of the run has *announced* itself, by its boot-up (a Heartbeat with
   state 0, sent once per reset) or its pre-operational heartbeat (state 127, which a node
   waiting for "start" sends on its producer heartbeat time: the stock node every
   :data:`ANNOUNCE_PERIOD_S`), then :data:`SETTLE_S` longer (so that the boot-ups answering the
   reset and a second sender's heartbeats are heard too), never beyond ``timeout_s``;
3. sends NMT "start remote node" to every node (``[0x01, 0]``).

None of these frames is logged or counted. A boot-up or a pre-operational heartbeat during the
run is the NMT master's (bus_sim/core/nmt_master.py). Every simulator path asks
:func:`announcement` / :func:`is_boot_up`, so a change of the announcement's format touches this
module only. When the wait fails (a node missing, two senders of a node id, Ctrl-C) the nodes
that did boot are told the run is over (``RunEnd``, reason ``NotStarted`` or ``Interrupted``,
:data:`dbc.layout.RUN_END`), so node processes do not wait for a run that never comes.

Two senders of one node id (two ``bess-hil node --node-id 2`` processes, a device and a
process) would both answer every Sync. The wait refuses to start the run in one line
(:class:`DuplicateNodeError`, exit 2) when, by the frames' timestamps (the sender's where the
bus carries them, the receipt time otherwise),

* two pre-operational heartbeats of one node id are closer than :data:`DUPLICATE_GAP_S` (one
  stock node sends them :data:`ANNOUNCE_PERIOD_S` apart: two trains interleave at most half a
  period apart), or
* one node id sends more than :data:`MAX_BOOT_UPS` boot-ups, :data:`DUPLICATE_GAP_S` or more
  apart (a node sends one boot-up at its start and one per reset, and the wait sends one reset:
  a node that started before the reset reached it boots twice, and with many processes starting
  on two cores it may handle the reset a second or more after its own boot-up, so the gap
  between those two says nothing).

What it cannot detect: two senders that send no pre-operational heartbeat (boot-up only, as
CiA 301 allows with a producer heartbeat time of 0) and send two boot-ups between them, or
that announce only one frame each while the wait listens; a node that repeats its boot-up
more than once (not CiA 301) is taken for two senders; a second sender started after the wait is
the NMT master's to notice (``duplicate_node`` event, bus_sim/core/nmt_master.py).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable

import can

from dbc.codec import Codec, get_codec
from dbc.errors import BessHilError, DecodeError, RunError
from dbc.layout import RUN_END_ID
from dbc.nmt import NmtCommand, NmtState, nmt_frame

#: NodeState of a boot-up Heartbeat (CANopen: boot-up).
BOOT_UP_STATE = int(NmtState.BOOT_UP)
#: NodeState of a pre-operational Heartbeat.
PRE_OPERATIONAL_STATE = int(NmtState.PRE_OPERATIONAL)

#: The stock node's producer heartbeat time while it waits for "start", s
#: (bus_sim/cli/node_cmd.py, ``PRE_OP_HEARTBEAT_S``).
ANNOUNCE_PERIOD_S = 0.5
#: Two pre-operational heartbeats of one node id closer than this, s, come from two senders;
#: two boot-ups of one node id this far apart or more, too (module docstring).
DUPLICATE_GAP_S = 0.35
#: Boot-ups one node sends while the wait listens: one at its start, one for the wait's reset.
MAX_BOOT_UPS = 2
#: How long the wait listens on after the last node announced itself, s (a little over one
#: heartbeat period: a second sender's train is heard).
SETTLE_S = 0.6

#: ``RunEnd.Reason`` values (dbc/layout.py, ``RUN_END_REASONS``).
RUN_COMPLETED, RUN_INTERRUPTED, RUN_ERROR, RUN_NOT_STARTED = 0, 1, 2, 3


class DuplicateNodeError(BessHilError, RuntimeError):
    """Two senders announce the same node id: the run is not started (exit code 2)."""

    def __init__(self, node: int, gap_s: float, what: str = "boot-up", count: int = 2) -> None:
        self.node = node
        self.gap_s = gap_s
        self.what = what
        self.count = count
        if what == "boot-up":
            seen = f"{count} boot-up announcements over {gap_s:.3f} s"
            why = "a node sends one at its start and one for the reset"
        else:
            seen = f"two {what} announcements {gap_s:.3f} s apart"
            why = f"one node sends them {ANNOUNCE_PERIOD_S:g} s apart"
        super().__init__(
            f"node {node}: {seen} ({why}): two senders with node id {node} on the bus (two"
            f" 'bess-hil node --node-id {node}'?); the run is not started, stop one"
        )


class Announcements:
    """Duplicate detection by the time of each node's announcements (module docstring)."""

    def __init__(self) -> None:
        self.boot_ups: dict[int, list[float]] = {}
        self.beat: dict[int, float] = {}

    def heard(self, node: int, state: int, msg: can.Message) -> None:
        """Note an announcement (``state`` 0 or 127) of ``node``; :class:`DuplicateNodeError`
        when it shows a second sender."""
        stamp = msg.timestamp
        stamped = isinstance(stamp, (int, float)) and math.isfinite(stamp) and stamp > 0
        t = float(stamp) if stamped else time.time()
        if state == BOOT_UP_STATE:
            seen = self.boot_ups.setdefault(node, [])
            if stamped and t in seen:
                return  # one frame delivered twice
            seen.append(t)
            # boot-ups closer than the gap count as one (a node that booted as the reset came);
            # by time, whatever order they came in (two hosts' clocks may disagree)
            times = sorted(seen)
            count = 1 + sum(b - a >= DUPLICATE_GAP_S for a, b in zip(times, times[1:]))
            if count > MAX_BOOT_UPS:
                raise DuplicateNodeError(node, times[-1] - times[0], count=count)
            return
        last = self.beat.get(node)
        self.beat[node] = t
        if last is None or (stamped and t == last):
            return
        gap = abs(t - last)
        if gap < DUPLICATE_GAP_S:
            raise DuplicateNodeError(node, gap, "pre-operational heartbeat")


def announcement(codec: Codec, msg: can.Message) -> tuple[int, int] | None:
    """``(node id, state)`` of a boot-up or pre-operational heartbeat, None for any other frame."""
    parsed = codec.parse_id(msg.arbitration_id)
    if not parsed or parsed[0] != "Heartbeat" or parsed[1] is None:
        return None
    try:
        state = codec.decode(msg).signals["NodeState"]
    except DecodeError:
        return None
    if state not in (BOOT_UP_STATE, PRE_OPERATIONAL_STATE):
        return None
    return parsed[1], int(state)


def boot_up_node(codec: Codec, msg: can.Message) -> int | None:
    """The node id of a boot-up announcement, or None for any other frame."""
    found = announcement(codec, msg)
    return found[0] if found is not None and found[1] == BOOT_UP_STATE else None


def is_boot_up(codec: Codec, msg: can.Message) -> bool:
    """True for a node's boot-up announcement (not part of the run: neither logged nor counted)."""
    return boot_up_node(codec, msg) is not None


def run_end_frame(tick: int, reason: int) -> can.Message:
    """The simulator's end of the run (``RunEnd``, dbc/layout.py): the last tick it started,
    the reason (:data:`RUN_COMPLETED` ..)."""
    data = (int(tick) % 2**32).to_bytes(4, "little") + bytes([reason, 0, 0, 0])
    return can.Message(arbitration_id=RUN_END_ID, data=data, is_extended_id=False)


def send_run_end(bus: can.BusABC, tick: int, reason: int) -> bool:
    """Send the end of the run on ``bus`` if it is still open; False when it could not go."""
    try:
        bus.send(run_end_frame(tick, reason))
    except (OSError, can.CanError, ValueError):
        return False
    return True


def wait_for_boot_ups(
    bus: can.BusABC,
    node_ids: Iterable[int],
    timeout_s: float,
    gone: Callable[[], list[int]] | None = None,
    settle_s: float = SETTLE_S,
) -> None:
    """Reset every node's communication, receive until every node has announced itself
    (bounded by ``timeout_s``), listen ``settle_s`` longer, then start them all (see the module
    docstring).

    ``gone``: called while waiting; returns the ids of nodes that will never boot (e.g. their
    process exited), which are no longer waited for. Two senders of one node id raise
    :class:`DuplicateNodeError` before anything is started; on any failure the nodes are sent
    the end of the run.
    """
    codec = get_codec()
    wanted = set(node_ids)
    pending = set(wanted)
    times = Announcements()
    deadline = time.monotonic() + timeout_s
    settled: float | None = None  # when the settling ends, once every node was heard
    bus.send(nmt_frame(NmtCommand.RESET_COMMUNICATION, 0))
    try:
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
                        "no boot-up or pre-operational heartbeat from node(s) "
                        f"{', '.join(map(str, sorted(pending)))} within {timeout_s:g} s"
                    )
            msg = bus.recv(min(remaining, 0.2))
            if msg is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                continue
            found = announcement(codec, msg)
            if found is not None and found[0] in wanted:
                times.heard(found[0], found[1], msg)
                pending.discard(found[0])
    except BaseException as exc:
        send_run_end(
            bus, 0, RUN_INTERRUPTED if isinstance(exc, KeyboardInterrupt) else RUN_NOT_STARTED
        )
        raise
    bus.send(nmt_frame(NmtCommand.START, 0))
