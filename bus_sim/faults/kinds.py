"""Faults the bus simulator applies: random frame loss, deterministic by construction.

The kinds, their parameters and windows are the scenario's (hil_scenarios/faults.py): the
loader parses every ``[[faults]]`` row once into a :class:`hil_scenarios.model.FaultSpec` on
``scenario.fault_specs`` (typed parameters, window in ticks [k0, k1)); the classes here take
those specs and parse nothing.

``frame_loss`` (params ``rate`` in [0, 1), ``seed`` int, optional ``node``; window
``t_start_h`` .. ``t_end_h``, in ticks) is applied on both sides of the bus:

* the simulator does not send a ``Meas`` frame with probability ``rate``
  (:class:`MeasLoss`, one numpy Generator per fault seeded from ``(seed, 0)``, one draw per
  Meas frame of the window, in the order the simulator builds them);
* a node does not receive a frame it listens to with probability ``rate``
  (:class:`RxLoss`, asked by the node's bus layer, :class:`bus_sim.core.faultbus.NodeFaultLayer`). The frame is on
  the bus and in the log; only that receiver misses it. One Generator per (fault, node,
  frame id), seeded from ``(seed, node, frame id)``, one draw per received frame of that id.
  The frames of one sender reach a receiver in the order they were sent, so the draws do
  not depend on how the threads interleave and two runs lose the same frames.

``Sync`` frames are never lost: they are the lockstep clock, and a node that misses one
sends no ``Cmd``, which costs the simulator its wall-clock reply timeout per miss. A node's
window is judged by the tick of the last Sync it handled. With ``node`` given, only that
node's Meas frames and receptions are hit; without, every node's.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import can
import numpy as np

from dbc.codec import get_codec
from hil_scenarios.faults import FAULT_PARAMS, MESSAGES, of_kinds
from hil_scenarios.model import FaultSpec

__all__ = [
    "FAULT_PARAMS",
    "MESSAGES",
    "NODE_TX_KINDS",
    "SIM_KINDS",
    "FaultSpec",
    "MeasLoss",
    "NodeFaults",
    "RxLoss",
    "SimFaults",
    "fault_specs",
    "loss_specs",
]


def fault_specs(scenario, kinds: Iterable[str] | None = None) -> list[FaultSpec]:
    """The scenario's faults of ``kinds`` (default all), as the loader parsed and checked
    them (``scenario.fault_specs``; nothing is parsed here)."""
    return of_kinds(scenario, kinds)


def loss_specs(scenario) -> list[FaultSpec]:
    """The scenario's frame_loss faults (``params``: :class:`hil_scenarios.faults.FrameLoss`)."""
    return of_kinds(scenario, ("frame_loss",))


class MeasLoss:
    """Simulator side: which Meas frames are not sent."""

    def __init__(self, scenario) -> None:
        self.specs = loss_specs(scenario)
        self.rngs = [np.random.default_rng([s.params.seed, 0]) for s in self.specs]
        self.lost = 0

    def drop(self, tick: int, node_id: int) -> bool:
        """Whether ``node_id``'s Meas frame of ``tick`` is lost."""
        out = False
        for spec, rng in zip(self.specs, self.rngs):
            if spec.active(tick) and spec.hits(node_id) and rng.random() < spec.params.rate:
                out = True
        self.lost += out
        return out


class RxLoss:
    """Node side: called with a received frame and the node (``last_tick``); False loses it."""

    def __init__(self, scenario, node_id: int) -> None:
        self.specs = [s for s in loss_specs(scenario) if s.hits(node_id)]
        self.node_id = node_id
        self.sync_id = get_codec().frame_id("Sync")
        self._rngs: dict[tuple[int, int], np.random.Generator] = {}
        self.lost: Counter[int] = Counter()  # by frame id

    def __bool__(self) -> bool:
        return bool(self.specs)

    def __call__(self, msg: can.Message, node) -> bool:
        fid = msg.arbitration_id
        if fid == self.sync_id:
            return True
        tick = node.last_tick if node.last_tick is not None else 0
        keep = True
        for i, spec in enumerate(self.specs):
            rng = self._rngs.get((i, fid))
            if rng is None:
                seed = [spec.params.seed, self.node_id, fid]
                rng = self._rngs[(i, fid)] = np.random.default_rng(seed)
            if rng.random() < spec.params.rate and spec.active(tick):
                keep = False
        if not keep:
            self.lost[fid] += 1
        return keep


# ============================================================================ more fault kinds
#
# Node side (:class:`NodeFaults`, applied by the node's bus layer,
# :class:`bus_sim.core.faultbus.NodeFaultLayer`, and by the re-run):
#
#   reboot          the node's state is reset (``node.reset()``; the bus layer sends the node a
#                   CANopen NMT reset command: BmsNode.reset(), z = 0, nothing heard) when its
#                   Meas frame of the first tick at or after t_start_h arrives (or, if that
#                   Meas frame is lost, its Sync); it answers from that tick on as a fresh node.
#   stuck_estimate  the node's Est frames repeat an old value (``power``, ``soc``; default the
#                   values of its last Est frame before the window) with a correct counter and
#                   CRC; its own estimator and its Cmd follow its true estimate.
#   frozen_counter  the alive counter of the node's frames (``messages``) stops at the value of
#                   the last frame before the window; CRC correct (receivers: repeated_counter).
#   bad_crc         the CRC byte of the node's frames is XORed with ``mask`` (default 0xFF).
#   corrupt         with probability ``rate`` per frame, ``bits`` (default 1) distinct bits of
#                   the 64 are flipped (numpy Generator seeded from (seed, node, fault index)).
#   wrong_dlc       the node's frames are sent with ``dlc`` data bytes (0..7, default 6;
#                   truncated).
#   delay           the Est frames of the node (of every node without ``node``) reach its
#                   neighbours ``ticks`` periods late (1..14), plus 0..``jitter`` more per frame
#                   (seeded from (seed, sender)); a frame never overtakes an earlier one. The
#                   receivers hold them (the frame is in the log when it was sent) and hand a
#                   frame sent in tick k to the node right after the node's Sync(k + d), as
#                   if it had arrived in tick k + d. 14 is the limit: the alive counter repeats
#                   every 16 ticks.
#
#   frozen_counter, bad_crc, corrupt and wrong_dlc take ``messages`` (default ["Est"]; any of
#   "Est", "Cmd", "Diag": the node frames with E2E fields) and bad_crc, corrupt and wrong_dlc
#   a ``rate`` (probability per frame, default 1) and ``seed``. Without ``node`` they hit every node. A node's window is
#   judged by the tick of the Sync it answers. Several faults on one node apply in file order.
#
# Simulator side (:class:`SimFaults`, frames the simulator's bus layer sends first in a tick, after
# the ``inject`` hook's frames, so the receive order stays deterministic):
#
#   babble          ``count`` frames per tick (1..1000, default 20) on id ``id`` (default 0x080,
#                   the highest-priority id of the bus), ``data`` (hex, default 8 x FF),
#                   from the babbling ``node`` (for the record).
#   spoof           the spoofing ``node``'s Est frame of the previous tick sent again under node
#                   ``as_node``'s Est id: with ``crc = "own"`` (default) unchanged, as a node
#                   configured with the wrong node-ID sends it (the E2E data ID is the frame id,
#                   so receivers see bad_crc); with ``crc = "valid"`` with the CRC recomputed
#                   for the victim's id, as a deliberate forgery: its counter is the one the
#                   victim's last frame already used, so receivers drop it as repeated_counter.

NODE_TX_KINDS = ("stuck_estimate", "frozen_counter", "bad_crc", "corrupt", "wrong_dlc")
SIM_KINDS = ("babble", "spoof")


def _with_data(msg: can.Message, data: bytes | bytearray) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        dlc=len(data),
        data=bytes(data),
        check=False,
    )


class NodeFaults:
    """The node-side faults of one node: ``rx`` and ``tx`` hooks for a NodeAgent.

    ``applied`` counts the frames each fault changed, by (fault kind, message kind);
    ``held`` the frames delayed; ``rebooted`` the tick of the reboot (None before it).
    """

    def __init__(self, scenario, node_id: int) -> None:
        from dbc.e2e import e2e_crc

        self._crc = e2e_crc
        self.codec = get_codec()
        self.node_id = node_id
        specs = fault_specs(scenario)
        self.tx_specs = [s for s in specs if s.kind in NODE_TX_KINDS and s.hits(node_id)]
        self.reboots = [s for s in specs if s.kind == "reboot" and s.node == node_id]
        neighbours = scenario.neighbours(node_id)
        self.delays: dict[int, FaultSpec] = {}  # Est id of a delayed neighbour -> its fault
        for s in specs:
            if s.kind == "delay":
                for j in neighbours:
                    if s.hits(j):
                        self.delays.setdefault(self.codec.frame_id("Est", j), s)
        self._kind_of = {self.codec.frame_id(k, node_id): k for k in MESSAGES}
        self._rngs = {  # stuck_estimate and frozen_counter draw nothing: seed 0
            s.index: np.random.default_rng([getattr(s.params, "seed", 0), node_id, s.index])
            for s in self.tx_specs
        }
        self._delay_rngs = {
            fid: np.random.default_rng([s.params.seed, fid]) for fid, s in self.delays.items()
        }
        self._stuck: dict[int, tuple[float, float]] = {}
        self._frozen: dict[tuple[int, str], int] = {}
        self._last_counter: dict[str, int] = {}
        self._last_est: tuple[float, float] | None = None
        self._held: list[tuple[int, int, can.Message]] = []  # (release tick, seq, frame)
        self._last_release: dict[int, int] = {}
        self._seq = 0
        self.sync_id = self.codec.frame_id("Sync")
        self.meas_id = self.codec.frame_id("Meas", node_id)
        self.applied: Counter[tuple[str, str]] = Counter()
        self.held = 0
        self.rebooted: int | None = None
        self._reboot_done: set[int] = set()

    def __bool__(self) -> bool:
        return bool(self.tx_specs or self.reboots or self.delays)

    # ------------------------------------------------------------------ receive side
    def rx(self, msg: can.Message, node):
        """Generator of the frames to hand to ``node`` for ``msg``: ``msg`` passes, nothing holds
        it back, more frames release held ones; each is handled before the generator resumes."""
        fid = msg.arbitration_id
        if fid == self.meas_id or fid == self.sync_id:
            # the tick this Meas or Sync belongs to (a lost Meas: the Sync reboots the node)
            nxt = 0 if node.last_tick is None else node.last_tick + 1
            for s in self.reboots:
                if s.index not in self._reboot_done and 0 < s.k0 <= nxt:
                    self._reboot_done.add(s.index)
                    node.reset()
                    self.rebooted = nxt
            yield msg
            if fid == self.sync_id and self._held:
                yield from self._release(node.last_tick)
            return
        spec = self.delays.get(fid)
        if spec is None or node.last_tick is None:
            yield msg
            return
        last = node.last_tick
        c = msg.data[1] & 0xF if len(msg.data) > 1 else None
        k = last + 1 if c == (last + 1) & 0xF else last  # the tick it was sent in
        d = 0
        if spec.active(k):
            d = spec.params.ticks
            if spec.params.jitter:
                d += int(self._delay_rngs[fid].integers(0, spec.params.jitter + 1))
        release = max(k + d, self._last_release.get(fid, k + d))
        if release <= last or (d == 0 and release == k and not self._pending(fid)):
            yield msg  # on time (the node's own early/late rule applies)
            return
        self._last_release[fid] = release
        self._held.append((release, self._seq, msg))
        self._seq += 1
        self.held += 1

    def _pending(self, fid: int) -> bool:
        return any(m.arbitration_id == fid for _, _, m in self._held)

    def _release(self, tick: int | None):
        if tick is None:
            return
        due = sorted(h for h in self._held if h[0] <= tick)
        if not due:
            return
        self._held = [h for h in self._held if h[0] > tick]
        for _, _, m in due:
            yield m

    # ------------------------------------------------------------------ transmit side
    def tx(self, frames: list[can.Message], node) -> list[can.Message]:
        """The frames ``node`` sends, with this node's faults applied."""
        tick = node.last_tick
        out = []
        for msg in frames:
            kind = self._kind_of.get(msg.arbitration_id)
            if kind is None or len(msg.data) != 8:
                out.append(msg)
                continue
            for s in self.tx_specs:
                if not s.active(tick):
                    continue
                new = self._apply(s, kind, msg)
                if new is not msg:
                    self.applied[(s.kind, kind)] += 1
                    msg = new
                    if len(msg.data) != 8:
                        break
            if len(msg.data) == 8:
                self._last_counter[kind] = msg.data[1] & 0xF
            if kind == "Est" and not any(
                s.kind == "stuck_estimate" and s.active(tick) for s in self.tx_specs
            ):
                try:
                    sig = self.codec.decode(msg).signals
                    self._last_est = (sig["PowerEstimate"], sig["SocEstimate"])
                except Exception:  # noqa: BLE001 - a frame another fault already broke
                    pass
            out.append(msg)
        return out

    def _apply(self, s: FaultSpec, kind: str, msg: can.Message) -> can.Message:
        p = s.params
        fid = msg.arbitration_id
        if s.kind == "stuck_estimate":
            if kind != "Est":
                return msg
            if s.index not in self._stuck:
                sig = self.codec.decode(msg).signals
                last = self._last_est or (sig["PowerEstimate"], sig["SocEstimate"])
                self._stuck[s.index] = (
                    last[0] if p.power is None else p.power,
                    last[1] if p.soc is None else p.soc,
                )
                if self._last_est is None:
                    return msg  # the first frame of the window is the value it sticks at
            power, soc = self._stuck[s.index]
            counter = msg.data[1] & 0xF
            return self.codec.encode(
                "Est", self.node_id, {"PowerEstimate": power, "SocEstimate": soc}, counter=counter
            )
        if kind not in p.messages:
            return msg
        if s.kind == "frozen_counter":
            key = (s.index, kind)
            if key not in self._frozen:
                self._frozen[key] = self._last_counter.get(kind, msg.data[1] & 0xF)
            data = bytearray(msg.data)
            data[1] = (data[1] & 0xF0) | self._frozen[key]
            data[0] = self._crc(fid, data)
            return _with_data(msg, data)  # counted even where the tick's counter matches
        rng = self._rngs[s.index]
        if p.rate < 1.0 and rng.random() >= p.rate:
            return msg
        data = bytearray(msg.data)
        if s.kind == "bad_crc":
            data[0] ^= p.mask
        elif s.kind == "corrupt":
            for bit in rng.choice(64, size=p.bits, replace=False):
                data[int(bit) // 8] ^= 1 << (int(bit) % 8)
        elif s.kind == "wrong_dlc":
            data = data[: p.dlc]
        return _with_data(msg, data)


class SimFaults:
    """Simulator-side faults (babble, spoof): frames to send at the start of a tick.

    ``sent`` counts them by fault kind.
    """

    def __init__(self, scenario) -> None:
        from dbc.e2e import e2e_crc

        self._crc = e2e_crc
        self.codec = get_codec()
        self.specs = fault_specs(scenario, SIM_KINDS)
        self._est_ids = {
            s.index: self.codec.frame_id("Est", s.node) for s in self.specs if s.kind == "spoof"
        }
        self._last: dict[int, can.Message] = {}  # spoofer's Est id -> its last Est frame
        self.sent: Counter[str] = Counter()

    def __bool__(self) -> bool:
        return bool(self.specs)

    def frames(self, tick: int) -> list[can.Message]:
        out: list[can.Message] = []
        for s in self.specs:
            if not s.active(tick):
                continue
            p = s.params
            if s.kind == "babble":
                out += [
                    can.Message(arbitration_id=p.id, data=p.data, is_extended_id=False)
                    for _ in range(p.count)
                ]
                self.sent["babble"] += p.count
            else:
                src = self._last.get(self._est_ids[s.index])
                if src is None:
                    continue
                victim = self.codec.frame_id("Est", p.as_node)
                data = bytearray(src.data)
                if p.crc == "valid" and len(data) == 8:
                    data[0] = self._crc(victim, data)
                out.append(can.Message(arbitration_id=victim, data=data, is_extended_id=False))
                self.sent["spoof"] += 1
        return out

    def observe(self, replies: list[can.Message]) -> None:
        """The nodes' frames of the tick just run (the spoofers' Est frames are kept)."""
        if not self._est_ids:
            return
        wanted = set(self._est_ids.values())
        for m in replies:
            if m.arbitration_id in wanted:
                self._last[m.arbitration_id] = m
