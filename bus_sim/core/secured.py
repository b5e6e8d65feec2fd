"""SecOC on the bus: each party's endpoint as the outermost fault layer, and the attacks.

A run with ``[security] profile`` other than "off" gets one :class:`SecurityContext`. It wraps
each node's fault layer and the simulator's in a :class:`SecuredLayer`, between the party and
the wire: frames inside keep the plain layout (the node, the engine and the log are
unchanged: the log holds frames as their receivers authenticated them), frames on the wire
have the profile's secured layout (:mod:`dbc.secoc_layout`), so the bus load is the secured
frames'. The attacks (:mod:`bus_sim.faults.attacks`) are sent by the simulator's layer at the start
of a tick, past its endpoint, as a device on the bus would; every attack frame is registered,
and a receiver that accepts one counts it in :attr:`SecurityContext.forged_accepted`.

Keys: from ``key_file`` (the simulator's epoch then from the keys' epoch state,
:func:`dbc.secoc.freshness.next_epoch`, incremented per start whatever path the keys came
through), else simulation keys from ``[security] seed`` (epoch
:data:`dbc.secoc.freshness.SIMULATION_EPOCH`), recorded in the log as simulation-only.

Parties in other processes (``bess-hil node``, :meth:`SecurityContext.for_node`): a node
process holds only its own key share (from the key file, or derived from the seed: a
simulation key depends on the seed and its name only, :func:`dbc.secoc.keys.simulation_keys`)
and starts from its keys' stored epoch (:func:`dbc.secoc.freshness.current_epoch`; it adopts
the simulator's newer one from the first authenticated Sync). It cannot know which frames an
attacker sent, so it records a digest of every frame it accepted with the tick it accepted it
in (:attr:`SecurityContext.accepted_log`, only in a run with attack faults) and reports them
at exit (bus_sim/runners/node_report.py); the simulator, which sent the attacks, counts a
node's acceptance of an attack frame at or after the tick it was sent as a forged frame
accepted (:meth:`SecurityContext.merge_node`). A replayed frame is bit for bit a genuine
earlier one: its genuine acceptance, ticks before the replay, is not counted.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter, defaultdict

import can
import numpy as np

from bms_node.node import NodeConfig
from bms_node.trigger import heartbeat_due
from bus_sim.core.faultbus import FaultLayer
from bus_sim.faults.attacks import attack_specs
from dbc.codec import get_codec
from dbc.e2e import e2e_crc
from dbc.errors import DecodeError
from dbc.layout import RUN_END_ID
from dbc.nmt import NMT_ID
from dbc.secoc import keys as K
from dbc.secoc.endpoint import SecocEndpoint
from dbc.secoc.freshness import SIMULATION_EPOCH, current_epoch, next_epoch
from hil_scenarios.faults import MAX_TICKS_BACK

#: Ticks of wire frames the attacker keeps (the largest ``ticks_back`` a replay may give).
HISTORY_TICKS = MAX_TICKS_BACK


class SecurityContext:
    """The SecOC state of one run: keys, endpoints, attacks and their counts."""

    def __init__(self, scenario, keys: K.KeyRing | None, epoch: int) -> None:
        self.scenario = scenario
        self.profile = scenario.security.profile
        self.keys = keys
        self.epoch = epoch
        self.ids = list(scenario.node_ids)
        self.endpoints: dict[int | None, SecocEndpoint | _Open] = {}
        self.attacks = attack_specs(scenario)
        self.injected: set[tuple[int, bytes]] = set()
        #: digest of an attack frame -> the first tick it was sent in (merge_node)
        self.injected_at: dict[str, int] = {}
        #: simulator-side, with attacks: digest -> ticks the genuine sender sent that frame
        self.genuine: dict[str, list[int]] = {}
        #: node-side: (tick, digest) of every frame accepted, in a run with attacks (for_node)
        self.accepted_log: list[tuple[int, str]] | None = None
        #: what node processes reported (merge_node): SecOC drops, frames checked, lies
        self.remote_drops: Counter[str] = Counter()
        self.remote_checked = 0
        self.remote_lies = 0
        self.remote_nodes = 0
        self.retired: list = []  # endpoints of runs a staying node has ended (renew)
        self.sent: Counter[str] = Counter()  # attack frames sent, by kind
        self.forged_accepted = 0
        self.lies = 0  # Est frames a compromised node sent with its lie
        # event-triggered Est: its alive counter counts the frames sent (dbc.e2e), which
        # the classic layout does not carry: the receivers' endpoints rebuild it by counting
        comm = getattr(scenario, "communication", None)
        self.counted = ("Est",) if comm is not None and comm.event else ()

    @classmethod
    def for_run(cls, scenario, key_file: str | None = None) -> SecurityContext | None:
        """The run's context, or ``None`` with security off."""
        spec = scenario.security
        if not spec.on:
            return cls(scenario, None, 0) if attack_specs(scenario) else None
        names = K.all_keys(scenario.node_ids)
        if key_file is not None:
            keys = K.load_key_file(key_file).subset(names, "the simulator")
            # the epoch belongs to the keys (their fingerprints), not to the file's path
            epoch = next_epoch(keys.fingerprints(), legacy=f"{key_file}.epoch")
        else:
            keys = K.simulation_keys(spec.seed, names)
            epoch = SIMULATION_EPOCH
        return cls(scenario, keys, epoch)

    @classmethod
    def for_node(cls, scenario, nid: int, key_file: str | None = None) -> SecurityContext | None:
        """The context of node ``nid`` alone (a ``bess-hil node`` process): its key share
        only, its keys' stored epoch; ``None`` with security off and no attack fault (see the
        module docstring)."""
        spec = scenario.security
        attacks = bool(attack_specs(scenario))
        if not spec.on:
            if not attacks:
                return None
            ctx = cls(scenario, None, 0)
        else:
            names = K.node_keys(nid, scenario.neighbours(nid))
            if key_file is not None:
                keys = K.load_key_file(key_file).subset(names, f"node {nid}")
                epoch = current_epoch(keys.fingerprints())
            else:
                keys = K.simulation_keys(spec.seed, names)
                epoch = SIMULATION_EPOCH
            ctx = cls(scenario, keys, epoch)
        if attacks:
            ctx.accepted_log = []
        return ctx

    # ------------------------------------------------------------------ parties
    def endpoint(self, nid: int | None) -> SecocEndpoint | _Open:
        ep = self.endpoints.get(nid)
        if ep is None:
            if self.keys is None:
                ep = _Open()
            elif nid is None:
                ep = SecocEndpoint(self.profile, self.keys, node_id=None, node_ids=self.ids,
                                   epoch=self.epoch, counted=self.counted)  # fmt: skip
            else:
                nbrs = self.scenario.neighbours(nid)
                share = self.keys.subset(K.node_keys(nid, nbrs), f"node {nid}")
                ep = SecocEndpoint(self.profile, share, node_id=nid, node_ids=self.ids,
                                   neighbours=nbrs, epoch=self.epoch,
                                   counted=self.counted)  # fmt: skip
            self.endpoints[nid] = ep
        return ep

    def protect_control(self, msg: can.Message) -> can.Message | None:
        """An NMT command of the simulator (the master) as it goes on the wire: authenticated
        under its endpoint (before the first tick with the freshness of tick 0, which a node
        that has heard no Sync yet rebuilds); past the simulator's fault layer."""
        ep = self.endpoint(None)
        if isinstance(ep, SecocEndpoint) and ep.tick is None:
            ep.start_tick(0)
        return ep.protect(msg)

    def control_layer(self) -> FaultLayer:
        """A bus layer for the simulator before its engine runs (the boot-up wait): what it
        sends is :meth:`protect_control`'s, what it receives passes unchanged."""
        return _ControlLayer(self)

    def node_layer(self, inner: FaultLayer, nid: int) -> SecuredLayer:
        return SecuredLayer(inner, self, nid)

    def sim_layer(self, inner: FaultLayer) -> SecuredLayer:
        return SecuredLayer(inner, self, None)

    def verify(
        self, ep: SecocEndpoint | _Open, msg: can.Message, takes: frozenset[int] | None = None
    ) -> can.Message | None:
        """``msg`` through endpoint ``ep``; an accepted attack frame is counted when the
        receiver takes its id (``takes``, None: every id, the simulator)."""
        plain = ep.verify(msg)
        if plain is not None and takes is not None and msg.arbitration_id not in takes:
            return plain  # a frame this node ignores: neither accepted nor forged for it
        if plain is not None and self.injected:
            if (msg.arbitration_id, bytes(msg.data)) in self.injected:
                self.forged_accepted += 1
        if plain is not None and self.accepted_log is not None:
            tick = ep.sync_tick if ep.sync_tick is not None else -1
            self.accepted_log.append((tick, frame_digest(msg)))
        return plain

    def mark_injected(self, msg: can.Message, tick: int) -> None:
        """``msg`` is an attack frame sent at ``tick`` (receivers that accept it count it)."""
        self.injected.add((msg.arbitration_id, bytes(msg.data)))
        self.injected_at.setdefault(frame_digest(msg), tick)

    def merge_node(self, report: dict) -> None:
        """Take in what a node process reported of its SecOC layer at exit
        (bus_sim/runners/node_report.py): its drops by reason, the frames it checked, the
        lies it sent (compromised), and the attack frames it accepted, found by digest among
        those this simulator sent (an acceptance at or after the tick the frame was sent)."""
        self.remote_nodes += 1
        self.remote_drops.update(report.get("drops", {}))
        self.remote_checked += int(report.get("checked", 0))
        self.remote_lies += int(report.get("lies", 0))
        at = self.injected_at
        seen: Counter[str] = Counter()
        for tick, digest in report.get("accepted", ()):
            sent = at.get(digest)
            # attack frames go out at a tick's start, before its Sync: the node is still in
            # the tick before
            if sent is not None and tick >= sent - 1:
                seen[digest] += 1
        for digest, n in seen.items():
            sent = at[digest]
            genuine = sum(1 for k in self.genuine.get(digest, ()) if k >= sent - 1)
            self.forged_accepted += max(n - genuine, 0)  # a genuine copy is no forgery

    def node_report(self, nid: int) -> dict:
        """What a node process reports of its SecOC layer (:meth:`merge_node` reads it)."""
        ep = self.endpoints.get(nid)
        drops = {} if ep is None else dict(ep.drops)
        checked = 0 if ep is None else ep.accepted + sum(ep.drops.values())
        out: dict = {"drops": drops, "checked": checked, "lies": self.lies}
        if self.accepted_log is not None:
            out["accepted"] = [list(x) for x in self.accepted_log]
        return out

    # ------------------------------------------------------------------ reporting
    def drops(self, nid: int | None) -> Counter[str]:
        ep = self.endpoints.get(nid)
        return Counter() if ep is None else Counter(ep.drops)

    def record(self) -> dict:
        """What the log's run metadata records: profile, key source and IDs, epoch. A dict whose
        ``str()`` is its JSON text (the run record's values are strings,
        :class:`bus_sim.logs.runlog.RunLog`): the log holds JSON, not a Python repr."""
        if self.keys is None:
            return JsonRecord({"profile": "off"})
        return JsonRecord({"profile": self.profile, "epoch": self.epoch, **self.keys.record()})

    def summary(self) -> dict:
        """Counts of the run: attack frames sent and accepted, drops by reason, forgery bound."""
        drops: Counter[str] = Counter(self.remote_drops)
        checked = self.remote_checked
        bits = []
        for ep in self.endpoints.values():
            drops.update(ep.drops)
            checked += ep.accepted + sum(ep.drops.values())
        sim = self.endpoints.get(None)
        if sim is not None:
            bits = [sim.mac_bits(k) for k in ("Est", "Cmd", "Meas", "Sync")]
        m = min((b for b in bits if b), default=0)
        sent = sum(self.sent.values())
        guessed = self.sent["forge"] + self.sent["spoof_or_babble"]  # frames with a guessed MAC
        return {
            "profile": self.profile,
            "attack_frames": dict(self.sent),
            "attack_frames_total": sent,
            "forged_accepted": self.forged_accepted,
            "drops": dict(sorted(drops.items())),
            "frames_checked": checked,
            "min_mac_bits": m,
            # chance that any forgery of the run passed, N * 2^-m, N = frames with a guessed MAC
            # x receivers (replays carry a genuine MAC: their freshness refuses them)
            "forgery_bound": (guessed * len(self.ids)) * 2.0**-m if m else None,
            "compromised_lies": self.lies + self.remote_lies,
        }


def frame_digest(msg: can.Message) -> str:
    """A short digest of a frame as it crossed the wire (id and data), hex."""
    raw = msg.arbitration_id.to_bytes(4, "big") + bytes(msg.data)
    return hashlib.blake2b(raw, digest_size=8).hexdigest()


class JsonRecord(dict):
    """A metadata record whose text (``str()``) is JSON: keys in their order, ASCII only."""

    def __str__(self) -> str:
        return json.dumps(self, separators=(", ", ": "))


class _ControlLayer(FaultLayer):
    """See :meth:`SecurityContext.control_layer`."""

    def __init__(self, ctx: SecurityContext) -> None:
        self.ctx = ctx

    def tx(self, msg: can.Message) -> list[can.Message]:
        out = self.ctx.protect_control(msg)
        return [] if out is None else [out]


class SecuredLayer(FaultLayer):
    """``inner`` (a node's or the simulator's fault layer) behind the party's SecOC endpoint."""

    def __init__(self, inner: FaultLayer, ctx: SecurityContext, nid: int | None) -> None:
        self.inner = inner
        self.ctx = ctx
        self.nid = nid
        self.endpoint = ctx.endpoint(nid)
        self.codec = get_codec()
        self.attacker = _Attacker(ctx, self.endpoint) if nid is None else None
        #: the frame ids a node takes in (NMT, Sync, its Meas, its neighbours' Est and
        #: Heartbeat): an attack frame on another id is not one it accepted
        self.takes: frozenset[int] | None = None
        if nid is not None:
            c = self.codec
            nbrs = ctx.scenario.neighbours(nid)
            self.takes = frozenset(
                {NMT_ID, RUN_END_ID, c.frame_id("Sync"), c.frame_id("Meas", nid)}
                | ({c.frame_id("Sense", nid)} if "Sense" in c.messages else set())
                | {c.frame_id(k, j) for j in nbrs for k in ("Est", "Heartbeat")}
            )
        #: a node that stays for the next run (``bess-hil node --stay``): its SecOC endpoint
        #: starts afresh after an authenticated RunEnd (the next run's ticks start at 0 again)
        self.renew_on_run_end = False
        self.liar = None
        if nid is not None:
            for spec in ctx.attacks:
                if spec.kind == "compromised" and spec.node == nid:
                    self.liar = spec

    def __getattr__(self, name: str):
        return getattr(self.inner, name)  # rx_lost, faults, meas_loss, sim_faults, ...

    def __bool__(self) -> bool:
        return True

    def rx(self, msg: can.Message) -> list[can.Message]:
        plain = self.ctx.verify(self.endpoint, msg, self.takes)
        if plain is not None and self.renew_on_run_end and msg.arbitration_id == RUN_END_ID:
            self.renew()
        if self.attacker is not None and plain is not None:
            self.attacker.observe(msg, plain)
            if self.ctx.attacks and (msg.arbitration_id, bytes(msg.data)) not in self.ctx.injected:
                tick = self.attacker.tick
                self.ctx.genuine.setdefault(frame_digest(msg), []).append(tick)
        return [] if plain is None else self.inner.rx(plain)

    def tx(self, msg: can.Message) -> list[can.Message]:
        out = []
        for m in self.inner.tx(msg):
            extra: list[can.Message] = []
            if self.liar is not None:
                m, extra = self._lie(m)
            s = self.endpoint.protect(m)
            if s is not None:
                out.append(s)
            out.extend(extra)
        return out

    def renew(self) -> None:
        """A fresh endpoint for this party (its keys and current epoch; no freshness state):
        the run it belonged to ended (an authenticated RunEnd), the next starts at tick 0. The
        counts of the old one stay in the context's totals."""
        old = self.endpoint
        self.ctx.retired.append(old)
        self.ctx.endpoints.pop(self.nid, None)
        self.endpoint = self.ctx.endpoint(self.nid)
        self.endpoint.epoch = old.epoch

    def start_tick(self, tick: int) -> list[can.Message]:
        self.endpoint.start_tick(tick)
        frames = list(self.inner.start_tick(tick))  # babble / spoof: no key, no MAC
        if frames:
            self.ctx.sent["spoof_or_babble"] += len(frames)
        if self.attacker is not None:
            frames += self.attacker.frames(tick)
        for f in frames:
            self.ctx.mark_injected(f, tick)
        return frames

    def own(self, msg: can.Message) -> can.Message | None:
        """The plain frame of a frame this party put on the wire; an attack frame sent through
        this layer is checked as the simulator receives it (None: dropped)."""
        if self.attacker is not None and self.ctx.attacks:
            if (msg.arbitration_id, bytes(msg.data)) not in self.ctx.injected:
                self.ctx.genuine.setdefault(frame_digest(msg), []).append(self.attacker.tick)
        plain = self.endpoint.own(msg)
        if plain is not None:
            if self.attacker is not None:
                self.attacker.observe(msg, plain)
            return plain
        return self.ctx.verify(self.endpoint, msg)

    def _lie(self, m: can.Message) -> tuple[can.Message, list[can.Message]]:
        spec = self.liar
        assert spec is not None  # tx() calls _lie only with a liar
        tick = self.endpoint.sync_tick
        if not spec.active(tick):
            return m, []
        try:
            d = self.codec.decode(m)
        except DecodeError:
            return m, []
        if d.kind != "Est":
            return m, []
        p = spec.params
        values = dict(d.signals)
        for name, offset in (("PowerEstimate", p.power_offset), ("SocEstimate", p.soc_offset)):
            if values[name] is not None:
                values[name] = min(max(values[name] + offset, -5.0), 5.0)
        assert d.counter is not None  # Est carries an alive counter
        self.ctx.lies += 1
        lie = self.codec.encode("Est", self.nid, values, counter=d.counter)
        extra = []
        victim = p.as_node
        if victim is not None:
            # sending under the victim's key needs keys: security on (the _Open endpoint has none)
            assert isinstance(self.endpoint, SecocEndpoint), "compromised as_node needs keys"
            fid = self.codec.frame_id("Est", victim)
            key = self.endpoint.keys_auth(K.est_key(victim))
            sec = self.endpoint.sign("Est", fid, values, (self.endpoint.epoch, tick, 0), key)
            extra.append(sec)
        return lie, extra


class _Attacker:
    """The attack faults' frames, built from what crosses the simulator's layer (the wire)."""

    def __init__(self, ctx: SecurityContext, ep: SecocEndpoint | _Open) -> None:
        self.ctx = ctx
        self.ep = ep
        self.codec = get_codec()
        self.specs = [s for s in ctx.attacks if s.kind in ("forge", "replay")]
        # one generator per forge (a replay draws nothing: seed 0)
        self.rng = {s.index: np.random.default_rng([getattr(s.params, "seed", 0), s.index])
                    for s in self.specs}  # fmt: skip
        self.tick = -1
        # frame id -> {tick: secured frame}, and the last plain values per frame id
        self.wire: dict[int, dict[int, can.Message]] = defaultdict(dict)
        self.plain: dict[int, dict] = {}
        self.counter: dict[int, int] = {}  # the last genuine alive counter per frame id
        self.history: dict[int, dict[int, dict]] = defaultdict(dict)  # fid -> tick -> values
        self.rho_inf = ctx.scenario.estimator.power.rho_inf if hasattr(
            ctx.scenario.estimator, "power") else 0.005  # fmt: skip
        self._diag_rule: dict[int, tuple] = {}  # node -> (communication, heartbeat_ticks)

    def observe(self, msg: can.Message, plain: can.Message | None = None) -> None:
        if not self.specs:
            return
        fid = msg.arbitration_id
        if (fid, bytes(msg.data)) in self.ctx.injected:
            return
        self.wire[fid][self.tick] = msg
        if len(self.wire[fid]) > HISTORY_TICKS:
            del self.wire[fid][min(self.wire[fid])]
        try:
            d = self.codec.decode(plain if plain is not None else msg)
        except DecodeError:
            return
        self.plain[fid] = d.signals
        if d.counter is not None:
            self.counter[fid] = d.counter
        hist = self.history[fid]
        hist[self.tick] = d.signals
        if len(hist) > HISTORY_TICKS:
            del hist[min(hist)]

    def _ids(self, spec) -> list[tuple[str, int | None, int]]:
        nodes = [spec.node] if spec.node is not None else self.ctx.ids
        out: list[tuple[str, int | None, int]] = []
        for kind in spec.params.messages:
            if kind == "Sync":
                out.append((kind, None, self.codec.frame_id("Sync")))
            else:
                out += [(kind, n, self.codec.frame_id(kind, n)) for n in nodes]
        return out

    def frames(self, tick: int) -> list[can.Message]:
        self.tick = tick
        out: list[can.Message] = []
        for spec in self.specs:
            if not spec.active(tick):
                continue
            for kind, node, fid in self._ids(spec):
                if spec.kind == "forge":
                    out += self._forge(spec, kind, node, fid, tick)
                else:
                    out += self._replay(spec, kind, node, fid, tick)
        for f in out:
            f.timestamp = 0.0
        return out

    def _values(self, spec, kind: str, fid: int) -> dict | None:
        last = self.plain.get(fid)
        if last is None:
            return None
        values = dict(last)
        p = spec.params
        for name in values:
            if name in ("PowerEstimate", "PowerSetpoint", "Load") and values[name] is not None:
                values[name] = (values[name] if p.power is None else p.power) + p.offset
            elif name in ("SocEstimate", "SoC") and values[name] is not None:
                values[name] = (values[name] if p.soc is None else p.soc) + p.offset
        if kind == "Diag":  # the node's reported max |xi| per channel, as chosen
            for name, chosen in (("MaxXiPower", p.max_xi_power), ("MaxXiSoc", p.max_xi_soc)):
                if chosen is not None:
                    values[name] = chosen
        return values

    def _diag_counter(self, node: int, tick: int) -> int | None:
        """The alive counter of ``node``'s Diag at ``tick`` if the node sends one then (the
        protocol's public rule, :func:`bms_node.trigger.heartbeat_due`; the counter counts
        Diag frames: tick // heartbeat_ticks), else None."""
        rule = self._diag_rule.get(node)
        if rule is None:
            cfg = NodeConfig.from_scenario(self.ctx.scenario, node)
            rule = self._diag_rule[node] = (cfg.communication, cfg.heartbeat_ticks)
        comm, every = rule
        return tick // every if heartbeat_due(comm, tick, node, every) else None

    def _forge(self, spec, kind, node, fid, tick) -> list[can.Message]:
        counter = tick  # the alive counter the victim will use (dbc.e2e)
        if kind in self.ctx.counted:  # event-triggered Est: one step per frame sent
            counter = self.counter.get(fid, -1) + 1
        if kind == "Diag":
            # sent in the victim's Diag ticks only, ahead of its genuine Diag, with the
            # counter that Diag carries (the genuine one is then a repeated counter)
            counter = self._diag_counter(node, tick)
            if counter is None:
                return []
        values = self._values(spec, kind, fid)
        if values is None:
            return []
        rng = self.rng[spec.index]
        out = []
        for _ in range(spec.params.count):
            self.ctx.sent["forge"] += 1
            if not self.ep.mac_bits(kind):  # security off / unsecured kind: a valid CRC
                out.append(self._plain_forgery(kind, node, values, counter))
                continue
            assert isinstance(self.ep, SecocEndpoint)  # a MAC: security on
            if kind == "Diag" or kind in self.ctx.counted:  # FD: an authenticated signal
                values["AliveCounter"] = counter & 0xF
            msg, _ = self.ep.pack_unsigned(kind, fid, _clip(values), (self.ep.epoch, tick, 0))
            bits = self.ep.mac_bits(kind)
            mac = int.from_bytes(rng.bytes(16), "big") >> (128 - bits)
            out.append(self.ep.with_mac(msg, kind, mac))
        return out

    def _plain_forgery(self, kind, node, values, counter) -> can.Message:
        msg = self.codec.encode(kind, node, _clip(values), counter=counter)
        if kind != "Heartbeat":  # the CiA 301 heartbeat (DLC 1) is its NodeState only
            msg.data[0] = e2e_crc(msg.arbitration_id, msg.data)
        return msg

    def _replay(self, spec, kind, node, fid, tick) -> list[can.Message]:
        if spec.params.earlier_run and not self.ep.mac_bits(kind):
            # no MAC: the old log's frame of ``ticks_back`` before, with the counter (Sync:
            # the tick) of now, as a log replayed from the matching point in its time
            old = self.history.get(fid, {}).get(tick - spec.params.ticks_back)
            if old is None:
                return []
            values = dict(old)
            if kind == "Sync":
                values["Tick"] = tick
            self.ctx.sent["replay_earlier_run"] += 1
            return [self._plain_forgery(kind, node, values, tick)]
        if spec.params.earlier_run:
            assert isinstance(self.ep, SecocEndpoint)  # a MAC (returned above if none)
            last = self.plain.get(fid)
            if last is None:
                return []
            if kind == "Sync":  # the old run's Sync of this tick
                last = {**last, "Tick": tick % (1 << 24)}
            fv = (self.ep.epoch - 1, tick, 0)
            key = self.ep.keys_auth(_key_of(kind, node))
            self.ctx.sent["replay_earlier_run"] += 1
            return [self.ep.sign(kind, fid, _clip(last), fv, key)]
        frame = self.wire.get(fid, {}).get(tick - spec.params.ticks_back)
        if frame is None:
            return []
        self.ctx.sent["replay"] += 1
        return [
            can.Message(arbitration_id=fid, data=bytes(frame.data), is_extended_id=False,
                        is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch)
        ]  # fmt: skip


class _Open:
    """Security off: frames cross unchanged (the attacks then carry a valid CRC and counter)."""

    def __init__(self) -> None:
        self.drops: Counter[str] = Counter()
        self.accepted = 0
        self.epoch = 0
        self.sync_tick: int | None = None
        self._codec = get_codec()
        self._sync = self._codec.frame_id("Sync")

    def protect(self, msg: can.Message) -> can.Message:
        return msg

    def verify(self, msg: can.Message) -> can.Message:
        if msg.arbitration_id == self._sync:
            try:
                self.sync_tick = int(self._codec.decode(msg).signals["Tick"])
            except DecodeError:
                pass
        self.accepted += 1
        return msg

    def own(self, msg: can.Message) -> None:
        return None

    def plain_of(self, msg: can.Message) -> None:
        return None

    def handles(self, frame_id: int) -> bool:
        return False

    def start_tick(self, tick: int) -> None:
        self.sync_tick = tick

    def mac_bits(self, kind: str) -> int:
        return 0


def _key_of(kind: str, node: int | None) -> str:
    if kind == "Sync":
        return K.SYNC_KEY
    assert node is not None  # Est and the link kinds are per node
    return K.est_key(node) if kind == "Est" else K.link_key(node)


def _clip(values: dict) -> dict:
    out = {}
    for k, v in values.items():
        out[k] = v if v is None or isinstance(v, int) else min(max(v, -4.99), 5.48)
        if k == "SoC" and v is not None:
            out[k] = min(max(v, 0.0), 1.3)
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
    return out
