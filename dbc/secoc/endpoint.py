"""One party's SecOC layer: protect the frames it sends, verify the frames it receives.

A :class:`SecocEndpoint` sits between a party (a node, or the simulator) and the wire. Inside,
frames keep the plain layout of ``dbc/bess_hil.dbc`` (CRC and alive counter), so the node and
the engine are unchanged; on the wire they have the secured layout of the profile
(:mod:`dbc.secoc_layout`). :meth:`protect` turns a plain frame into the secured one (MAC under
the sender's key, freshness from the tick); :meth:`verify` rebuilds the freshness value,
checks the MAC and the freshness, and returns the plain frame, or ``None`` with the drop counted
in :attr:`drops`:

- ``bad_mac``: the MAC does not match (forged, spoofed or damaged);
- ``stale_freshness``: the MAC matches an older freshness value (a replayed frame: a frame of
  an earlier tick, probed up to :data:`REPLAY_PROBES` windows back, or of an earlier epoch), or
  the freshness value is not above the last one accepted from that data ID (a repeated frame);
- ``wrong_length``: not the secured frame's length or frame format.

The alive counter (one rule in every profile and mode, :mod:`dbc.e2e`): it numbers the
sender's transmission slots of that data ID, mod 16. A message sent every tick (Meas, Cmd,
periodic Est) has a slot per tick, so its counter is the tick mod 16; an event-triggered Est
has a slot per frame it sends, so its counter is the number of Est frames sent before it. Where
the secured layout keeps the counter (fd) it is carried and authenticated; where it gives the
counter up (classic Est, Meas, Cmd) :meth:`verify` rebuilds it: the tick from the freshness
value for a per-tick message, and for a ``counted`` kind (event-triggered Est) the count of
frames of that data ID this endpoint authenticated (the sender's count unless a frame of it was
lost on the wire: then one behind, a step of 1 where the sender made 2; a repeated or replayed
frame never reaches that count, the freshness value refuses it first).

The endpoint keeps its freshness state across a node reboot (it is the SecOC module's, not the
application's); :meth:`state` and ``restore=`` model a power cycle that keeps only the epoch and
the last Sync tick (non-volatile memory): frames of ticks up to that Sync are refused after it.
"""

from __future__ import annotations

import hmac
from collections import Counter
from collections.abc import Iterable
from typing import Any

import can

from dbc.codec import Codec, get_codec
from dbc.e2e import e2e_crc
from dbc.errors import DecodeError
from dbc.layout import RUN_END_ID
from dbc.secoc import keys as K
from dbc.secoc.cmac import Authenticator, mac_input
from dbc.secoc.freshness import rebuild, rebuild_wide
from dbc.secoc_layout import NMT_ID, Secured, secured

#: Windows of ticks probed behind the current one to tell a replayed frame from a forged one.
REPLAY_PROBES = 4
#: New epochs a node tries on a Sync it cannot verify (the simulator restarted).
EPOCH_PROBES = 3
BAD_MAC = "bad_mac"
STALE = "stale_freshness"
WRONG_LENGTH = "wrong_length"


class _Field:
    """A secured message's packing plan: payload signals as (name, shift, mask, a, b, top, sna,
    integer), value = (raw + b) / a."""

    def __init__(self, sec: Secured) -> None:
        self.sec = sec
        self.length = sec.message.length
        self.mac_mask = ((1 << sec.mac_bits) - 1) << sec.mac_start
        self.fields = []
        for s in sec.payload:
            integer = s.scale == 1 and s.offset == 0
            a = 1 if integer else round(1 / s.scale)
            b = 0 if integer else round(s.offset / s.scale)
            mask = (1 << s.length) - 1
            top = mask - 1 if s.sna else mask
            self.fields.append((s.name, s.start, mask, a, b, top, mask if s.sna else None, integer))


class SecocEndpoint:
    """The SecOC layer of node ``node_id`` (``None``: the simulator); see the module docstring.

    ``keys``: the party's key ring (:mod:`dbc.secoc.keys`); ``node_ids``: the run's nodes;
    ``neighbours``: the node's neighbours (whose Est it verifies); ``epoch``: the simulator's
    epoch (a node starts from its stored epoch and adopts a newer one from an authenticated
    Sync); ``counted``: message kinds whose alive counter counts the frames sent (``("Est",)``
    with event-triggered Est), rebuilt by counting where the layout does not carry it.
    """

    def __init__(
        self,
        profile: str,
        keys: K.KeyRing,
        *,
        node_id: int | None,
        node_ids: Iterable[int],
        neighbours: Iterable[int] = (),
        epoch: int = 0,
        restore: dict | None = None,
        codec: Codec | None = None,
        counted: Iterable[str] = (),
    ) -> None:
        self.profile = profile
        self.keys = keys
        self.node_id = node_id
        self.codec = codec or get_codec()
        self.spec = secured(profile)
        self.drops: Counter[str] = Counter()
        self.accepted = 0
        self.protected = 0
        self.saturated = 0  # values outside a narrower secured signal, sent saturated
        self.epoch = epoch
        self.sync_tick: int | None = None
        self.tick: int | None = None  # the simulator's current tick (start_tick)
        self._floor: tuple[int, int, int] = (-1, -1, -1)
        if restore is not None:
            self.epoch = int(restore["epoch"])
            if restore.get("sync_tick") is not None:
                self.sync_tick = int(restore["sync_tick"])
                self._floor = (self.epoch, self.sync_tick, 255)
        self._last: dict[int, tuple[int, int, int]] = {}
        self._last_tx: dict[int, tuple[int, int, int]] = {}
        self._counted = frozenset(counted)
        self._rx_count: dict[int, int] = {}  # data ID -> rebuilt counter of its last frame
        c = self.codec
        # (a DBC without the sensor frames: they are not secured because they are not sent)
        self._plans: dict[str, _Field] = {
            k: _Field(s)
            for k, s in self.spec.items()
            if s.secured and (k in c.messages or k in ("Sync", "Nmt", "RunEnd"))
        }
        ids = sorted(node_ids)
        nbrs = set(neighbours)
        tx: dict[int, tuple[str, int | None, str]] = {}
        rx: dict[int, tuple[str, int | None, str]] = {}
        sim = node_id is None
        # the simulator's own frames, under the network key: Sync, NMT and the end of the run
        own = {"Sync": c.frame_id("Sync"), "Nmt": NMT_ID, "RunEnd": RUN_END_ID}
        for kind in self._plans:
            if kind in own:
                (tx if sim else rx)[own[kind]] = (kind, None, K.SYNC_KEY)
                continue
            for n in ids:
                fid = c.frame_id(kind, n)
                if kind == "Est":
                    entry = (kind, n, K.est_key(n))
                    if sim or n in nbrs:
                        rx[fid] = entry
                    if n == node_id:
                        tx[fid] = entry
                elif kind in ("Meas", "Sense"):  # the simulator's, per link
                    if sim:
                        tx[fid] = (kind, n, K.link_key(n))
                    elif n == node_id:
                        rx[fid] = (kind, n, K.link_key(n))
                elif sim:
                    rx[fid] = (kind, n, K.link_key(n))
                elif n == node_id:
                    tx[fid] = (kind, n, K.link_key(n))
        self._tx = {f: (k, n, keys.auth(name)) for f, (k, n, name) in tx.items()}
        self._rx = {f: (k, n, keys.auth(name)) for f, (k, n, name) in rx.items()}
        self._secured_ids = {c.frame_id(k, n) for k in self._plans if k not in own
                             for n in range(1, 128)} | set(own.values())  # fmt: skip
        self._own: dict[tuple[int, bytes], can.Message] = {}

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        """What survives a power cycle (non-volatile memory): epoch and last Sync tick."""
        return {"epoch": self.epoch, "sync_tick": self.sync_tick}

    def start_tick(self, tick: int) -> None:
        """The simulator starts ``tick`` (the freshness of what it sends next)."""
        self.tick = tick

    def _ref(self) -> int:
        ref = self.tick if self.node_id is None else self.sync_tick
        return -1 if ref is None else ref

    # ------------------------------------------------------------------ send
    def protect(self, msg: can.Message) -> can.Message | None:
        """The secured frame for plain ``msg`` (unsecured kinds and foreign ids unchanged);
        ``None`` when its freshness would repeat (counted in ``drops['tx_stale']``)."""
        fid = msg.arbitration_id
        entry = self._tx.get(fid)
        if entry is None or msg.is_extended_id or msg.is_remote_frame:
            return msg
        kind, _node, auth = entry
        plan = self._plans[kind]
        damaged = False
        seq = 0
        values: dict[str, Any]
        if kind == "Nmt":
            if len(msg.data) != 2:
                return msg
            values = {"Command": msg.data[0], "NodeId": msg.data[1]}
            tick = self._ref()
        elif kind == "RunEnd":  # its Tick is its freshness (the last tick of the run)
            if len(msg.data) != 8:  # not the plain frame: out as it is, receivers drop it
                return msg
            values = {"Reason": msg.data[4]}
            tick = int.from_bytes(bytes(msg.data[0:4]), "little")
        else:
            data = bytearray(msg.data)
            if len(data) != self.codec.messages[kind].length:
                return msg  # a wrong-DLC frame goes out as it is: receivers drop it by length
            try:
                d = self.codec.decode(msg)
            except DecodeError:
                if not self.codec.messages[kind].e2e:
                    return msg
                damaged = True  # an E2E-damaged frame (a fault) goes out with a wrong MAC
                data[0] = e2e_crc(fid, data)
                d = self.codec.decode(
                    can.Message(arbitration_id=fid, data=data, is_extended_id=False)
                )
            values = dict(d.signals)
            if kind == "Sync":
                tick = int(values["Tick"])
                values["Tick"] = tick % (1 << _tick_bits(plan.sec))  # the truncated tick
            else:
                tick = self._ref()
                if "AliveCounter" in (s.name for s in plan.sec.payload):
                    values["AliveCounter"] = d.counter
        fv = (self.epoch, tick, seq)
        last = self._last_tx.get(fid)
        if kind == "Nmt" and last is not None and last[:2] == fv[:2]:
            fv = (self.epoch, tick, last[2] + 1)
        if (last is not None and fv <= last) or fv[2] >= 1 << plan.sec.seq_bits:
            self.drops["tx_stale"] += 1
            return None
        self._last_tx[fid] = fv
        out = self._pack(plan, fid, auth, values, fv, damaged)
        out.timestamp = msg.timestamp
        out.channel = msg.channel
        self.protected += 1
        self._own[(fid, bytes(out.data))] = msg
        if len(self._own) > 4096:  # frames never taken back by own(): forget the oldest
            del self._own[next(iter(self._own))]
        return out

    def _pack(self, plan: _Field, fid, auth: Authenticator, values, fv, damaged=False):
        out, authentic = self.pack_unsigned(plan.sec.kind, fid, values, fv)
        epoch, tick, seq = fv
        mac = auth.truncated(mac_input(fid, authentic, epoch, tick, seq), plan.sec.mac_bits)
        if damaged:
            mac ^= 1
        return self.with_mac(out, plan.sec.kind, mac)

    def pack_unsigned(self, kind: str, fid: int, values, fv) -> tuple[can.Message, bytes]:
        """The secured frame of ``values`` and freshness ``fv`` with the MAC field zero, and
        its authentic bytes (what an attacker without the key can build from the DBC)."""
        plan = self._plans[kind]
        sec = plan.sec
        acc = 0
        epoch, tick, seq = fv
        for name, shift, mask, a, b, top, sna, integer in plan.fields:
            v = values[name] if name != "AliveCounter" else values.get(name, tick & 0xF)
            if v is None:
                raw = sna if sna is not None else 0
            else:
                raw = int(v) if integer else round(v * a) - b
                if raw < 0 or raw > top:
                    self.saturated += 1
                    raw = min(max(raw, 0), top)
            acc |= (raw & mask) << shift
        if sec.fresh_bits:
            acc |= (tick & ((1 << sec.fresh_bits) - 1)) << sec.fresh_start
        if sec.seq_bits:
            acc |= seq << sec.seq_start
        if sec.epoch_bits:
            acc |= (epoch & ((1 << sec.epoch_bits) - 1)) << sec.epoch_start
        authentic = acc.to_bytes(plan.length, "little")
        msg = can.Message(
            arbitration_id=fid, data=authentic, is_extended_id=False, is_fd=sec.fd,
            bitrate_switch=sec.fd,
        )  # fmt: skip
        return msg, authentic

    def with_mac(self, msg: can.Message, kind: str, mac: int) -> can.Message:
        """``msg`` (from :meth:`pack_unsigned`) with ``mac`` in its MAC field."""
        plan = self._plans[kind]
        acc = int.from_bytes(msg.data, "little") | (mac << plan.sec.mac_start)
        msg.data = bytearray(acc.to_bytes(plan.length, "little"))
        return msg

    def keys_auth(self, name: str) -> Authenticator:
        """The authenticator of key ``name`` this party holds (KeyError if it does not)."""
        return self.keys.auth(name)

    def mac_bits(self, kind: str) -> int:
        """The MAC width of ``kind`` in this profile (0: not secured)."""
        plan = self._plans.get(kind)
        return 0 if plan is None else plan.sec.mac_bits

    def sign(self, kind: str, fid: int, values, fv, key: Authenticator) -> can.Message:
        """A frame under ``key`` with freshness ``fv`` (a key holder's frame: the compromised
        node's, or a frame as an earlier run sent it)."""
        return self._pack(self._plans[kind], fid, key, values, fv)

    def own(self, msg: can.Message) -> can.Message | None:
        """The plain frame this endpoint protected into ``msg`` (None: not one of ours)."""
        plain = self._own.pop((msg.arbitration_id, bytes(msg.data)), None)
        if plain is None:
            return None
        return _restamp(plain, msg)

    def plain_of(self, msg: can.Message) -> can.Message | None:
        """The plain frame this endpoint protected into ``msg``, kept for :meth:`own` (None:
        not one of ours); a look only (``bess-hil sim --dut`` reads what the simulator sent)."""
        return self._own.get((msg.arbitration_id, bytes(msg.data)))

    # ------------------------------------------------------------------ receive
    def handles(self, frame_id: int) -> bool:
        """True if ``frame_id`` is secured in this profile (verified here or not ours)."""
        return frame_id in self._secured_ids

    def verify(self, msg: can.Message) -> can.Message | None:
        """The plain frame of secured ``msg``, or ``None`` (dropped and counted; a secured id
        this party does not receive is ignored uncounted). Foreign ids pass unchanged."""
        fid = msg.arbitration_id
        entry = self._rx.get(fid)
        if entry is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            if fid in self._secured_ids and not msg.is_extended_id:
                return None
            return msg
        kind, node, auth = entry
        plan = self._plans[kind]
        sec = plan.sec
        if len(msg.data) != plan.length or bool(msg.is_fd) != sec.fd:
            self.drops[WRONG_LENGTH] += 1
            return None
        acc = int.from_bytes(msg.data, "little")
        mac = (acc & plan.mac_mask) >> sec.mac_start
        authentic = (acc & ~plan.mac_mask).to_bytes(plan.length, "little")
        seq = (acc >> sec.seq_start) & ((1 << sec.seq_bits) - 1) if sec.seq_bits else 0

        def ok(epoch: int, tick: int) -> bool:
            if tick < 0 or epoch < 0:
                return False
            want = auth.truncated(mac_input(fid, authentic, epoch, tick, seq), sec.mac_bits)
            return hmac.compare_digest(want.to_bytes(16, "big"), mac.to_bytes(16, "big"))

        if kind == "Sync":
            return self._verify_sync(msg, plan, acc, ok)
        bits = sec.fresh_bits
        trunc = (acc >> sec.fresh_start) & ((1 << bits) - 1)
        tick = rebuild(trunc, bits, self._ref())
        if not ok(self.epoch, tick) and kind == "Nmt" and self._newer_epoch(trunc, bits, ok):
            tick = rebuild(trunc, bits, -1)  # the master of a new start, before its Sync
        if not ok(self.epoch, tick):
            old = [(self.epoch, tick - j * (1 << bits)) for j in range(1, REPLAY_PROBES + 1)]
            old.append((self.epoch - 1, tick))
            self.drops[STALE if any(ok(e, t) for e, t in old) else BAD_MAC] += 1
            return None
        fv = (self.epoch, tick, seq)
        if fv <= max(self._last.get(fid, self._floor), self._floor):
            self.drops[STALE] += 1
            return None
        self._last[fid] = fv
        self.accepted += 1
        values = self._values(plan, acc)
        if kind == "Nmt":
            plain = can.Message(
                arbitration_id=NMT_ID, data=bytes([values["Command"], values["NodeId"]]),
                is_extended_id=False,
            )  # fmt: skip
        elif kind == "RunEnd":
            data = (tick % 2**32).to_bytes(4, "little") + bytes([values["Reason"], 0, 0, 0])
            plain = can.Message(arbitration_id=RUN_END_ID, data=data, is_extended_id=False)
        else:
            counter = values.pop("AliveCounter", None)
            if counter is None:  # not carried (classic): rebuilt, see the module docstring
                if kind in self._counted:
                    counter = (self._rx_count.get(fid, -1) + 1) & 0xF
                else:
                    counter = tick & 0xF
            self._rx_count[fid] = counter
            plain = self.codec.encode(kind, node, values, counter=counter)
        return _restamp(plain, msg)

    def _newer_epoch(self, trunc: int, bits: int, ok) -> bool:
        """An NMT command of a master that started again (a newer epoch, up to
        :data:`EPOCH_PROBES` ahead) before the node heard its first Sync: it sends it with the
        freshness of its first ticks. Authentic under one: that epoch is adopted (everything
        earlier is stale from now on), True."""
        tick = rebuild(trunc, bits, -1)
        for j in range(1, EPOCH_PROBES + 1):
            if ok(self.epoch + j, tick):
                self.epoch += j
                self._last.clear()
                self._floor = (self.epoch, -1, -1)
                self.sync_tick = None
                return True
        return False

    def _verify_sync(self, msg, plan: _Field, acc: int, ok) -> can.Message | None:
        sec = plan.sec
        tick_sig = next(s for s in sec.payload if s.name == "Tick")
        trunc = (acc >> tick_sig.start) & ((1 << tick_sig.length) - 1)
        wide = tick_sig.length < 32
        if sec.epoch_bits:
            e_trunc = (acc >> sec.epoch_start) & ((1 << sec.epoch_bits) - 1)
            epochs = [rebuild_wide(e_trunc, sec.epoch_bits, self.epoch)]
        else:
            epochs = [self.epoch + j for j in range(EPOCH_PROBES + 1)]
        found = None
        for e in epochs:
            if e == self.epoch and self.sync_tick is not None and wide:
                t = rebuild_wide(trunc, tick_sig.length, self.sync_tick)
            else:
                t = trunc
            if ok(e, t):
                found = (e, t)
                break
        if found is None:
            probes = [(self.epoch - 1, trunc)]
            if self.sync_tick is not None and wide:
                probes.append((self.epoch, rebuild_wide(trunc, tick_sig.length, self.sync_tick)))
            self.drops[STALE if any(ok(e, t) for e, t in probes) else BAD_MAC] += 1
            return None
        epoch, tick = found
        if epoch < self.epoch:
            self.drops[STALE] += 1
            return None
        if epoch == self.epoch and self.sync_tick is not None and tick <= self.sync_tick:
            self.drops[STALE] += 1
            return None
        if epoch > self.epoch:
            self.epoch = epoch  # the simulator restarted: everything earlier is stale
            self._last.clear()
            self._floor = (epoch, -1, -1)
        self.sync_tick = tick
        self.accepted += 1
        values = self._values(plan, acc)
        plain = self.codec.encode(
            "Sync", None, {"Tick": tick % 2**32, "PeriodMs": values["PeriodMs"]}
        )
        return _restamp(plain, msg)

    @staticmethod
    def _values(plan: _Field, acc: int) -> dict[str, Any]:
        values: dict[str, Any] = {}
        for name, shift, mask, a, b, _top, sna, integer in plan.fields:
            raw = (acc >> shift) & mask
            if raw == sna:
                values[name] = None
            elif integer:
                values[name] = raw
            else:
                values[name] = (raw + b) / a
        return values


def _tick_bits(sec: Secured) -> int:
    return next(s.length for s in sec.payload if s.name == "Tick")


def _restamp(plain: can.Message, wire: can.Message) -> can.Message:
    return can.Message(
        timestamp=wire.timestamp,
        arbitration_id=plain.arbitration_id,
        data=plain.data,
        is_extended_id=False,
        is_rx=wire.is_rx,
        channel=wire.channel,
    )
