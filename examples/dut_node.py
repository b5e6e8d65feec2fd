#!/usr/bin/env python3
"""A BESS management node written from docs/PROTOCOL.md ("§n": its section n): a DUT.

It imports nothing of bess-hil: python-can for the bus (its options: --interface, --channel,
--bus-kwargs, ...), cantools for the layouts of dbc/bess_hil.dbc, numpy for arctanh and exp,
and the JSON of ``bess-hil node --print-config`` for its parameters. It runs ppc, periodic Est,
security off (it refuses anything else); the simulator's RunEnd, SIGINT or SIGTERM ends it.

    bess-hil node --node-id 3 hil_scenarios/case1.toml --print-config > node3.json
    python examples/dut_node.py node3.json --interface zmq --channel bess0
"""

import argparse
import itertools
import json
import math
import signal
import sys
import time
from pathlib import Path

import can
import can.cli
import cantools
import numpy as np

DBC = Path(__file__).resolve().parent.parent / "dbc" / "bess_hil.dbc"
BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0, 4, 5, 127  # Heartbeat.NodeState, §2
START, STOP, PRE_OP, RESETS = 0x01, 0x02, 0x80, (0x81, 0x82)  # NMT commands, §2
COMMANDS = (START, STOP, PRE_OP, *RESETS)
CHANNELS = (("power", "Load", "PowerEstimate"), ("soc", "SoC", "SocEstimate"))  # §6


def crc8(frame_id: int, payload: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init and final XOR 0xFF) of data ID (LE) + bytes 1..7, §3."""
    reg = 0xFF
    for byte in bytes([frame_id & 0xFF, frame_id >> 8]) + bytes(payload[1:]):
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ 0xFF


class Frames:
    """The DBC's messages through cantools, as raw integers, scaled here as the stock node
    does, with a = 1/scale and b = offset/scale (whole numbers in this DBC): physical = (raw +
    b) / a, e.g. (raw - 500000) / 100000 for an Est, the very float the other nodes use
    (cantools' raw * 1e-5 + (-5) differs from it in the last bit for most raw values)."""

    def __init__(self, path: str | Path) -> None:
        self.db = cantools.database.load_file(str(path))

    def encode(self, fid: int, counter: int | None = None, **values: float) -> can.Message:
        """``counter`` given: an E2E frame (alive counter mod 16, then the CRC in byte 0)."""
        msg = self.db.get_message_by_frame_id(fid)
        raw = {"Crc": 0, "AliveCounter": (counter or 0) % 16}
        for sig in (s for s in msg.signals if s.name in values):
            a, b = round(1 / sig.scale), round(sig.offset / sig.scale)
            raw[sig.name] = round(values[sig.name] * a) - b  # Python's round: half even
        data = bytearray(msg.encode({s.name: raw[s.name] for s in msg.signals}, scaling=False))
        if counter is not None:
            data[0] = crc8(fid, data)
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)

    def decode(self, frame: can.Message, e2e: bool) -> dict | str:
        """The signals (None where SNA) or the reason to drop the frame (§2, §3)."""
        fid, data = frame.arbitration_id, bytes(frame.data)
        msg = self.db.get_message_by_frame_id(fid)
        if frame.is_extended_id or frame.is_fd or len(data) != msg.length:
            return "unknown_id" if frame.is_extended_id or frame.is_fd else "wrong_length"
        if e2e and data[0] != crc8(fid, data):
            return "bad_crc"
        raw, out = msg.decode(data, decode_choices=False, scaling=False), {}
        for sig in msg.signals:
            a, b, value = round(1 / sig.scale), round(sig.offset / sig.scale), raw[sig.name]
            sna = [r for r, name in (sig.choices or {}).items() if str(name) == "SNA"]
            out[sig.name] = None if value in sna else value if a == 1 else (value + b) / a
        return out


class Node:
    """One node: frames in, frames out (§4 to §7). ``p``: the --print-config dict."""

    def __init__(self, p: dict, frames: Frames) -> None:
        self.p, self.f = p, frames
        self.id, self.est, self.t = p["node_id"], p["estimator"], p["timing"]
        self.send, listen = p["frames"]["send"], p["frames"]["listen"]
        self.sync_id, self.meas_id, self.nmt_id = listen["Sync"], listen["Meas"], listen["Nmt"]
        self.end_id, self.est_of = listen["RunEnd"], dict(zip(listen["Est"], p["neighbours"]))
        self.listen = {self.nmt_id, self.sync_id, self.meas_id, *self.est_of}
        self.hears = self.listen | {self.end_id}  # what the bus filters pass: RunEnd too
        self.state, self.started, self.ended = PRE_OPERATIONAL, False, False  # held until Start
        self.drops: dict[str, int] = {}  # by reason, never cleared (Diag.DroppedFrames)
        self.reset()

    def reset(self) -> None:
        """The state a reset clears (§7)."""
        self.z = {"power": self.p["initial"]["z_power"], "soc": self.p["initial"]["z_soc"]}
        # the last Meas, the Meas of the last answered tick (held over the step) and that tick
        self.meas = self.held = self.last_tick = self.idle_tick = None
        self.sync_last, self.sync_candidate, self.sync_confirmed = None, None, False
        self.nb: dict = dict.fromkeys(self.p["neighbours"])  # j -> (its Est, tick heard)
        self.early: dict[int, dict] = {}  # Est(k) that came before we answered Sync(k)
        self.counters: dict[int, int] = {}  # frame id -> last accepted alive counter
        self.widen = {(ch, j): (0.0, 0.0) for ch, _, _ in CHANNELS for j in self.nb}
        self.peak = {"power": 0.0, "soc": 0.0}  # largest |xi| since the last Diag
        self.violations = 0  # funnel escapes

    def drop(self, reason: str) -> bool:  # False: the frame is not taken
        self.drops[reason] = self.drops.get(reason, 0) + 1
        return False

    def heartbeat(self, state: int) -> can.Message:
        return self.f.encode(self.send["Heartbeat"], NodeState=state)

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Take in one frame; returns the frames to send now."""
        fid, data = msg.arbitration_id, bytes(msg.data)
        self.ended |= fid == self.end_id and len(data) == 8  # §7: RunEnd, the run is over
        if fid not in self.listen or msg.is_error_frame or msg.is_remote_frame:
            return []
        if fid == self.nmt_id:
            return self.on_nmt(data)
        if self.state != OPERATIONAL and fid != self.sync_id:
            return []  # stopped or pre-operational: no Meas, no Est taken in
        sig = self.f.decode(msg, e2e=fid != self.sync_id)
        if isinstance(sig, str):
            return self.drop(sig) or []
        if fid == self.sync_id:
            tick = sig["Tick"]
            if not self.sync_ok(tick, sig["PeriodMs"]):
                return []
            if self.state == OPERATIONAL:
                return self.answer(tick)
            if tick % self.t["heartbeat_ticks"] or tick == self.idle_tick:
                return []
            self.idle_tick = tick  # stopped or pre-operational: the Heartbeat only, §5
            return [self.heartbeat(self.state)]
        if not self.counter_ok(fid, sig["AliveCounter"]):
            return []
        if None in sig.values():  # SNA in a signal the node needs
            return self.drop("sna_value") or []
        if fid == self.meas_id:
            self.meas = sig
        elif self.last_tick is None or sig["AliveCounter"] == (self.last_tick + 1) % 16:
            self.early[self.est_of[fid]] = sig  # an answer to a Sync we have not answered
        else:
            self.nb[self.est_of[fid]] = (sig, self.last_tick)
        return []

    def on_nmt(self, data: bytes) -> list[can.Message]:
        """§7: obey Start, Stop, EnterPreOperational or a reset addressed to us (or all)."""
        if len(data) != 2 or data[1] not in (0, self.id) or data[0] not in COMMANDS:
            return []
        before, self.started = self.state, self.started or data[0] == START
        if data[0] in RESETS:  # boot-up; self-starting once started, as the stock node
            self.reset()
            self.state = OPERATIONAL if self.started else PRE_OPERATIONAL
            return [self.heartbeat(BOOT_UP)]
        self.state = {START: OPERATIONAL, STOP: STOPPED}.get(data[0], PRE_OPERATIONAL)
        return [self.heartbeat(self.state)] if self.state not in (before, OPERATIONAL) else []

    def counter_ok(self, fid: int, counter: int) -> bool:
        """§3, the receivers' rule: the first frame is taken; then steps 1..max are."""
        last, self.counters[fid] = self.counters.get(fid), counter
        if last is None or 0 < (counter - last) % 16 <= self.t["max_counter_step"]:
            return True
        return self.drop("repeated_counter" if counter == last else "stale_counter")

    def sync_ok(self, tick: int, period_ms: int) -> bool:
        """§2, the Sync acceptance rule, with the scenario's period known."""
        if period_ms != self.t["period_ms"]:
            return self.drop("sync_period")
        step = None if self.sync_last is None else (tick - self.sync_last) % 2**32
        if step is None or step == 1:  # the first Sync (provisional), or the next one
            self.sync_last, self.sync_candidate, self.sync_confirmed = tick, None, step == 1
            return True
        if step == 0 or (step >= 2**31 and self.sync_confirmed):
            return self.drop("sync_repeated" if step == 0 else "sync_behind")
        if self.sync_candidate is not None and (tick - self.sync_candidate) % 2**32 == 1:
            if not self.sync_confirmed and self.last_tick is not None:  # a provisional
                shift = tick - 1 - self.last_tick  # timeline given up: start again as at a
                self.nb = {j: v and (v[0], v[1] + shift) for j, v in self.nb.items()}
                self.last_tick = None  # first Sync, the neighbours' Est keeping their age
            self.sync_last, self.sync_candidate, self.sync_confirmed = tick, None, True
            return True
        self.sync_candidate = tick  # a jump: taken if the next Sync follows it
        return self.drop("sync_behind" if step >= 2**31 else "sync_ahead")

    def answer(self, tick: int) -> list[can.Message]:
        """Sync(tick) accepted: step, estimate, allocate, and Est, [Diag, Heartbeat], Cmd."""
        if self.meas is None:
            return []  # nothing measured yet: silent
        # the live neighbours, in ascending id: the order of the coupling sum
        live = [j for j, v in self.nb.items() if v and (tick - 1) - v[1] < self.t["liveness_ticks"]]
        if self.last_tick is not None and tick > self.last_tick:
            period_h = self.t["period_ms"] / 3.6e6
            t0, dt = self.last_tick * period_h, (tick - self.last_tick) * period_h
            for ch, x_name, est_name in CHANNELS:
                xhat = [(j, self.nb[j][0][est_name]) for j in live]
                self.z[ch] = self.integrate(ch, t0, dt, self.z[ch], self.held[x_name], xhat)
        self.last_tick, self.held, meas = tick, self.meas, self.meas
        phat, ehat = self.z["power"] + meas["Load"], self.z["soc"] + meas["SoC"]
        power = self.allocate(phat, ehat, meas["SoC"])
        est = {"PowerEstimate": min(max(phat, -5.0), 5.0), "SocEstimate": min(max(ehat, -5.0), 5.0)}
        out, hb = [self.f.encode(self.send["Est"], tick, **est)], self.t["heartbeat_ticks"]
        if tick % hb == 0:  # §5: Diag, then Heartbeat
            diag = {
                "MaxXiPower": min(self.peak["power"], 4.094),
                "MaxXiSoc": min(self.peak["soc"], 4.094),
                "FunnelViolations": min(self.violations, 255),
                "DroppedFrames": min(sum(self.drops.values()), 65535),
                "Neighbours": min(len(live), 15),
            }
            out.append(self.f.encode(self.send["Diag"], tick // hb, **diag))
            out.append(self.heartbeat(OPERATIONAL))
            self.peak = {"power": 0.0, "soc": 0.0}
        mode = 1 if power > 0 else 2 if power < 0 else 0
        out.append(self.f.encode(self.send["Cmd"], tick, PowerSetpoint=power, Mode=mode))
        self.nb.update((j, (sig, tick)) for j, sig in self.early.items())  # heard at k, now
        self.early.clear()
        return out  # Cmd last, always

    def integrate(self, ch: str, t0: float, dt: float, z: float, x: float, xhat) -> float:
        """Explicit Euler in ``substeps`` sub-steps, own x and the neighbours' Est ``xhat``
        [(j, value)] held, rho at each sub-step's start (§6 step 2): the stock node's float
        operations in its order, numpy's arctanh and exp where it uses them (not libm's)."""
        c, e = self.est[ch], self.est
        n, lam, sat = c["substeps"], c["lambda"], e["xi_saturation"]
        h = dt / n
        times = list(itertools.accumulate([h] * (n - 1), initial=t0))  # t += h, in floats
        span, start, rho_inf = c["rho0"] - c["rho_inf"], c["t0_h"], c["rho_inf"]
        rho = [span * math.exp(-lam * max(t - start, 0.0)) + rho_inf for t in times]
        width = {j: rho for j, _ in xhat}  # per edge: the funnel, widened where re-opened
        for j, xj in xhat if e["on_escape"] == "reopen" else ():
            extra, t_open = self.widen[(ch, j)]
            gap = abs((z + x) - xj)
            if gap >= rho[0] + extra * np.exp(-lam * (t0 - t_open)):  # out of its funnel
                extra, t_open = gap / e["xi_reopen"] - rho[0], t0
                self.widen[(ch, j)] = (extra, t_open)
            if extra:
                width[j] = [r + extra * np.exp(-lam * (t - t_open)) for r, t in zip(rho, times)]
        worst = dict.fromkeys(width, 0.0)  # largest |xi| per edge, against the paper's rho
        for s in range(n):
            own, total = z + x, 0.0
            for j, xj in xhat:  # phi = (k / rho) atanh(xi) / (1 - xi^2), xi = d / rho clamped
                d = own - xj
                worst[j] = max(worst[j], abs(d) / rho[s])
                xi = min(max(d / width[j][s], -sat), sat)
                total += float(np.arctanh(xi)) * (c["k"] / width[j][s]) / (1.0 - xi * xi)
            z = z + h * (-c["k_r"] * z - total)  # finite: the coupling is bounded
        self.violations += sum(v >= 1.0 for v in worst.values())
        self.peak[ch] = max(self.peak[ch], *worst.values(), 0.0)
        return float(z)

    def allocate(self, phat: float, ehat: float, soc: float) -> float:
        """§6 step 4: the unified discharge constraint, clipped to the rating."""
        a = self.p["allocation"]
        if phat > 0:
            head, avg = soc - a["a2"], max(ehat - a["a2"], a["denominator_guard"])
        else:
            head, avg = a["a1"] - soc, max(a["a1"] - ehat, a["denominator_guard"])
        power = phat * head / avg if head > 0 else 0.0  # finite: avg >= the guard > 0
        return min(max(power, -a["rating"]), a["rating"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="the JSON of bess-hil node --print-config ('-': stdin)")
    parser.add_argument("--dbc", default=str(DBC), help="the DBC file (default: %(default)s)")
    can.cli.add_bus_arguments(parser)
    args = parser.parse_args(argv)
    p = json.load(sys.stdin if args.config == "-" else open(args.config))
    runs = (p["format"], p["estimator"]["kind"], p["communication"]["est"], p["security"])
    if runs != (1, "ppc", "periodic", {"profile": "off", "resilient_f": 0}):
        parser.error(f"{args.config}: this example runs format 1, ppc, periodic, security off")
    node = Node(p, Frames(args.dbc))
    filters = [{"can_id": fid, "can_mask": 0x7FF, "extended": False} for fid in node.hears]
    bus = can.cli.create_bus_from_namespace(args, can_filters=filters)
    stop: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda number, _: stop.append(number))
    beat = 0.0
    try:
        bus.send(node.heartbeat(BOOT_UP))  # §7: one boot-up, then pre-operational heartbeats
        while not stop and not node.ended:  # §7: until RunEnd (or SIGINT, SIGTERM)
            if not node.started and node.state == PRE_OPERATIONAL and time.monotonic() >= beat:
                bus.send(node.heartbeat(PRE_OPERATIONAL))  # every 0.5 s until Start
                beat = time.monotonic() + 0.5
            msg = bus.recv(timeout=0.1)
            for out in node.on_frame(msg) if msg is not None else ():
                bus.send(out)
    finally:
        bus.shutdown()
    print(f"dut_node {node.id}: frames dropped {node.drops}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
