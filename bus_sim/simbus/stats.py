"""Per-channel statistics of a simulated CAN medium: load per slot, late frames, errors.

Times are simulated bus time in seconds, loads fractions of the slot (1.0 = wire busy the
whole slot). A *slot* is one :meth:`Medium.run_until` call in lockstep use (a tick's wire
budget); free-running media have no slots, only totals.
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass, field

from .controller import Controller

#: Late frames kept individually in :attr:`ChannelStats.late_log` (oldest dropped first).
LATE_LOG_SIZE = 10_000


class SimBusOverloadWarning(RuntimeWarning):
    """A simulated channel could not carry a slot's frames within the slot."""


@dataclass(frozen=True)
class SlotStats:
    """One slot (tick) of a lockstep medium."""

    start_s: float
    end_s: float
    busy_s: float  # wire time inside the slot: frames, error frames, a frame in flight
    frames: int  # frames that left the wire in the slot
    late: int  # of which late (their own slot had ended)
    backlog: int  # frames of this or an earlier slot still pending or in flight at its end

    @property
    def load(self) -> float:
        """Busy time / slot length."""
        length = self.end_s - self.start_s
        return self.busy_s / length if length > 0 else 0.0

    @property
    def overloaded(self) -> bool:
        """Frames offered for this slot did not all leave the wire by its end."""
        return self.backlog > 0


@dataclass(frozen=True)
class LateFrame:
    """A frame that left the wire after the end of the slot it was offered in."""

    arbitration_id: int
    deadline_s: float  # end of its slot
    left_wire_s: float  # end of its EOF (its delivered timestamp)

    @property
    def lateness_s(self) -> float:
        return self.left_wire_s - self.deadline_s


@dataclass
class ChannelStats:
    """Live statistics of one medium (one channel); read them any time, e.g. after a run."""

    channel: object
    bitrate: int
    data_bitrate: int
    frames: int = 0  # frames delivered (successful transmissions)
    bits: int = 0  # their bits (nominal + data phase), stuff bits, EOF and IFS included
    busy_s: float = 0.0  # wire time of frames and error frames
    error_frames: int = 0
    retransmissions: int = 0  # transmission attempts after the first, per frame
    collisions: int = 0  # same identifier from two controllers in one arbitration
    late_frames: int = 0
    max_lateness_s: float = 0.0
    total_lateness_s: float = 0.0
    dropped: int = 0  # frames discarded because their controller was bus-off or closed
    slots: list[SlotStats] = field(default_factory=list)
    late_log: deque[LateFrame] = field(default_factory=lambda: deque(maxlen=LATE_LOG_SIZE))
    controllers: list[Controller] = field(default_factory=list)
    overload_warned: bool = False

    @property
    def load_mean(self) -> float:
        """Mean load over the slots (0 without slots)."""
        if not self.slots:
            return 0.0
        return sum(s.load for s in self.slots) / len(self.slots)

    @property
    def load_worst(self) -> float:
        return max((s.load for s in self.slots), default=0.0)

    @property
    def overloaded_slots(self) -> int:
        return sum(1 for s in self.slots if s.overloaded)

    @property
    def overloaded(self) -> bool:
        """Some slot's frames did not fit into it (see :attr:`SlotStats.overloaded`)."""
        return self.late_frames > 0 or any(s.overloaded for s in self.slots)

    @property
    def mean_lateness_s(self) -> float:
        return self.total_lateness_s / self.late_frames if self.late_frames else 0.0

    def record_late(self, arbitration_id: int, deadline_s: float, left_s: float) -> None:
        lateness = left_s - deadline_s
        self.late_frames += 1
        self.total_lateness_s += lateness
        if lateness > self.max_lateness_s:
            self.max_lateness_s = lateness
        self.late_log.append(LateFrame(arbitration_id, deadline_s, left_s))

    def record_slot(self, slot: SlotStats) -> None:
        self.slots.append(slot)
        if slot.overloaded and not self.overload_warned:
            self.overload_warned = True
            warnings.warn(
                f"simulated CAN channel {self.channel!r} is overloaded at "
                f"{self.bitrate} bit/s: slot {slot.start_s:.6g}..{slot.end_s:.6g} s "
                f"load {slot.load:.0%}, {slot.backlog} frame(s) still pending at its end",
                SimBusOverloadWarning,
                stacklevel=4,
            )

    def to_dict(self) -> dict:
        """Plain numbers (JSON-ready) for a run summary or log metadata; times in seconds."""
        return {
            "channel": str(self.channel),
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            "frames": self.frames,
            "bits": self.bits,
            "busy_s": self.busy_s,
            "slots": len(self.slots),
            "load_mean": self.load_mean,
            "load_worst": self.load_worst,
            "overloaded_slots": self.overloaded_slots,
            "late_frames": self.late_frames,
            "max_lateness_s": self.max_lateness_s,
            "mean_lateness_s": self.mean_lateness_s,
            "collisions": self.collisions,
            "error_frames": self.error_frames,
            "retransmissions": self.retransmissions,
            "dropped": self.dropped,
            "controllers": {
                c.name: {
                    "state": c.state.value,
                    "tec": c.tec,
                    "rec": c.rec,
                    "tx_frames": c.tx_frames,
                    "rx_frames": c.rx_frames,
                    "tx_errors": c.tx_errors,
                    "rx_errors": c.rx_errors,
                    "bus_off_count": c.bus_off_count,
                    "dropped": c.dropped,
                }
                for c in self.controllers
            },
        }

    def summary(self) -> str:
        """A few lines for a run summary."""
        lines = [
            f"channel {self.channel!r} at {self.bitrate} bit/s: {self.frames} frames, "
            f"{self.bits} bits, busy {self.busy_s:.6g} s"
        ]
        if self.slots:
            lines.append(
                f"  load per slot: mean {self.load_mean:.1%}, worst {self.load_worst:.1%} "
                f"({len(self.slots)} slots, {self.overloaded_slots} overloaded)"
            )
        lines.append(
            f"  late frames {self.late_frames} (max {self.max_lateness_s * 1e3:.3f} ms, "
            f"mean {self.mean_lateness_s * 1e3:.3f} ms), collisions {self.collisions}, "
            f"error frames {self.error_frames}, retransmissions {self.retransmissions}, "
            f"dropped {self.dropped}"
        )
        troubled = [c for c in self.controllers if c.tec or c.rec or c.bus_off_count]
        for c in troubled:
            lines.append(
                f"  {c.name}: {c.state.value}, TEC {c.tec}, REC {c.rec}, bus-off {c.bus_off_count}x"
            )
        if self.overloaded:
            lines.append("  WARNING: the bus is overloaded: frames arrived late")
        return "\n".join(lines)
