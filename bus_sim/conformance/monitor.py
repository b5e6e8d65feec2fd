"""What ``bess-hil sim --dut N`` watches during the run: the DUT's frames, the NMT commands
sent to it, and the answers of its shadow, the reference node.

:class:`bus_sim.conformance.watcher.Conformance` is the run's one watcher. It is the listener of a :class:`TapBus` on the
simulator's bus (every frame sent and received, with its wall time) and the engine's
``watch`` (:attr:`bus_sim.core.engine.TickEngine.watch`: what the simulator did with each frame
it received, taken or dropped and why). Per DUT a :class:`DutWatch` keeps

* the **shadow**: a :class:`bms_node.node.BmsNode` of the scenario for the DUT's node-ID (held
  pre-operational until its first Start, announcing its boot-ups, as a ``bess-hil node``
  process), fed exactly the frames the DUT receives on the bus, in the order the simulator's
  bus carried them: the simulator's Sync, the DUT's Meas and the NMT commands as sent (after
  the simulator's faults on them: :mod:`bus_sim.conformance.dutfaults`), the neighbours' Est
  (and Heartbeat) frames as received. With a ``[security]`` profile each wire frame goes
  through the DUT's own SecOC endpoint first (its key share,
  :meth:`bus_sim.core.secured.SecurityContext.for_node`: what it drops the DUT's endpoint
  drops), so the shadow takes the plain frames the DUT's endpoint hands its node. Its answer
  to each Sync is the reference of that tick (:class:`RefAnswer`: decoded signals, never the
  secured bytes);
* every frame the DUT sent (:class:`Arrival`): the simulator's tick when it arrived, the tick
  it answers (its alive counter unwrapped along the DUT's answers, so a backlog answered
  after a stall is placed at the ticks it answers; with SecOC the counter of the plain frame
  the simulator's endpoint verified), the simulator's verdict on it (a frame its endpoint
  refused: ``bad_mac``, ``stale_freshness``, ``wrong_length``), and the simulator's own fault
  on it, if one damaged it (such a frame is not judged);
* the NMT commands addressed to it (:class:`NmtSent`) and the ticks of its Meas frames.

The tick of a frame is the tick of the last Sync the simulator sent before it crossed (None
before the first Sync: the start-up). In lockstep that is the tick whose reply window took
the frame; in real time the tick whose period it arrived in (a Cmd(k) arriving after Sync(k+1)
is late). :mod:`bus_sim.conformance.checks` judges what was kept when the run is over.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from bms_node.node import BmsNode, NodeConfig
from dbc.codec import Decoded, get_codec
from dbc.errors import DecodeError
from dbc.nmt import NmtState

#: The DUT's frames the watch keeps.
DUT_KINDS = ("Est", "Cmd", "Diag", "Heartbeat")
#: NodeStates of the Heartbeat frames that are NMT news, not answers to a Sync.
NMT_STATES = (int(NmtState.BOOT_UP), int(NmtState.STOPPED), int(NmtState.PRE_OPERATIONAL))
OPERATIONAL = int(NmtState.OPERATIONAL)


@dataclass
class Arrival:
    """One frame the DUT sent, as the simulator's bus received it."""

    tick: int | None  # the simulator's tick when it arrived (None: the start-up)
    wall_s: float  # monotonic wall time of its arrival
    stamp: float  # the frame's own timestamp (the sender's, where the bus carries it)
    kind: str  # Est, Cmd, Diag or Heartbeat
    counter: int | None  # alive counter (low nibble of byte 1) of an E2E frame
    answers: int | None  # the tick it answers (Est, Cmd; the arrival tick for the others)
    state: int | None  # a Heartbeat's NodeState byte
    verdict: str | None = None  # None: not accounted; "ok": taken; else the drop reason
    signals: dict | None = None  # the decoded signals of a frame taken
    faulted: str | None = None  # the simulator's fault kind that damaged it (not judged)


@dataclass
class NmtSent:
    """An NMT command the simulator sent to the DUT (or to every node)."""

    tick: int | None  # None: during the start-up
    wall_s: float
    command: int


@dataclass
class RefAnswer:
    """The shadow's answer to Sync(tick): the kinds it sent in order, and the decoded Est and
    Cmd signals (as the codec decodes the frames, so on the DBC's grid)."""

    kinds: tuple[str, ...]
    signals: dict[str, dict] = field(default_factory=dict)


class DutWatch:
    """One DUT: its shadow and what it sent (see the module docstring)."""

    def __init__(self, scenario, node_id: int, endpoint=None) -> None:
        self.node = node_id
        #: the DUT's SecOC endpoint (None: a plain bus), the shadow's view of the wire
        self.endpoint = endpoint
        self.codec = get_codec()
        self.shadow = BmsNode(NodeConfig.from_scenario(scenario, node_id))
        self.shadow.nmt.hold_for_start()  # as a node process: pre-operational until Start
        self.shadow.announce = True
        self.periodic = not getattr(getattr(scenario, "communication", None), "event", False)
        self.arrivals: list[Arrival] = []
        self.nmt: list[NmtSent] = []
        self.ref: dict[int, RefAnswer] = {}
        self.meas_ticks: set[int] = set()
        self._last: dict[str, int | None] = {"Est": None, "Cmd": None}

    def answered(self, kind: str, counter: int | None, tick: int | None) -> int | None:
        """The tick a frame of ``kind`` with ``counter`` arriving at ``tick`` answers: the next
        tick after the DUT's last answer of that kind with this counter, when that is not
        after ``tick`` (a backlog answered in order), else the latest tick up to ``tick``."""
        if tick is None:
            return None
        if counter is None or kind not in self._last or (kind == "Est" and not self.periodic):
            return tick
        latest = tick - ((tick - counter) % 16)
        last = self._last[kind]
        k = latest
        if last is not None:
            following = last + 1 + ((counter - last - 1) % 16)
            if following <= tick:
                k = following
        self._last[kind] = k
        return k

    def arrive(
        self,
        msg: can.Message,
        kind: str,
        tick: int | None,
        wall_s: float,
        plain: can.Message | None = None,
    ) -> Arrival:
        """One frame ``msg`` of the DUT as it came off the wire; ``plain``: the same frame in
        the plain layout, as the simulator's SecOC endpoint verified it (default ``msg``)."""
        view = msg if plain is None else plain
        return self._arrive(view, msg, kind, tick, wall_s)

    def arrive_unread(
        self, msg: can.Message, kind: str, tick: int | None, wall_s: float
    ) -> Arrival:
        """A secured frame of the DUT the simulator could not read (its endpoint refused it,
        or a fault of the simulator damaged it): no counter, it answers its arrival tick."""
        return self._arrive(None, msg, kind, tick, wall_s)

    def _arrive(
        self,
        view: can.Message | None,
        msg: can.Message,
        kind: str,
        tick: int | None,
        wall_s: float,
    ) -> Arrival:
        data = bytes(view.data) if view is not None else b""
        state = data[0] if kind == "Heartbeat" and len(data) == 1 else None
        if state in NMT_STATES:  # stopped, booted or waiting: its answers start afresh
            self._last = dict.fromkeys(self._last)
        counter = data[1] & 0xF if kind != "Heartbeat" and len(data) >= 2 else None
        stamp = float(msg.timestamp) if msg.timestamp else 0.0
        arrival = Arrival(
            tick, wall_s, stamp, kind, counter, self.answered(kind, counter, tick), state
        )
        self.arrivals.append(arrival)
        return arrival

    def feed(self, msg: can.Message, tick: int | None, sync: bool) -> None:
        """Hand wire frame ``msg`` to the shadow (through the DUT's SecOC endpoint, if any: a
        frame it refuses never reaches the node); its answer to a Sync is the reference of
        ``tick``."""
        if not self.shadow.wants(msg.arbitration_id):
            return  # the DUT's bus filters: its endpoint never sees the frame
        if self.endpoint is not None:
            plain = self.endpoint.verify(msg)
            if plain is None:
                return
            msg = plain
        out = self.shadow.on_frame(msg)
        if not sync or tick is None:
            return
        kinds: list[str] = []
        signals: dict[str, dict] = {}
        for frame in out:
            try:
                d: Decoded = self.codec.decode(frame)
            except DecodeError:  # pragma: no cover - the stock node encodes valid frames
                continue
            if d.kind == "Heartbeat" and d.signals.get("NodeState") != OPERATIONAL:
                continue  # NMT news (its boot-up, a confirmation), not an answer
            kinds.append(d.kind)
            if d.kind in ("Est", "Cmd"):
                signals[d.kind] = dict(d.signals)
        if "Cmd" in kinds:
            self.ref[tick] = RefAnswer(tuple(kinds), signals)
