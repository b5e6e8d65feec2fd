"""``bess-hil monitor``'s table, built from frames: no terminal, no bus (unit-testable).

:class:`MonitorModel` takes every frame with a time (:meth:`MonitorModel.feed`: the wall time
of its arrival on a bus, its timestamp in a log) and keeps, per message and node (one
:class:`Row` per ``(kind, node)``; ``Sync``, ``NMT`` and ``RunEnd`` have no node):

- frames seen and the rate over the last ``window_s`` of that time (a log: over its span);
- the last decoded values (physical, as the DBC gives them; ``None`` is SNA);
- the alive counter and the E2E state of the last frame (``ok``, or the reason it was
  dropped: ``bad_crc``, ``repeated_counter``, ``stale_counter``, ``wrong_length``, ...: the
  checks of :class:`dbc.codec.FrameChecker`, which a node applies);
- with SecOC (:class:`SecocWatch`, ``--key-file``): the MAC state of the last frame
  (``ok``, ``bad_mac``, ``stale_freshness``, ``wrong_length``);
- frames dropped, by reason.

Besides: every node's NMT state (from its heartbeat; ``-`` until one is heard), the NMT
commands seen, the bus load over the window (the frames' bits, stuff bits from their content,
over the bitrate; CAN FD data phases at the data bitrate), and the drops of the whole bus by reason (``unknown_id`` for frames that
are none of the DBC's).
"""

from __future__ import annotations

import re
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import can

from bus_sim.busload import exact_frame_bits, fd_frame_bits
from dbc.codec import DropReason, NodeState, get_codec
from dbc.errors import DecodeError
from dbc.layout import RUN_END_ID
from dbc.nmt import NMT_ID, NmtCommand

#: Default bitrate for the bus load (the DBC's and the shipped scenarios').
DEFAULT_BITRATE = 500_000
#: ... and the data phase of CAN FD frames.
DEFAULT_DATA_BITRATE = 2_000_000

_STATE_NAMES: dict[int, str] = {
    NodeState.BootUp: "boot-up",
    NodeState.Stopped: "stopped",
    NodeState.Operational: "operational",
    NodeState.PreOperational: "pre-operational",
}


@dataclass
class Row:
    """One message of one node (``node`` None: Sync, NMT, RunEnd)."""

    kind: str
    node: int | None
    frame_id: int
    count: int = 0
    times: deque = field(default_factory=deque)  # times of the frames in the window
    first: float | None = None
    last_time: float | None = None
    values: dict[str, Any] = field(default_factory=dict)
    counter: int | None = None
    e2e: str = "-"
    mac: str = "-"
    drops: Counter = field(default_factory=Counter)

    @property
    def key(self) -> tuple[str, int]:
        return self.kind, -1 if self.node is None else self.node

    def rate(self, now: float, window_s: float | None) -> float:
        """Frames per second over the window (or the row's whole span)."""
        if window_s is None:
            if self.first is None or self.last_time is None or self.count < 2:
                return 0.0
            span = self.last_time - self.first
            return (self.count - 1) / span if span > 0 else 0.0
        times = self.times
        while times and times[0] < now - window_s:
            times.popleft()
        if not times:
            return 0.0
        span = min(window_s, now - self.first) if self.first is not None else window_s
        return len(times) / span if span > 0 else 0.0

    def matches(self, words: list[str]) -> bool:
        """Every word (lower case) starts a word of the row's message, node, states or drop
        reasons (``est 2`` is Est of node 2, not Heartbeat 2)."""
        tokens = [*self.label().lower().split(), self.e2e, self.mac, *self.drops]
        return all(any(t.startswith(w) for t in tokens) for w in words)

    def label(self) -> str:
        return self.kind if self.node is None else f"{self.kind} {self.node}"

    def values_text(self) -> str:
        return " ".join(f"{k}={_fmt(v)}" for k, v in self.values.items())


def _fmt(value: Any) -> str:
    if value is None:
        return "SNA"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


class MonitorModel:
    """The monitor's state (see the module docstring). Not thread-safe: feed from one thread,
    or hold :attr:`lock`-like care in the caller (the source does)."""

    def __init__(
        self,
        codec: Any = None,
        *,
        secoc: SecocWatch | None = None,
        bitrate: int = DEFAULT_BITRATE,
        data_bitrate: int = DEFAULT_DATA_BITRATE,
        window_s: float | None = 5.0,
    ) -> None:
        self.codec = codec if codec is not None else get_codec()
        self.checker = self.codec.checker()
        self.secoc = secoc
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.window_s = window_s
        self.rows: dict[tuple[str, int], Row] = {}
        self.nmt: dict[int, str] = {}
        self.nmt_commands: Counter = Counter()
        self.drops: Counter = Counter()
        self.frames = 0
        self.first: float | None = None
        self.now = 0.0
        self._bits: deque[tuple[float, int]] = deque()
        self._bits_sum = 0
        self._all_bits = 0

    # -- frames in ------------------------------------------------------------------------------

    def feed(self, msg: can.Message, now: float) -> None:
        self.frames += 1
        self.now = now
        if self.first is None:
            self.first = now
        self._count_bits(msg, now)
        if msg.is_error_frame or msg.is_remote_frame:
            self.drops["error_or_remote"] += 1
            return
        fid = msg.arbitration_id
        if not msg.is_extended_id and fid == NMT_ID:
            self._nmt(msg, now)
            return
        if not msg.is_extended_id and fid == RUN_END_ID:
            row = self._row("RunEnd", None, fid, now)
            row.values = {"Reason": msg.data[4]} if len(msg.data) > 4 else {}
            return
        parsed = None if msg.is_extended_id else self.codec.parse_id(fid)
        if parsed is None:
            self.drops[DropReason.UNKNOWN_ID.value] += 1
            return
        kind, node = parsed
        row = self._row(kind, node, fid, now)
        plain = msg
        if self.secoc is not None:
            verified, mac = self.secoc.verify(msg)
            row.mac = mac
            if verified is None:
                row.drops[mac] += 1
                self.drops[mac] += 1
                return
            plain = verified
        try:
            d = self.checker.check(plain)
        except DecodeError as exc:
            row.e2e = exc.kind
            row.drops[exc.kind] += 1
            self.drops[exc.kind] += 1
            return
        row.e2e = "ok" if d.counter is not None else "-"
        row.counter = d.counter
        row.values = dict(d.signals)
        if kind == "Heartbeat" and node is not None:
            state = d.signals.get("NodeState")
            self.nmt[node] = _STATE_NAMES.get(int(state or 0), str(state))

    def _row(self, kind: str, node: int | None, fid: int, now: float) -> Row:
        key = (kind, -1 if node is None else node)
        row = self.rows.get(key)
        if row is None:
            row = self.rows[key] = Row(kind, node, fid)
        row.count += 1
        if row.first is None:
            row.first = now
        row.last_time = now
        if self.window_s is not None:
            row.times.append(now)
            while row.times and row.times[0] < now - self.window_s:
                row.times.popleft()
        return row

    def _nmt(self, msg: can.Message, now: float) -> None:
        row = self._row("NMT", None, NMT_ID, now)
        data = bytes(msg.data)
        if len(data) != 2:
            row.e2e = DropReason.WRONG_LENGTH.value
            row.drops[row.e2e] += 1
            self.drops[row.e2e] += 1
            return
        try:
            name = NmtCommand(data[0]).name.lower()
        except ValueError:
            name = f"0x{data[0]:02X}"
        target = "all" if data[1] == 0 else str(data[1])
        row.values = {"Command": name, "Node": target}
        self.nmt_commands[f"{name} {target}"] += 1

    def _count_bits(self, msg: can.Message, now: float) -> None:
        try:
            if msg.is_fd:  # the data phase at the data bitrate, in nominal bit times
                arb, data = fd_frame_bits(len(msg.data), msg.is_extended_id)
                bits = arb + round(data * self.bitrate / self.data_bitrate)
            else:
                bits = exact_frame_bits(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
        except (ValueError, TypeError):
            bits = 0
        self._all_bits += bits
        if self.window_s is None:
            return
        self._bits.append((now, bits))
        self._bits_sum += bits
        self._expire_bits(now)

    def _expire_bits(self, now: float) -> None:
        window = self.window_s
        if window is None:
            return
        while self._bits and self._bits[0][0] < now - window:
            self._bits_sum -= self._bits.popleft()[1]

    # -- figures out ----------------------------------------------------------------------------

    def bus_load(self, now: float | None = None) -> float:
        """Wire busy time over the window (a log: over its span) as a fraction of the bitrate."""
        now = self.now if now is None else now
        if self.first is None:
            return 0.0
        if self.window_s is None:
            span = self.now - self.first
            return self._all_bits / self.bitrate / span if span > 0 else 0.0
        self._expire_bits(now)
        span = min(self.window_s, now - self.first)
        return self._bits_sum / self.bitrate / span if span > 0 else 0.0

    def table(
        self, now: float | None = None, sort: str = "id", text_filter: str = ""
    ) -> list[tuple[Row, float]]:
        """``(row, rate)`` of every row that matches ``text_filter``, sorted by ``sort``
        (``id``: frame id, ``node``, ``rate``: fastest first, ``drops``: most first); the
        filter's words as :meth:`Row.matches` takes them."""
        now = self.now if now is None else now
        rows = [(r, r.rate(now, self.window_s)) for r in self.rows.values()]
        if text_filter:
            words = text_filter.lower().split()
            rows = [(r, rate) for r, rate in rows if r.matches(words)]
        keys = {
            "id": lambda e: (e[0].frame_id, e[0].key),
            "node": lambda e: (e[0].key[1], e[0].frame_id),
            "rate": lambda e: (-e[1], e[0].frame_id),
            "drops": lambda e: (-sum(e[0].drops.values()), e[0].frame_id),
        }
        rows.sort(key=keys.get(sort, keys["id"]))
        return rows

    def nodes(self) -> list[int]:
        return sorted({r.node for r in self.rows.values() if r.node is not None} | set(self.nmt))


# ---------------------------------------------------------------------------------- SecOC
class SecocWatch:
    """Verifies the secured frames of a [security] run for the monitor (``--key-file``).

    It holds the keys of the file and listens as the parties do: a node's endpoint per node
    verifies the Syncs (the freshness reference) and its Meas, the simulator's endpoint every
    node's Est, Cmd and Diag. Its epoch starts from the keys' stored one on this machine (as a
    ``bess-hil node``'s) and follows the simulator's authenticated Syncs. The nodes are those
    the key file has a link key for.
    """

    def __init__(self, profile: str, keys: Any, node_ids: Iterable[int] | None = None) -> None:
        from dbc.secoc.endpoint import SecocEndpoint
        from dbc.secoc.freshness import current_epoch

        if node_ids is None:
            node_ids = sorted(
                int(m.group(1)) for n in keys.ids() if (m := re.fullmatch(r"link\.(\d+)", n))
            )
        self.node_ids = list(node_ids)
        epoch = current_epoch(keys.fingerprints())
        self.sim = SecocEndpoint(profile, keys, node_id=None, node_ids=self.node_ids, epoch=epoch)
        self.nodes = {
            n: SecocEndpoint(profile, keys, node_id=n, node_ids=self.node_ids, epoch=epoch)
            for n in self.node_ids
        }
        codec = get_codec()
        self._sync_id = codec.frame_id("Sync")
        self._meas = {codec.frame_id("Meas", n): n for n in self.node_ids}

    def verify(self, msg: can.Message) -> tuple[can.Message | None, str]:
        """``(plain frame or None, MAC state)``: ``ok``, ``-`` (not secured) or the drop."""
        fid = msg.arbitration_id
        if not self.sim.handles(fid):
            return msg, "-"
        if fid == self._sync_id:
            results = [(ep, self._one(ep, msg)) for ep in self.nodes.values()]
            for ep, (plain, _) in results:
                if plain is not None:
                    self.sim.epoch = ep.epoch
                    tick = int(self.sim.codec.decode(plain).signals["Tick"])
                    self.sim.start_tick(tick)
                    return plain, "ok"
            return None, results[0][1][1] if results else "bad_mac"
        node = self._meas.get(fid)
        endpoint = self.nodes[node] if node is not None else self.sim
        return self._one(endpoint, msg)

    @staticmethod
    def _one(endpoint: Any, msg: can.Message) -> tuple[can.Message | None, str]:
        before = Counter(endpoint.drops)
        plain = endpoint.verify(msg)
        if plain is not None:
            return plain, "ok"
        grown = [k for k, v in endpoint.drops.items() if v > before.get(k, 0)]
        return None, grown[0] if grown else "not_verified"


# ---------------------------------------------------------------------------------- text
#: The table's columns (MAC only with SecOC).
COLUMNS = ("ID", "Message", "Frames", "Rate/s", "Counter", "E2E", "MAC", "Drops", "Last values")


def columns(secoc: bool) -> tuple[str, ...]:
    return COLUMNS if secoc else tuple(c for c in COLUMNS if c != "MAC")


def cells(row: Row, rate: float, secoc: bool) -> tuple[str, ...]:
    """One table row as text, in :func:`columns`' order."""
    drops = ", ".join(f"{k} {v}" for k, v in sorted(row.drops.items())) or "0"
    out = [
        f"0x{row.frame_id:03X}",
        row.label(),
        str(row.count),
        f"{rate:.2f}" if rate < 10 else f"{rate:.1f}" if rate < 100 else f"{rate:.0f}",
        "-" if row.counter is None else str(row.counter),
        row.e2e,
        row.mac,
        drops,
        row.values_text(),
    ]
    if not secoc:
        del out[6]
    return tuple(out)


def status_lines(model: MonitorModel, now: float, where: str) -> list[str]:
    """The lines above the table: source, frames, bus load, drops by reason, NMT states."""
    window = "the log" if model.window_s is None else f"{model.window_s:g} s"
    drops = ", ".join(f"{k} {v}" for k, v in sorted(model.drops.items())) or "none"
    nmt = ", ".join(f"{n} {model.nmt.get(n, '-')}" for n in model.nodes()) or "-"
    lines = [
        f"{where} | {model.frames} frames | bus load {100 * model.bus_load(now):.2f} % "
        f"over {window} at {model.bitrate / 1000:g} kbit/s | drops: {drops}",
        f"NMT: {nmt}",
    ]
    if model.nmt_commands:
        seen = ", ".join(f"{k} x{v}" for k, v in sorted(model.nmt_commands.items()))
        lines.append(f"NMT commands: {seen}")
    return lines


def format_screen(
    model: MonitorModel, now: float, where: str, sort: str = "id", text_filter: str = ""
) -> str:
    """The whole view as plain text (a monitor whose output is not a terminal)."""
    secoc = model.secoc is not None
    head = columns(secoc)
    body = [cells(r, rate, secoc) for r, rate in model.table(now, sort, text_filter)]
    widths = [max([len(h)] + [len(b[i]) for b in body]) for i, h in enumerate(head)]
    lines = status_lines(model, now, where)
    lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths)).rstrip() for b in body]
    return "\n".join(lines)
