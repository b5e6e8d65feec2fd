"""The secured layouts of the bess-hil messages: one per SecOC profile (``classic``, ``fd``).

The plain layout (:mod:`dbc.layout`, ``dbc/bess_hil.dbc``) protects Est, Meas, Cmd and Diag
with a CRC-8 and a 4-bit alive counter that anyone on the bus can compute. A secured layout
puts an authenticator (a truncated AES-CMAC, :mod:`dbc.secoc.cmac`) and the truncated part
of a freshness value in its place. The payload signals keep their names; what a layout gives up
is said per message in :data:`GIVEN_UP` and in the DBC comments.

Profile ``classic`` (8-byte classic CAN frames; the MAC replaces CRC and counter):

=========  =======  ===========================================================  ==========
message    bytes    bits (Intel start|length)                                    MAC bits
=========  =======  ===========================================================  ==========
Sync       8        Tick 0|24, PeriodMs 24|16, Mac 40|24                         24
Nmt        8        Command 0|8, NodeId 8|8, Freshness 16|12, Seq 28|4, Mac 32|32  32
RunEnd     8        Freshness 0|24 (its Tick), Reason 24|8, Mac 32|32            32
Est_n      8        Freshness 0|4, PowerEstimate 4|18, SocEstimate 22|18, Mac 40|24  24
Meas_n     8        Freshness 0|3, SoC 3|17, Load 20|20, Mac 40|24               24
Cmd_n      8        Freshness 0|8, Mode 8|2, PowerSetpoint 10|20, Mac 32|32      32
Sense_n    8        Freshness 0|3, PackVoltage 3|17, PackCurrent 20|20, Mac 40|24  24
Soc_n      8        Freshness 0|8, SocMeasured 8|17, Rest 25|1, Mac 32|32        32
Diag_n     8        unchanged (CRC + alive counter): no room for a MAC            --
Heartbeat  1        unchanged (CiA 301, DLC 1): cannot carry a MAC               --
=========  =======  ===========================================================  ==========

Profile ``fd`` (CAN FD, 24 data bytes; the payload keeps its plain positions, the CRC byte
becomes 8 bits of truncated freshness, the alive counter stays (authenticated), bytes 8..23
hold the full 128-bit CMAC):
Sync carries Tick 0|32, PeriodMs 32|16, Epoch 48|16; Nmt Command, NodeId, Freshness 16|16,
Seq 32|8; RunEnd Freshness 0|32 (its Tick, at the plain position), Reason 32|8; Est, Meas, Cmd, Sense, Diag, Soc: Freshness 0|8, AliveCounter 8|4 and their plain signals; MacLo 64|64 and
MacHi 128|64 in every secured message. Heartbeat unchanged (CiA 301).

The freshness value (FV) of a frame is (epoch, tick, seq): the epoch counts simulator starts,
the tick is the Sync tick the frame belongs to, seq numbers frames of one data ID within a tick
(NMT only; 0 elsewhere). ``Freshness`` carries the tick's low bits (Sync: the tick itself,
truncated to 24 bits in ``classic``; RunEnd: its ``Tick`` signal, the last tick of the run);
receivers rebuild the full value from their last authenticated Sync
(:mod:`dbc.secoc.freshness`). Sync, Nmt and RunEnd are the simulator's, under the network key.

The alive counter keeps the one rule of the plain layout (:data:`dbc.layout.E2E_COMMENTS`: it
numbers the sender's transmission slots). ``fd`` carries it, authenticated. ``classic`` gives it
up in Est, Meas and Cmd; the receiving endpoint rebuilds the plain frame's counter: the tick of
the freshness value for a per-tick message, the count of that data ID's authenticated frames
for an event-triggered Est (:mod:`dbc.secoc.endpoint`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from dbc.layout import BY_KIND, E2E_SIGNALS, NMT_BASE, RUN_END, Message, Signal

PROFILES: tuple[str, ...] = ("classic", "fd")
#: The NMT command frame (CiA 301, id 0x000): plain form DLC 2 (command specifier, node-ID).
NMT_ID = NMT_BASE.function_code
#: CAN FD data length of the secured FD frames, bytes.
FD_LENGTH = 24


@dataclass(frozen=True)
class Secured:
    """The secured form of one message kind in one profile.

    ``message``: the layout as the DBC shows it (payload signals, ``Freshness``, MAC fields);
    ``payload``: the payload signals in this layout, same names as the plain ones;
    ``fresh_bits``: width of the truncated tick; ``seq_bits``: width of the in-frame sequence
    number (0: none); ``epoch_bits``: width of an in-frame epoch (0: none);
    ``mac_start``/``mac_bits``: where the truncated MAC sits; ``fd``: a CAN FD frame.
    ``secured`` false: the message keeps its plain layout (no MAC in this profile).
    """

    kind: str
    message: Message
    payload: tuple[Signal, ...]
    fresh_start: int = 0
    fresh_bits: int = 0
    seq_start: int = 0
    seq_bits: int = 0
    epoch_start: int = 0
    epoch_bits: int = 0
    mac_start: int = 0
    mac_bits: int = 0
    fd: bool = False
    secured: bool = True


def _u(name: str, start: int, length: int, comment: str, unit: str = "1") -> Signal:
    return Signal(name, start, length, 1, 0, 0, (1 << length) - 1, unit, comment)


def _fresh(start: int, length: int) -> Signal:
    return _u(
        "Freshness",
        start,
        length,
        f"Truncated freshness value: the low {length} bits of the Sync tick the frame belongs "
        "to; receivers rebuild the full value (epoch, tick) from their last authenticated Sync.",
        "tick",
    )


def _mac_signals(start: int, bits: int) -> tuple[Signal, ...]:
    what = "AES-CMAC over data ID, authentic payload and full freshness value"
    if bits <= 64:
        return (_u("Mac", start, bits, f"Authenticator: the first {bits} bits of the {what}."),)
    return (
        _u("MacLo", start, 64, f"Authenticator bytes 0..7 of the 128-bit {what}."),
        _u("MacHi", start + 64, 64, f"Authenticator bytes 8..15 of the 128-bit {what}."),
    )


def _moved(sig: Signal, start: int, length: int | None = None, offset: float | None = None):
    """``sig`` at another start bit, optionally narrower (same resolution, shorter range)."""
    if length is None:
        return replace(sig, start=start)
    off = sig.offset if offset is None else offset
    top = (1 << length) - (2 if sig.sna else 1)
    maximum = round(off + top * sig.scale, 10)
    return replace(sig, start=start, length=length, offset=off, minimum=off, maximum=maximum)


#: The plain NMT command (CiA 301, DLC 2), as ``dbc/bess_hil.dbc`` defines it.
_NMT_PLAIN = NMT_BASE


def _sig(kind: str, name: str) -> Signal:
    return next(s for s in BY_KIND[kind].signals if s.name == name)


def _run_end_sig(name: str) -> Signal:
    return next(s for s in RUN_END.signals if s.name == name)


def _secured(
    base: Message,
    payload: tuple[Signal, ...],
    length: int,
    fd: bool,
    mac: tuple[int, int],
    fresh: tuple[int, int] | None,
    seq: tuple[int, int] | None = None,
    epoch: tuple[int, int] | None = None,
    note: str = "",
) -> Secured:
    extra: list[Signal] = []
    if fresh is not None:
        extra.append(_fresh(*fresh))
    if seq is not None:
        extra.append(_u("Seq", *seq, "Sequence number of this data ID within the tick."))
    if epoch is not None:
        extra.append(
            _u("Epoch", *epoch, "Low bits of the epoch (simulator starts) of the freshness value.")
        )
    extra.extend(_mac_signals(*mac))
    comment = f"{base.comment} Secured ({'CAN FD' if fd else 'classic CAN'}): {mac[1]}-bit MAC."
    if note:
        comment += f" {note}"
    msg = replace(base, length=length, e2e=False, comment=comment, signals=(*payload, *extra))
    return Secured(
        kind=base.kind,
        message=msg,
        payload=payload,
        fresh_start=fresh[0] if fresh else 0,
        fresh_bits=fresh[1] if fresh else 0,
        seq_start=seq[0] if seq else 0,
        seq_bits=seq[1] if seq else 0,
        epoch_start=epoch[0] if epoch else 0,
        epoch_bits=epoch[1] if epoch else 0,
        mac_start=mac[0],
        mac_bits=mac[1],
        fd=fd,
    )


def _plain(base: Message, why: str) -> Secured:
    msg = replace(base, comment=f"{base.comment} Not authenticated in this profile: {why}")
    return Secured(kind=base.kind, message=msg, payload=base.signals, secured=False)


#: What each classic-CAN secured message gives up against the plain layout.
GIVEN_UP: dict[str, str] = {
    "Sync": "Tick is sent as its low 24 bits (receivers extend it from the last Sync; a run "
    "may not jump 2^23 ticks); nothing else.",
    "Nmt": "nothing (the plain NMT frame has DLC 2; the secured one DLC 8).",
    "RunEnd": "Tick is sent as its low 24 bits, the frame's freshness (receivers rebuild it "
    "from their last authenticated Sync); nothing else.",
    "Est": "PowerEstimate and SocEstimate keep their 1e-5 resolution but shrink from 20 to 18 "
    "bits: PowerEstimate -1.31071 .. 1.31071 1/h (plain -5 .. 5.48574), SocEstimate -0.5 .. "
    "2.12142 (plain -5 .. 5.48574); the sender saturates a value outside (counted).",
    "Meas": "nothing: SoC 17 and Load 20 bits as plain; the truncated freshness is 3 bits "
    "(a Meas may arrive up to 6 ticks late).",
    "Cmd": "nothing: Mode and PowerSetpoint as plain, 8 bits of freshness, a 32-bit MAC.",
    "Sense": "PackVoltage keeps its 1 mV resolution but shrinks from 18 to 17 bits: 0 .. "
    "131.07 V (plain 0 .. 262.142 V; a scenario whose pack can exceed it is refused); "
    "PackCurrent as plain; the truncated freshness is 3 bits, as Meas's.",
    "Soc": "nothing: SocMeasured and Rest as plain, 8 bits of freshness, a 32-bit MAC.",
    "Diag": "not authenticated: its 52 bits of diagnostics leave 12 bits, no room for a "
    "24-bit MAC; it keeps CRC and counter (diagnostics change nothing a node or the plant does).",
    "Heartbeat": "not authenticated: the CiA 301 heartbeat has DLC 1.",
}


def _classic() -> tuple[Secured, ...]:
    sync = BY_KIND["Sync"]
    tick = replace(
        _sig("Sync", "Tick"),
        length=24,
        maximum=(1 << 24) - 1,
        comment="Tick number, its low 24 bits (the Sync's freshness value); receivers extend "
        "it to 32 bits from the last authenticated Sync.",
    )
    est = (
        _moved(_sig("Est", "PowerEstimate"), 4, 18, -1.31071),
        _moved(_sig("Est", "SocEstimate"), 22, 18, -0.5),
    )
    meas = (_moved(_sig("Meas", "SoC"), 3), _moved(_sig("Meas", "Load"), 20))
    cmd = (_moved(_sig("Cmd", "PowerSetpoint"), 10), _moved(_sig("Cmd", "Mode"), 8))
    sense = (
        _moved(_sig("Sense", "PackVoltage"), 3, 17),
        _moved(_sig("Sense", "PackCurrent"), 20),
    )
    soc = (_moved(_sig("Soc", "SocMeasured"), 8), _moved(_sig("Soc", "Rest"), 25))
    nmt = _NMT_PLAIN.signals
    reason = _moved(_run_end_sig("Reason"), 24)
    return (
        _secured(
            sync, (tick, _moved(_sig("Sync", "PeriodMs"), 24)), 8, False, (40, 24), None,
            note=GIVEN_UP["Sync"],
        ),
        _secured(_NMT_PLAIN, nmt, 8, False, (32, 32), (16, 12), seq=(28, 4)),
        _secured(RUN_END, (reason,), 8, False, (32, 32), (0, 24), note=GIVEN_UP["RunEnd"]),
        _secured(BY_KIND["Est"], est, 8, False, (40, 24), (0, 4), note=GIVEN_UP["Est"]),
        _secured(BY_KIND["Meas"], meas, 8, False, (40, 24), (0, 3)),
        _secured(BY_KIND["Cmd"], cmd, 8, False, (32, 32), (0, 8)),
        _secured(BY_KIND["Sense"], sense, 8, False, (40, 24), (0, 3), note=GIVEN_UP["Sense"]),
        _secured(BY_KIND["Soc"], soc, 8, False, (32, 32), (0, 8)),
        _plain(BY_KIND["Diag"], GIVEN_UP["Diag"]),
        _plain(BY_KIND["Heartbeat"], GIVEN_UP["Heartbeat"]),
    )  # fmt: skip


def _fd() -> tuple[Secured, ...]:
    mac = (64, 128)
    sync = BY_KIND["Sync"]
    out = [
        _secured(sync, sync.signals, FD_LENGTH, True, mac, None, epoch=(48, 16)),
        _secured(_NMT_PLAIN, _NMT_PLAIN.signals, FD_LENGTH, True, mac, (16, 16), seq=(32, 8)),
        _secured(RUN_END, (_run_end_sig("Reason"),), FD_LENGTH, True, mac, (0, 32)),
    ]
    counter = next(s for s in E2E_SIGNALS if s.name == "AliveCounter")
    for kind in ("Est", "Meas", "Cmd", "Sense", "Diag", "Soc"):
        payload = (*BY_KIND[kind].signals, counter)
        out.append(_secured(BY_KIND[kind], payload, FD_LENGTH, True, mac, (0, 8)))
    out.append(_plain(BY_KIND["Heartbeat"], "the CiA 301 heartbeat has DLC 1."))
    return tuple(out)


_PROFILES: dict[str, tuple[Secured, ...]] = {"classic": _classic(), "fd": _fd()}


def secured(profile: str) -> dict[str, Secured]:
    """The secured messages of ``profile`` by kind (Sync, Nmt, RunEnd, Est, Meas, Cmd, Sense,
    Diag, Soc, Heartbeat)."""
    try:
        return {s.kind: s for s in _PROFILES[profile]}
    except KeyError:
        raise ValueError(
            f"unknown SecOC profile {profile!r} (one of {', '.join(PROFILES)})"
        ) from None


def messages(profile: str) -> tuple[Message, ...]:
    """The messages of ``profile`` as the DBC shows them, in the order of their identifiers."""
    return tuple(sorted((s.message for s in _PROFILES[profile]), key=lambda m: m.function_code))


def check_profile(profile: str) -> None:
    """Every secured message fits its length and its fields do not overlap (ValueError)."""
    for s in _PROFILES[profile]:
        used = 0
        for sig in s.message.signals:
            bits = ((1 << sig.length) - 1) << sig.start
            if sig.start + sig.length > 8 * s.message.length:
                raise ValueError(
                    f"{profile} {s.kind}.{sig.name} ends past {s.message.length} bytes"
                )
            if used & bits:
                raise ValueError(f"{profile} {s.kind}.{sig.name} overlaps another signal")
            used |= bits
        if s.secured and s.message.length > 8 and not s.fd:
            raise ValueError(f"{profile} {s.kind}: more than 8 bytes needs CAN FD")


#: The shipped DBC file of each profile (next to ``bess_hil.dbc``).
DBC_NAMES: dict[str, str] = {"classic": "bess_hil_secoc.dbc", "fd": "bess_hil_secoc_fd.dbc"}


def network_comment(profile: str) -> str:
    """The DBC's network comment for ``profile``."""
    frames = "classic CAN, 8 data bytes" if profile == "classic" else "CAN FD, 24 data bytes"
    return (
        f"bess-hil, SecOC profile {profile} ({frames}): the messages of bess_hil.dbc with "
        "AUTOSAR SecOC-style authentication. Authenticator = AES-CMAC (RFC 4493) over the data "
        "ID (frame id, 2 bytes big-endian), the frame's bytes with the MAC fields zeroed, and "
        "the full freshness value (epoch 4 bytes, tick 4 bytes, seq 1 byte, big-endian), "
        "truncated to the Mac field(s). Freshness carries the low bits of the tick; receivers "
        "rebuild the full value from their last authenticated Sync and drop a frame as bad_mac "
        "or stale_freshness. The MAC replaces CRC and alive counter; where a layout has no "
        "AliveCounter the receiver rebuilds the plain one by the rule of bess_hil.dbc (per-tick "
        "messages: the tick of the freshness value; event-triggered Est: the Est frames of that "
        "data ID it authenticated). Keys: per-link for Meas, "
        "Cmd and (CAN FD) Diag, per-sender for Est, one network key for Sync, NMT and RunEnd "
        "(docs/secoc.md). "
        "Identifiers, byte order and SNA as in bess_hil.dbc. Generated from dbc/secoc_layout.py "
        "by python -m dbc.generate: edit the layout, not this file."
    )
