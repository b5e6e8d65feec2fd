"""Bits on the wire and bus load of the bess-hil traffic, counted as can-utils' ``canbusload``.

What ``canbusload`` (can-utils, ``canframelen.c``) counts, and what this module matches:

- A classic data frame is SOF, identifier (11 bits; or 11 + SRR + IDE + 18 for an extended
  id), RTR, IDE/r1, r0, 4-bit DLC, 8 x DLC data bits, 15-bit CRC, CRC delimiter, ACK slot,
  ACK delimiter, 7-bit EOF and the 3-bit interframe space. Without stuff bits that is
  ``47 + 8n`` bits for a standard id and ``67 + 8n`` for an extended id (n = data bytes);
  this is ``canbusload -i``, :func:`frame_bits` with ``stuffing="none"``.
- Stuff bits are inserted from SOF through the end of the CRC sequence (34 + 8n bits,
  54 + 8n extended): after five equal bits one opposite bit, which itself starts the next
  run; a stuff bit due right after the last CRC bit is counted. ``canbusload -e``
  ("exact") counts them from the frame's real content, with the CAN CRC-15 (polynomial
  0x4599, initial value 0) over SOF..data; :func:`exact_frame_bits` does the same.
- ``canbusload`` without ``-e`` uses Tindell's estimate ``(34 + 8n) / 5`` stuff bits,
  i.e. ``(269 + 48n) // 5`` bits per frame (``(389 + 48n) // 5`` extended), integer
  division: :func:`frame_bits` with ``stuffing="canbusload"`` (130 bits for 8 bytes).
- The load is bits received in a window divided by the bitrate; ``canbusload`` prints
  ``bits * 100 // bitrate`` per one-second window. Here loads are fractions (not floored).
  Error frames, overload frames and retransmissions are not counted (nor are they by
  ``canbusload``, which only sees frames that were received).

For planning from the DBC there is no frame content, so the default is the true worst case
(``stuffing="worst"``): ``(g + 8n - 1) // 4`` stuff bits with g = 34 (standard) or 54
(extended), the bound of Davis, Burns, Bril and Lukkien (2007). It is an upper bound of
what ``canbusload -e`` can report for the same frames: 135 bits for a standard 8-byte frame
(160 extended).

A SecOC profile (``[security] profile``, docs/secoc.md) changes the frames: ``classic`` keeps
8-byte classic frames (the MAC replaces CRC and counter: the same bits on the wire), ``fd``
sends CAN FD frames of 24 data bytes with bit-rate switch. An FD frame is counted as the
simulated bus counts it (:mod:`bus_sim.simbus.bitcount`): its arbitration phase (SOF .. BRS and
the 13 trailer bits) at the nominal bitrate, its data phase (ESI, DLC, data, stuff count and
CRC with their fixed stuff bits) at :data:`FD_DATA_BITRATE`; the worst case puts every dynamic
stuff bit the Davis bound allows over SOF .. data, as many as fit into the arbitration phase
there (:func:`fd_frame_bits`). The load is then wire time per second.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from dbc.errors import BessHilError

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

Stuffing = Literal["worst", "canbusload", "none"]

#: Bitrates the reports use, bit/s.
BITRATES: tuple[int, ...] = (125_000, 250_000, 500_000, 1_000_000)
#: Load above which reports warn.
WARN_LOAD = 0.70
MAX_CLASSIC_DLC = 8
#: CAN FD data-phase bitrate of the simulated bus (bus_sim/simbus/medium.py), bit/s.
FD_DATA_BITRATE = 2_000_000
#: Data lengths a CAN FD frame can carry, bytes.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class BusLoadError(BessHilError, ValueError):
    """A bus-load question that has no answer (bad bitrate, DLC, period, ...)."""


# ---------------------------------------------------------------------- bits per frame
def _check_dlc(n_bytes: int) -> None:
    if not 0 <= n_bytes <= MAX_CLASSIC_DLC:
        raise BusLoadError(f"classic CAN carries 0..8 data bytes, not {n_bytes}")


def stuffable_bits(n_bytes: int, extended: bool = False) -> int:
    """Bits subject to stuffing: SOF through the end of the CRC sequence."""
    _check_dlc(n_bytes)
    return (54 if extended else 34) + 8 * n_bytes


def frame_bits(n_bytes: int = 8, extended: bool = False, stuffing: Stuffing = "worst") -> int:
    """Bits on the wire of one classic data frame, including the 3-bit interframe space.

    ``stuffing``: ``"worst"`` true worst case, ``"canbusload"`` canbusload's default
    estimate, ``"none"`` no stuff bits (``canbusload -i``). Content-exact: :func:`exact_frame_bits`.
    """
    fixed = (67 if extended else 47) + 8 * n_bytes
    g = stuffable_bits(n_bytes, extended)
    if stuffing == "worst":
        return fixed + (g - 1) // 4
    if stuffing == "canbusload":
        return ((389 if extended else 269) + 48 * n_bytes) // 5
    if stuffing == "none":
        return fixed
    raise BusLoadError(f"stuffing must be worst, canbusload or none, not {stuffing!r}")


def fd_frame_bits(
    n_bytes: int, extended: bool = False, stuffing: Stuffing = "worst"
) -> tuple[int, int]:
    """(arbitration-phase bits, data-phase bits) of one CAN FD data frame with bit-rate switch,
    interframe space included, as :func:`bus_sim.simbus.bitcount.fd_bits` counts a real one.

    ``stuffing="worst"``: the dynamic stuff bits over SOF .. end of data at the Davis bound
    ``(g - 1) // 4`` (g = the bits of that region), as many in the arbitration phase as its
    own bound allows (they take longest there); ``"none"``: no dynamic stuff bits. The stuff
    count and the CRC always carry their fixed stuff bits."""
    if n_bytes not in FD_LENGTHS:
        raise BusLoadError(
            f"CAN FD carries {', '.join(map(str, FD_LENGTHS))} data bytes, not {n_bytes}"
        )
    if stuffing not in ("worst", "none"):
        raise BusLoadError(
            f"CAN FD frames are counted with stuffing worst or none, not {stuffing!r}"
        )
    head = 36 if extended else 17  # SOF, identifier (SRR, IDE), RRS, (IDE,) FDF, res, BRS
    body = 5 + 8 * n_bytes  # ESI, DLC, data
    crc_bits, fixed_stuff = (17, 6) if n_bytes <= 16 else (21, 7)
    arb_stuff = data_stuff = 0
    if stuffing == "worst":
        arb_stuff = (head - 1) // 4
        data_stuff = (head + body - 1) // 4 - arb_stuff
    nominal = head + arb_stuff + 13  # + CRC delimiter, ACK, ACK delimiter, EOF, IFS
    return nominal, body + data_stuff + 4 + crc_bits + fixed_stuff


def _crc15(bits: Sequence[int]) -> int:
    crc = 0
    for bit in bits:
        feedback = bit ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return crc


def _append(bits: list[int], value: int, width: int) -> None:
    bits.extend((value >> k) & 1 for k in range(width - 1, -1, -1))


def stuffed_bit_count(bits: Sequence[int]) -> int:
    """Stuff bits a transmitter inserts into ``bits`` (the stuffed region, in wire order)."""
    stuffed = 0
    run_bit = -1
    run = 0
    for bit in bits:
        if bit == run_bit:
            run += 1
        else:
            run_bit, run = bit, 1
        if run == 5:
            stuffed += 1
            run_bit, run = 1 - bit, 1  # the stuff bit starts the next run
    return stuffed


def frame_bit_sequence(frame_id: int, data: bytes | bytearray, extended: bool = False) -> list[int]:
    """Unstuffed bits SOF .. end of CRC sequence of a classic data frame, in wire order."""
    _check_dlc(len(data))
    bits: list[int] = [0]  # SOF, dominant
    if extended:
        if not 0 <= frame_id < 1 << 29:
            raise BusLoadError(f"extended id 0x{frame_id:X} does not fit 29 bits")
        _append(bits, frame_id >> 18, 11)  # base id
        bits += [1, 1]  # SRR, IDE (recessive)
        _append(bits, frame_id & 0x3FFFF, 18)
        bits += [0, 0, 0]  # RTR (data frame), r1, r0
    else:
        if not 0 <= frame_id < 1 << 11:
            raise BusLoadError(f"standard id 0x{frame_id:X} does not fit 11 bits")
        _append(bits, frame_id, 11)
        bits += [0, 0, 0]  # RTR, IDE, r0
    _append(bits, len(data), 4)
    for byte in data:
        _append(bits, byte, 8)
    _append(bits, _crc15(bits), 15)
    return bits


def exact_frame_bits(frame_id: int, data: bytes | bytearray, extended: bool = False) -> int:
    """Bits on the wire of this very frame, stuff bits from its content (``canbusload -e``)."""
    bits = frame_bit_sequence(frame_id, data, extended)
    # + CRC delimiter, ACK slot, ACK delimiter (3), EOF (7), interframe space (3)
    return len(bits) + stuffed_bit_count(bits) + 13


def message_bits(msg, stuffing: Stuffing | Literal["exact"] = "exact") -> int:
    """Bits of a ``can.Message`` (classic CAN): exact from its content, or a model."""
    if stuffing == "exact":
        return exact_frame_bits(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
    return frame_bits(len(msg.data), msg.is_extended_id, stuffing)


# ---------------------------------------------------------------------- load
def _check_bitrate(bitrate: int) -> None:
    if not bitrate > 0:
        raise BusLoadError(f"bitrate must be positive, not {bitrate}")


def load_fraction(bits_per_s: float, bitrate: int) -> float:
    """Share of the bus time used by ``bits_per_s`` at ``bitrate`` (1.0 = saturated)."""
    _check_bitrate(bitrate)
    return bits_per_s / bitrate


def measured_load(messages: Iterable, duration_s: float, bitrate: int) -> float:
    """Load of frames seen in ``duration_s`` seconds, counted as ``canbusload -e``."""
    if not duration_s > 0:
        raise BusLoadError(f"duration must be positive, not {duration_s}")
    total = sum(message_bits(m, "exact") for m in messages)
    return load_fraction(total / duration_s, bitrate)


@dataclass(frozen=True)
class Traffic:
    """One stream of identical-length frames: ``count`` senders, each at ``frames_per_s``.

    ``bits_per_frame`` are at the nominal bitrate; a CAN FD frame with bit-rate switch adds
    ``data_bits_per_frame`` at the data bitrate (0 for classic frames)."""

    name: str
    count: int
    frames_per_s: float  # per sender
    bits_per_frame: int
    data_bits_per_frame: int = 0

    @property
    def total_frames_per_s(self) -> float:
        return self.count * self.frames_per_s

    @property
    def bits_per_s(self) -> float:
        """Nominal-rate bits per second."""
        return self.total_frames_per_s * self.bits_per_frame

    @property
    def data_bits_per_s(self) -> float:
        """Data-phase bits per second (CAN FD with bit-rate switch)."""
        return self.total_frames_per_s * self.data_bits_per_frame


def mix_bits_per_s(mix: Mapping[str, float], stuffing: Stuffing = "worst") -> float:
    """Bits per second of a frames-per-second mix of our messages, keyed by kind.

    ``mix`` maps a message kind (``"Sync"``, ``"Est"``, ...) to the total frames per second
    of that kind on the bus (all nodes together), e.g. as a runner counts them.
    """
    from dbc.codec import get_codec

    codec = get_codec()
    total = 0.0
    for kind, fps in mix.items():
        spec = codec.messages.get(kind)
        if spec is None:
            raise BusLoadError(f"unknown message kind {kind!r}")
        if fps < 0:
            raise BusLoadError(f"{kind}: frames per second must not be negative, not {fps}")
        total += fps * frame_bits(spec.length, False, stuffing)
    return total


def mix_load(mix: Mapping[str, float], bitrate: int, stuffing: Stuffing = "worst") -> float:
    """Load of a frames-per-second mix (see :func:`mix_bits_per_s`) at ``bitrate``."""
    return load_fraction(mix_bits_per_s(mix, stuffing), bitrate)


def dbc_traffic(
    node_ids: Iterable[int],
    stuffing: Stuffing = "worst",
    tick_period_s: float | None = None,
    profile: str = "off",
    sensors: bool = False,
) -> list[Traffic]:
    """Traffic of a run with these nodes at the DBC cycle times (``GenMsgCycleTime``).

    One Sync per tick from the bus master and, per node, one Est, Meas and Cmd per tick and a
    Diag and a Heartbeat (DLC 1) at their own cycle time; with ``sensors`` (a run with
    ``[sensors]``) also its Sense (from the simulator) and Soc (from the node) per tick, the
    frames :data:`dbc.layout.SENSOR_KINDS` only such a run sends. ``tick_period_s`` overrides the cycle
    time of the tick-driven messages (wall-clock seconds per tick; the DBC says 0.1 s).
    ``profile``: the frames of a SecOC profile (``classic``, ``fd``: dbc/secoc_layout.py;
    ``off``: the plain DBC). NMT commands are not periodic and not counted.
    """
    layouts = _profile_layouts(profile)
    from dbc.codec import NODE_ID_MAX, NODE_ID_MIN, get_codec
    from dbc.layout import HEARTBEAT_KINDS, SENSOR_KINDS

    ids = sorted(set(node_ids))
    if not ids:
        raise BusLoadError("no nodes")
    bad = [n for n in ids if not NODE_ID_MIN <= n <= NODE_ID_MAX]
    if bad:
        raise BusLoadError(f"node ids {bad} are outside {NODE_ID_MIN}..{NODE_ID_MAX}")
    if tick_period_s is not None and not tick_period_s > 0:
        raise BusLoadError(f"tick period must be positive, not {tick_period_s}")
    out = []
    for kind, spec in get_codec().messages.items():
        if not spec.cycle_time_ms or (kind in SENSOR_KINDS and not sensors):
            continue
        period = spec.cycle_time_ms / 1000.0
        if tick_period_s is not None and kind not in HEARTBEAT_KINDS:
            period = tick_period_s
        count = 1 if spec.function_code is None else len(ids)
        sec = layouts.get(kind)
        if sec is not None and sec.fd:
            nominal, data = fd_frame_bits(sec.message.length, False, stuffing)
            out.append(Traffic(kind, count, 1.0 / period, nominal, data))
            continue
        length = sec.message.length if sec is not None else spec.length
        out.append(Traffic(kind, count, 1.0 / period, frame_bits(length, False, stuffing)))
    return out


def _profile_layouts(profile: str | None) -> dict:
    """The secured layouts of ``profile`` by message kind (empty for the plain DBC)."""
    if profile in (None, "off"):
        return {}
    from dbc import secoc_layout

    if profile not in secoc_layout.PROFILES:
        raise BusLoadError(
            f"unknown SecOC profile {profile!r} (off, {', '.join(secoc_layout.PROFILES)})"
        )
    return secoc_layout.secured(profile)


@dataclass(frozen=True)
class LoadReport:
    """Bus load of a traffic mix at several bitrates."""

    traffic: tuple[Traffic, ...]
    loads: dict[int, float]  # bitrate -> load fraction (wire time per second)
    stuffing: str
    profile: str = "off"
    data_bitrate: int = FD_DATA_BITRATE  # of the CAN FD data phase, when there is one

    @property
    def frames_per_s(self) -> float:
        return sum(t.total_frames_per_s for t in self.traffic)

    @property
    def bits_per_s(self) -> float:
        """Nominal-rate bits per second."""
        return sum(t.bits_per_s for t in self.traffic)

    @property
    def data_bits_per_s(self) -> float:
        """CAN FD data-phase bits per second (0 without FD frames)."""
        return sum(t.data_bits_per_s for t in self.traffic)

    def over(self, threshold: float = WARN_LOAD) -> list[int]:
        """Bitrates at which the load exceeds ``threshold``."""
        return [b for b, load in self.loads.items() if load > threshold]


def traffic_load(
    traffic: Iterable[Traffic],
    bitrates: Iterable[int] = BITRATES,
    stuffing: str = "worst",
    profile: str = "off",
    data_bitrate: int = FD_DATA_BITRATE,
) -> LoadReport:
    """Load of ``traffic`` at each nominal bitrate: nominal bits / bitrate plus CAN FD
    data-phase bits / ``data_bitrate``."""
    items = tuple(traffic)
    bits = sum(t.bits_per_s for t in items)
    data = sum(t.data_bits_per_s for t in items)
    extra = load_fraction(data, data_bitrate) if data else 0.0
    loads = {b: load_fraction(bits, b) + extra for b in bitrates}
    return LoadReport(items, loads, stuffing, profile, data_bitrate)


def node_load(
    node_ids: Iterable[int],
    bitrates: Iterable[int] = BITRATES,
    stuffing: Stuffing = "worst",
    tick_period_s: float | None = None,
    profile: str = "off",
    sensors: bool = False,
) -> LoadReport:
    """Load of the DBC traffic of these nodes (:func:`dbc_traffic`, in the frames of SecOC
    ``profile``, with the Sense and Soc frames when ``sensors``) at each bitrate."""
    traffic = dbc_traffic(node_ids, stuffing, tick_period_s, profile, sensors)
    return traffic_load(traffic, bitrates, stuffing, profile or "off")


def scenario_load(
    scenario: Scenario,
    bitrates: Iterable[int] = BITRATES,
    stuffing: Stuffing = "worst",
    tick_period_s: float | None = None,
    profile: str | None = None,
) -> LoadReport:
    """Load of a scenario's traffic (its node ids, in the frames of its SecOC profile unless
    ``profile`` names another; the Sense and Soc frames when it has ``[sensors]``) at the DBC
    cycle times, per bitrate.

    The scenario's ``timing.period_s`` is *simulated* time per tick; on the bus a tick takes
    the DBC cycle time (100 ms) unless ``tick_period_s`` says otherwise.
    """
    if profile is None:
        profile = scenario.security.profile
    sensors = getattr(scenario, "sensors", None) is not None
    return node_load(scenario.node_ids, bitrates, stuffing, tick_period_s, profile, sensors)
