"""The codec: node-ID mapping, round trips at the range limits, E2E, every drop reason."""

from __future__ import annotations

import math

import can
import cantools
import pytest

from dbc import dbc_path, e2e
from dbc.codec import (
    KINDS,
    SIGNALS,
    Codec,
    Decoded,
    DropReason,
    FrameChecker,
    Mode,
    NodeState,
    get_codec,
)
from dbc.errors import BessHilError, DbcError, DecodeError, EncodeError

NODES = (1, 2, 127)


@pytest.fixture(scope="module")
def codec() -> Codec:
    return get_codec()


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(dbc_path()))


def _name(kind: str, node: int | None) -> str:
    """The DBC message name of ``kind`` for ``node``: ``Sync`` or ``Est_3``."""
    return kind if node is None else f"{kind}_{node}"


def _typical(kind: str) -> dict:
    return {
        "Sync": {"Tick": 42, "PeriodMs": 10_000},
        "Est": {"PowerEstimate": 0.06, "SocEstimate": 0.65},
        "Meas": {"SoC": 0.8, "Load": 0.07},
        "Cmd": {"PowerSetpoint": -0.25, "Mode": Mode.Charge},
        "Sense": {"PackVoltage": 51.812, "PackCurrent": -5.437},
        "Soc": {"SocMeasured": 0.63125, "Rest": 1},
        "Diag": {
            "MaxXiPower": 0.452,
            "MaxXiSoc": 0.968,
            "FunnelViolations": 2,
            "DroppedFrames": 3,
            "Neighbours": 2,
        },
        "Heartbeat": {"NodeState": NodeState.Operational},
    }[kind]


def _limit_values(sig) -> list:
    """Both range limits, one resolution step inside each, and SNA where there is one."""
    if sig.choices:
        return sorted(sig.choices)
    steps = (sig.raw_min, sig.raw_min + 1, sig.raw_max - 1, sig.raw_max)
    if sig.is_integer:
        values = list(steps)
    else:
        # the float nearest the decimal value on the grid, as a user writes it (e.g. -4.99999)
        values = [round(r * sig.scale + sig.offset, 9) for r in steps]
    if sig.sna is not None:
        values.append(None)
    return values


def _cases(codec: Codec):
    for kind in KINDS:
        spec = codec.messages[kind]
        nodes = (None,) if spec.function_code is None else NODES
        for node in nodes:
            for sig in spec.signals:
                for value in _limit_values(sig):
                    yield kind, node, sig, value


def test_round_trip_of_every_message_at_its_limits(codec):
    n = 0
    for kind, node, sig, value in _cases(codec):
        signals = dict(_typical(kind))
        signals[sig.name] = value
        counter = n % 16
        msg = codec.encode(kind, node, signals, counter=counter)
        d = codec.decode(msg)
        assert isinstance(d, Decoded)
        assert (d.kind, d.node_id, d.frame_id) == (kind, node, msg.arbitration_id)
        # exact: a value on the signal's grid comes back as the very same float
        assert d.signals == {k: (None if v is None else v) for k, v in signals.items()}, (
            kind,
            node,
            sig.name,
            value,
        )
        if codec.messages[kind].e2e:
            assert d.counter == counter
        else:
            assert d.counter is None
        n += 1
    # 6 messages; the per-node ones for 3 node ids
    assert n > 100


def test_raw_values_at_the_limits_match_cantools(codec, db):
    """Our packing is the DBC's: cantools decodes our bytes to the same raw values."""
    for kind, node, sig, value in _cases(codec):
        signals = dict(_typical(kind))
        signals[sig.name] = value
        fid, data = codec.encode_data(kind, node, signals, counter=5)
        dbc_msg = db.get_message_by_name(_name(kind, node))
        assert dbc_msg.frame_id == fid
        raw = dbc_msg.decode(bytes(data), scaling=False, decode_choices=False)
        if value is None:
            expected = sig.sna
        elif sig.choices:
            expected = int(value)
        else:
            expected = round((value - sig.offset) / sig.scale)
        assert raw[sig.name] == expected, (kind, node, sig.name, value)
        assert sig.raw_min <= raw[sig.name] <= sig.raw_max or value is None
        if codec.messages[kind].e2e:
            assert raw["AliveCounter"] == 5
            assert raw["Crc"] == e2e.e2e_crc(fid, data)


def test_bytes_equal_cantools_encode(codec, db):
    """Every message kind, every node-ID: our bytes are cantools' own encode of the message
    the DBC defines at that id (and the id is that message's)."""
    n = 0
    for kind in KINDS:
        nodes = [None] if kind == "Sync" else range(1, 128)
        for node in nodes:
            signals = _typical(kind)
            fid, data = codec.encode_data(kind, node, signals, counter=node or 9)
            plain = {
                k: int(v) if isinstance(v, (Mode, NodeState)) else v for k, v in signals.items()
            }
            dbc_msg = db.get_message_by_frame_id(fid)
            assert dbc_msg.name == _name(kind, node)
            if codec.messages[kind].e2e:
                plain.update(AliveCounter=(node or 9) % 16, Crc=data[0])
            assert dbc_msg.encode(plain) == bytes(data), (kind, node)
            assert len(data) == dbc_msg.length
            n += 1
    assert n == 1 + 7 * 127


def test_heartbeat_is_the_cia_301_one(codec):
    """COB-ID 0x700 + node-ID, DLC 1, the one byte is the NMT state; no CRC, no counter."""
    for state in NodeState:
        msg = codec.encode("Heartbeat", 42, {"NodeState": state})
        assert (msg.arbitration_id, msg.dlc, bytes(msg.data)) == (0x72A, 1, bytes([state]))
        d = codec.decode(msg)
        assert (d.kind, d.node_id, d.signals, d.counter) == (
            "Heartbeat",
            42,
            {"NodeState": state},
            None,
        )
    # a CANopen node's heartbeat, as any CANopen stack sends it, decodes
    raw = can.Message(arbitration_id=0x705, data=b"\x7f", is_extended_id=False)
    assert codec.decode(raw).signals == {"NodeState": NodeState.PreOperational}
    # no CRC: a byte that is no NMT state is what marks a stray frame on a heartbeat id
    for byte in (1, 6, 126, 128, 255):
        with pytest.raises(DecodeError) as err:
            codec.decode(can.Message(arbitration_id=0x705, data=[byte], is_extended_id=False))
        assert err.value.kind == DropReason.BAD_VALUE == "bad_value"
        assert "NodeState raw" in str(err.value)
    # the counter argument is ignored (there is none), repeated heartbeats are all accepted
    rx = codec.checker()
    beat = codec.encode("Heartbeat", 3, {"NodeState": 5}, counter=7)
    assert all(rx.receive(beat) is not None for _ in range(3))


def test_diag_fits_64_bits_and_carries_both_channels(codec, db):
    lay = codec.messages["Diag"]
    used = 0
    for sig in db.get_message_by_name("Diag_1").signals:
        bits = ((1 << sig.length) - 1) << sig.start
        assert not used & bits, sig.name
        used |= bits
    assert used == (1 << 64) - 1  # every bit of the 8 bytes is assigned, none overlaps
    assert lay.length == 8 and lay.e2e and lay.function_code == 0x380
    for name in ("MaxXiPower", "MaxXiSoc"):
        sig = codec.signal("Diag", name)
        assert (sig.length, sig.scale, sig.sna, sig.maximum) == (12, 0.001, 4095, 4.094)
    d = codec.decode(codec.encode("Diag", 2, _typical("Diag"), counter=3))
    assert (d.signals["MaxXiPower"], d.signals["MaxXiSoc"]) == (0.452, 0.968)


@pytest.mark.parametrize(
    "kind, base", [("Est", 0x180), ("Meas", 0x200), ("Cmd", 0x280), ("Diag", 0x380)]
)
def test_node_id_mapping(codec, kind, base):
    for node in (1, 2, 64, 127):
        fid = codec.frame_id(kind, node)
        assert fid == base + node
        assert codec.parse_id(fid) == (kind, node)
    assert codec.frame_id("Heartbeat", 127) == 0x77F
    assert codec.frame_id("Sync") == 0x080
    assert codec.parse_id(0x080) == ("Sync", None)
    assert codec.parse_id(base) is None  # node-ID 0 is not a node


def test_counter_is_taken_modulo_16(codec):
    d = codec.decode(codec.encode("Est", 3, _typical("Est"), counter=17))
    assert d.counter == 1


def test_counter_must_be_an_int(codec):
    with pytest.raises(EncodeError, match="alive counter None is not an int"):
        codec.encode("Est", 3, _typical("Est"), counter=None)
    # Sync has no counter: None is fine
    assert codec.decode(codec.encode("Sync", None, _typical("Sync"), counter=None)).counter is None


def test_value_table_names_and_members_encode(codec):
    for mode in ("Discharge", Mode.Discharge, 1):
        d = codec.decode(codec.encode("Cmd", 4, {"PowerSetpoint": 0.1, "Mode": mode}))
        assert d.signals["Mode"] == Mode.Discharge == 1


def test_codec_is_built_once():
    assert get_codec() is get_codec()


# ---------------------------------------------------------------------- E2E
def test_crc8_sae_j1850_check_value():
    assert e2e.crc8(b"123456789") == 0x4B
    assert len(e2e.CRC8_TABLE) == 256


def test_crc_covers_the_data_id(codec):
    """The same payload under another node's id fails the CRC: the id is protected."""
    msg = codec.encode("Est", 5, _typical("Est"), counter=1)
    assert msg.data[0] == e2e.e2e_crc(0x185, msg.data)
    spoofed = can.Message(arbitration_id=0x186, data=msg.data, is_extended_id=False)
    with pytest.raises(DecodeError) as err:
        codec.decode(spoofed)
    assert err.value.kind == DropReason.BAD_CRC.value


def test_every_single_bit_flip_is_detected(codec):
    msg = codec.encode("Diag", 9, _typical("Diag"), counter=4)
    for bit in range(64):
        data = bytearray(msg.data)
        data[bit // 8] ^= 1 << (bit % 8)
        bad = can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)
        with pytest.raises(DecodeError) as err:
            codec.decode(bad)
        assert err.value.kind == "bad_crc"


# ---------------------------------------------------------------------- encode errors
@pytest.mark.parametrize(
    "signal, value",
    [
        ("PowerEstimate", 5.48575),  # one step above the top
        ("PowerEstimate", -5.00001),  # one step below the bottom
        ("PowerEstimate", 1e9),
        ("SocEstimate", math.nan),
        ("SocEstimate", math.inf),
    ],
)
def test_out_of_range_is_refused_not_clipped(codec, signal, value):
    signals = dict(_typical("Est"), **{signal: value})
    with pytest.raises(EncodeError) as err:
        codec.encode("Est", 12, signals)
    text = str(err.value)
    assert err.value.frame_id == 0x18C
    for part in (
        "Est node 12",
        signal,
        repr(value),
        "[-5, 5.48574]",
        "1/h" if signal[0] == "P" else "",
    ):
        assert part in text
    assert isinstance(err.value, ValueError) and isinstance(err.value, BessHilError)


def test_encode_refusals(codec):
    cases = [
        ("Meas", 1, {"SoC": 1.4, "Load": 0.0}, "SoC = 1.4 out of range"),
        ("Meas", 1, {"SoC": -0.1, "Load": 0.0}, "allowed [0, 1.3107]"),
        ("Meas", 1, {"SoC": 0.5}, "missing signal(s) Load"),
        ("Meas", 1, {"SoC": 0.5, "Load": 0.0, "Lod": 1}, "unknown signal(s) Lod"),
        ("Meas", 1, {"SoC": 0.5, "Lod": 0.0}, "unknown signal(s) Lod; missing signal(s) Load"),
        ("Meas", 1, {"SoC": "0.5", "Load": 0.0}, "is not a number"),
        ("Sync", None, {"Tick": None, "PeriodMs": 100}, "has no SNA value"),
        ("Sync", None, {"Tick": 1.5, "PeriodMs": 100}, "is not a whole number"),
        ("Sync", None, {"Tick": 2**32, "PeriodMs": 100}, "out of range"),
        ("Cmd", 3, {"PowerSetpoint": 0.0, "Mode": 4}, "not in its value table"),
        ("Cmd", 3, {"PowerSetpoint": 0.0, "Mode": "Boost"}, "not in its value table"),
        ("Heartbeat", 3, {"NodeState": 3}, "not in its value table"),
        ("Heartbeat", 3, {"NodeState": 5, "MaxXi": 0.1}, "unknown signal(s) MaxXi"),
        ("Diag", 3, dict(_typical("Diag"), Neighbours=16), "allowed [0, 15]"),
        ("Diag", 3, dict(_typical("Diag"), MaxXiSoc=4.095), "or None (SNA)"),
        ("Est", 0, _typical("Est"), "node_id must be an int 1..127"),
        ("Est", 128, _typical("Est"), "node_id must be an int 1..127"),
        ("Est", None, _typical("Est"), "node_id must be an int 1..127"),
        ("Sync", 1, _typical("Sync"), "Sync carries no node-ID"),
        ("Status", 1, {}, "unknown message kind 'Status'"),
    ]
    for kind, node, signals, needle in cases:
        with pytest.raises(EncodeError) as err:
            codec.encode(kind, node, signals)
        assert needle in str(err.value), (kind, signals, str(err.value))


# ---------------------------------------------------------------------- decode drops
def _frame(fid: int, data, **kw) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, **kw)


def test_drop_reason_strings():
    assert [r.value for r in DropReason] == [
        "unknown_id",
        "wrong_length",
        "bad_crc",
        "repeated_counter",
        "stale_counter",
        "bad_value",
        "sync_period",
        "sync_repeated",
        "sync_behind",
        "sync_ahead",
        "unknown_node",
    ]


def test_unknown_id(codec):
    good = codec.encode("Est", 1, _typical("Est"))
    for bad in (
        _frame(0x180, good.data),  # node-ID 0
        _frame(0x7FF, good.data),
        _frame(0x300, good.data),
        can.Message(arbitration_id=0x181, data=good.data, is_extended_id=True),
        can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False),
    ):
        with pytest.raises(DecodeError) as err:
            codec.decode(bad)
        assert err.value.kind == DropReason.UNKNOWN_ID
        assert err.value.frame_id == bad.arbitration_id


def test_wrong_length(codec):
    good = codec.encode("Meas", 2, _typical("Meas"))
    for data in (good.data[:7], bytes(good.data) + b"\x00", b""):
        with pytest.raises(DecodeError) as err:
            codec.decode(_frame(0x202, data))
        assert err.value.kind == "wrong_length"
        assert "expected 8" in str(err.value)
    with pytest.raises(DecodeError) as err:
        codec.decode(_frame(0x080, bytes(7)))  # Sync too
    assert err.value.kind == "wrong_length"


def test_checker_counts_every_reason(codec):
    rx = codec.checker(max_delta=3)
    assert isinstance(rx, FrameChecker)

    def est(counter, node=1):
        return codec.encode("Est", node, _typical("Est"), counter=counter)

    assert rx.receive(est(0)).counter == 0  # first frame of a sender: accepted
    assert rx.receive(est(1)) is not None
    # repeated counter
    with pytest.raises(DecodeError) as err:
        rx.check(est(1))
    assert err.value.kind == "repeated_counter"
    # delta 3 = two frames lost, tolerated with max_delta 3
    assert rx.receive(est(4)) is not None
    # delta 4 > 3: stale; the next consecutive frame is accepted again (resync)
    with pytest.raises(DecodeError) as err:
        rx.check(est(8))
    assert err.value.kind == "stale_counter"
    assert rx.receive(est(9)) is not None
    # wrap-around 15 -> 0 is a normal step
    for c in range(10, 16):
        assert rx.receive(est(c)) is not None
    assert rx.receive(est(16)).counter == 0
    # counters are per (kind, node): node 2 and Cmd of node 1 start fresh
    assert rx.receive(est(0, node=2)) is not None
    assert rx.receive(codec.encode("Cmd", 1, _typical("Cmd"), counter=0)) is not None
    # bad CRC, wrong length, unknown id
    bad = est(1)
    bad.data[3] ^= 0x10
    assert rx.receive(bad) is None
    assert rx.receive(_frame(0x181, bytes(est(1).data[:6]))) is None
    assert rx.receive(_frame(0x123, bytes(8))) is None
    # Sync has no counter: the same tick twice is a repeated Sync (dbc/syncrule.py)
    sync = codec.encode("Sync", None, _typical("Sync"))
    assert rx.receive(sync) is not None and rx.receive(sync) is None
    assert rx.drops == {
        "repeated_counter": 1,
        "stale_counter": 1,
        "bad_crc": 1,
        "wrong_length": 1,
        "unknown_id": 1,
        "sync_repeated": 1,
    }
    assert rx.accepted == 14  # 0, 1, 4, 9, 10..15, 0, node 2, Cmd, Sync


def test_checker_reset_and_bounds(codec):
    rx = codec.checker()
    frame = codec.encode("Diag", 5, _typical("Diag"), counter=3)
    assert rx.receive(frame) is not None
    assert rx.receive(frame) is None
    rx.reset("Diag", 5)
    assert rx.receive(frame) is not None  # a restarted sender is accepted again
    with pytest.raises(ValueError):
        codec.checker(max_delta=0)
    with pytest.raises(ValueError):
        codec.checker(max_delta=16)


# ---------------------------------------------------------------------- DBC problems
def test_missing_or_broken_dbc_raises_dbc_error(tmp_path):
    with pytest.raises(DbcError) as err:
        Codec(tmp_path / "nope.dbc")
    assert isinstance(err.value.__cause__, FileNotFoundError)
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ this is not a dbc\n")
    with pytest.raises(DbcError) as err:
        Codec(broken)
    assert err.value.__cause__ is not None


@pytest.mark.parametrize(
    "old, new, needle",
    [
        (" Load ", " Lode ", "message Meas_1: signals"),
        ('BA_ "FunctionCode" BO_ 385 384;', 'BA_ "FunctionCode" BO_ 385 512;', "FunctionCode"),
        ('BA_ "NodeId" BO_ 900 4;', 'BA_ "NodeId" BO_ 900 5;', "message Diag_4: attributes"),
        ("BO_ 900 Diag_4:", "BO_ 900 Diag_four:", "message Diag_4: missing"),
        ("VAL_ 513 SoC 131071", "VAL_ 513 SoC 131070", "SNA must be the all-ones"),
        ("[0|1.3107]", "[0|1.31071]", "does not fit"),
        # one node's copy scaled differently: every node must have node 1's layout
        (
            'BO_ 461 Est_77: 8 Node\n SG_ Crc : 0|8@1+ (1,0) [0|255] "1" Node,BusSim\n'
            ' SG_ AliveCounter : 8|4@1+ (1,0) [0|15] "1" Node,BusSim\n'
            " SG_ PowerEstimate : 16|20@1+ (1e-05,-5)",
            'BO_ 461 Est_77: 8 Node\n SG_ Crc : 0|8@1+ (1,0) [0|255] "1" Node,BusSim\n'
            ' SG_ AliveCounter : 8|4@1+ (1,0) [0|15] "1" Node,BusSim\n'
            " SG_ PowerEstimate : 16|20@1+ (1e-05,-4)",
            "message Est_77: signals differ from those of Est_1",
        ),
    ],
)
def test_dbc_that_does_not_match_the_code(tmp_path, old, new, needle):
    text = dbc_path().read_text()
    assert old in text
    path = tmp_path / "changed.dbc"
    path.write_text(text.replace(old, new))
    with pytest.raises(DbcError) as err:
        Codec(path)
    assert needle in str(err.value)
    assert str(path) in str(err.value)


def test_an_edited_copy_reads_like_the_installed_dbc(tmp_path, codec):
    """Another file (other comments, parsed with cantools) gives the very same layout as the
    installed one (built from dbc/layout.py without parsing), so both paths agree."""
    text = dbc_path().read_text().replace("Node 3: ", "BESS three: ")
    path = tmp_path / "edited.dbc"
    path.write_text(text)
    edited = Codec(path)
    assert edited._db is not None  # parsed with cantools and checked, not taken from the layout
    assert edited.messages == codec.messages
    for kind in KINDS:
        node = None if kind == "Sync" else 3
        signals = _typical(kind)
        assert edited.encode_data(kind, node, signals, 1) == codec.encode_data(
            kind, node, signals, 1
        )


def test_signal_names_are_the_fixed_set(codec):
    for kind in KINDS:
        assert {s.name for s in codec.messages[kind].signals} == set(SIGNALS[kind])
