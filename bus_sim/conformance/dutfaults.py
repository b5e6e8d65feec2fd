"""The fault rows at a device under test, applied by the simulator (``bess-hil sim --dut N``).

A DUT applies no fault row itself (bus_sim/runners/dut_faults.py: which rows the simulator
applies and which it refuses). :class:`DutFaultLayer` is the simulator's outermost bus layer
in a ``--dut`` run, on the wire side of its SecOC endpoint and of its own fault layer
(:class:`bus_sim.core.faultbus.SimFaultLayer`):

* **what the DUT sends**, as the simulator receives it: ``bad_crc``, ``corrupt`` and
  ``wrong_dlc`` rows at the DUT damage its Est, Cmd and Diag frames (``messages``; the window
  judged by the simulator's tick, which a lockstep answer answers; draws seeded from (seed,
  node, fault index), as a stock node's layer seeds them). With SecOC the secured frame is
  damaged, so the simulator's endpoint refuses it (``bad_mac``, ``wrong_length``), as it
  would refuse a frame damaged on the wire. Only the simulator sees the damage: the bus is a
  broadcast medium (the ZeroMQ broker forwards every frame to every subscriber, a CAN bus is
  one wire), so the DUT's neighbours take its frames as it sent them;
* **what the DUT receives**: only the simulator's own frames to it. ``frame_loss`` at the DUT
  loses its Meas before it is sent (drawn as the DUT's reception loss, after the simulator's
  own Meas loss, :class:`bus_sim.faults.kinds.RxLoss`); ``reboot`` sends it the NMT "reset
  node" at the start of the fault's tick, before its Meas (authenticated with SecOC, as
  every NMT command of the master). The watcher's tap is on the wire side of this layer, so
  the shadow reference is fed exactly what the DUT was fed, after these faults.

Every DUT frame's fate goes to the watcher (``took(wire, plain, reason, faulted)``): the plain
frame the engine gets (None: refused, with the SecOC endpoint's drop reason) and the fault
kind that damaged it. :attr:`applied` counts the frames each row changed, per DUT.
"""

from __future__ import annotations

from collections import Counter
from typing import Protocol

import can
import numpy as np

from bus_sim.core.faultbus import FaultLayer, nmt_reset
from bus_sim.faults.kinds import RxLoss
from bus_sim.runners.dut_faults import DAMAGE
from dbc.codec import get_codec

#: The DUT's frames the layer reports to the watcher.
KINDS = ("Est", "Cmd", "Diag", "Heartbeat")


class FrameFate(Protocol):
    """Who is told what became of a DUT's frame (the watcher)."""

    def took(
        self, wire: can.Message, plain: can.Message | None, reason: str | None, faulted: str | None
    ) -> None: ...


class _Tick:
    def __init__(self, tick: int | None) -> None:
        self.last_tick = tick


class DutFaultLayer(FaultLayer):
    """``inner`` (the engine's layer) behind the fault rows at ``duts`` (module docstring);
    ``secured``: the engine's SecOC layer (its endpoint's drop reasons), ``security``: the
    run's :class:`bus_sim.core.secured.SecurityContext` (the NMT resets are authenticated)."""

    def __init__(
        self, inner: FaultLayer, scenario, duts, fate: FrameFate, secured=None, security=None
    ) -> None:
        codec = get_codec()
        self.inner = inner
        self.fate = fate
        self.secured = secured
        self.security = security if security is not None and security.keys is not None else None
        self.tick: int | None = None
        self.own = {codec.frame_id(k, n): (n, k) for n in duts for k in KINDS}
        self.damage = {
            n: [s for s in scenario.fault_specs if s.kind in DAMAGE and s.hits(n)] for n in duts
        }
        self.rngs = {
            (n, s.index): np.random.default_rng([s.params.seed, n, s.index])
            for n, specs in self.damage.items()
            for s in specs
        }
        self.meas_loss: dict[int, tuple[int, RxLoss]] = {}
        for n in duts:
            loss = RxLoss(scenario, n)
            if loss:
                self.meas_loss[codec.frame_id("Meas", n)] = (n, loss)
        self.reboots = [
            (n, s) for n in duts for s in scenario.fault_specs if s.kind == "reboot" and s.node == n
        ]
        self._rebooted: set[int] = set()
        #: frames changed, lost or sent by a row: DUT -> Counter of "kind/Message"
        self.applied: dict[int, Counter[str]] = {n: Counter() for n in duts}

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    # ------------------------------------------------------------------ the simulator's frames
    def start_tick(self, tick: int) -> list[can.Message]:
        self.tick = tick
        frames = list(self.inner.start_tick(tick))
        for n, spec in self.reboots:
            if spec.index in self._rebooted or not 0 < spec.k0 <= tick:
                continue
            self._rebooted.add(spec.index)
            frame: can.Message | None = nmt_reset(n)
            if self.security is not None:
                frame = self.security.protect_control(frame)
            if frame is not None:
                frames.append(frame)
                self.applied[n]["reboot/Nmt"] += 1
        return frames

    def tx(self, msg: can.Message) -> list[can.Message]:
        out = self.inner.tx(msg)
        if not self.meas_loss:
            return out
        kept = []
        for frame in out:
            lossy = self.meas_loss.get(frame.arbitration_id)
            # the DUT's last Sync before Meas(k) is Sync(k - 1)
            last = None if not self.tick else self.tick - 1
            if lossy is not None and not lossy[1](frame, _Tick(last)):
                self.applied[lossy[0]]["frame_loss/Meas"] += 1
                continue
            kept.append(frame)
        return kept

    # ------------------------------------------------------------------ the DUT's frames
    def rx(self, msg: can.Message) -> list[can.Message]:
        owner = None if msg.is_extended_id else self.own.get(msg.arbitration_id)
        if owner is None:
            return self.inner.rx(msg)
        n, kind = owner
        frame, faulted = self._damaged(n, kind, msg)
        ep = getattr(self.secured, "endpoint", None)
        before = Counter(ep.drops) if ep is not None else None
        out = self.inner.rx(frame)
        reason = None
        if not out and before is not None and ep is not None:
            reason = next((r for r, c in ep.drops.items() if c != before[r]), None)
        self.fate.took(msg, out[0] if out else None, reason, faulted)
        return out

    def _damaged(self, n: int, kind: str, msg: can.Message) -> tuple[can.Message, str | None]:
        """``msg`` after the damage rows at DUT ``n`` active in the simulator's tick."""
        faulted = None
        for s in self.damage.get(n, ()):
            p = s.params
            if not s.active(self.tick) or kind not in p.messages:
                continue
            rng = self.rngs[(n, s.index)]
            if p.rate < 1.0 and rng.random() >= p.rate:
                continue
            data = bytearray(msg.data)
            if s.kind == "bad_crc" and data:
                data[0] ^= p.mask
            elif s.kind == "corrupt" and data:
                size = min(p.bits, 8 * len(data))
                for bit in rng.choice(8 * len(data), size=size, replace=False):
                    data[int(bit) // 8] ^= 1 << (int(bit) % 8)
            elif s.kind == "wrong_dlc" and len(data) > p.dlc:
                data = data[: p.dlc]
            else:
                continue
            self.applied[n][f"{s.kind}/{kind}"] += 1
            faulted = s.kind
            length = len(msg.data)
            msg = can.Message(
                timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=False,
                is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, dlc=len(data),
                data=bytes(data), channel=msg.channel, check=False,
            )  # fmt: skip
            if len(data) != length:
                break  # a shortened frame: the later rows find no field of theirs
        return msg, faulted
