"""The signal layout of every bess-hil message: the one source of ``dbc/bess_hil.dbc``.

Identifiers follow CANopen: COB-ID = function code + node-ID, node-ID 1..127. ``Sync`` has
the fixed id 0x080 (function code 0x080, no node-ID). Every other message exists once per
node: the DBC defines it for each node-ID as a message of its own, named ``<kind>_<n>``
(``Est_3`` is node 3's Est at 0x183), with the message attributes ``NodeId`` (n) and
``FunctionCode`` (the kind's code), so frame id = FunctionCode + NodeId for every message.

The NMT command frame of CiA 301 (:data:`NMT`, id 0x000, DLC 2: command specifier, node-ID)
and the simulator's end of run (:data:`RUN_END`, id 0x6A0) are in the DBC too, so DBC tools
decode them; they are not codec kinds (:data:`MESSAGES`, :data:`KINDS`): a node handles them
before its E2E checker (:mod:`dbc.nmt`, :mod:`bms_node.node`), and the codec drops their ids
as ``unknown_id``.

``python -m dbc.generate`` (or ``bess-hil dbc --write PATH``) writes the DBC from
:data:`DBC_MESSAGES`; ``tests/test_dbc_file.py`` checks that the shipped file is that text.
Byte order Intel (little-endian), unsigned raw values, classic CAN; unused bits are 0. The
node's whole contract (bytes, timing, information pattern): ``docs/PROTOCOL.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

NODE_ID_MIN = 1
NODE_ID_MAX = 127
SYNC_ID = 0x080
#: CANopen NMT command frame id (CiA 301): the NMT master's commands, node-ID in the data.
NMT_ID = 0x000
#: The simulator's end-of-run frame (:data:`RUN_END`): no node-ID, outside every per-node
#: range of the layout and outside the ids CiA 301 restricts or predefines (0x680..0x6DF is
#: free in its predefined connection set).
RUN_END_ID = 0x6A0
#: Bitrate the DBC declares (``Baudrate`` attribute), bit/s.
BAUDRATE = 500_000

#: Value table of ``Cmd.Mode``.
MODES: dict[int, str] = {0: "Idle", 1: "Discharge", 2: "Charge", 3: "Fault"}
#: Value table of ``Heartbeat.NodeState``: the CANopen NMT states (CiA 301).
NMT_STATES: dict[int, str] = {0: "BootUp", 4: "Stopped", 5: "Operational", 127: "PreOperational"}
#: Value table of ``Nmt.Command``: the CiA 301 NMT command specifiers (:class:`dbc.nmt.NmtCommand`).
NMT_COMMANDS: dict[int, str] = {
    0x01: "Start",
    0x02: "Stop",
    0x80: "EnterPreOperational",
    0x81: "ResetNode",
    0x82: "ResetCommunication",
}
#: Value table of ``RunEnd.Reason``: why the simulator ended the run.
RUN_END_REASONS: dict[int, str] = {0: "Completed", 1: "Interrupted", 2: "Error", 3: "NotStarted"}


@dataclass(frozen=True)
class Signal:
    """One signal: Intel start bit (LSB) and length, ``physical = raw * scale + offset``."""

    name: str
    start: int
    length: int
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    comment: str
    choices: dict[int, str] | None = None  # value table (without SNA)
    sna: bool = False  # all-ones raw value means "signal not available"


@dataclass(frozen=True)
class Message:
    """One message kind; ``per_node``: it exists for every node-ID at function code + n."""

    kind: str
    function_code: int
    length: int  # data bytes (DLC)
    cycle_ms: int
    sender: str
    receivers: tuple[str, ...]
    per_node: bool
    e2e: bool  # Crc in byte 0, AliveCounter in the low nibble of byte 1
    comment: str
    signals: tuple[Signal, ...]  # payload signals (E2E fields not included), in API order

    def frame_id(self, node_id: int | None = None) -> int:
        if not self.per_node:
            return self.function_code
        assert node_id is not None, f"{self.kind} exists once per node: it needs a node-ID"
        return self.function_code + node_id

    def name(self, node_id: int | None = None) -> str:
        """DBC message name: ``Sync``, or ``<kind>_<n>`` for a per-node message."""
        return f"{self.kind}_{node_id}" if self.per_node else self.kind


E2E_COMMENTS = {
    "Crc": "CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF, not "
    "reflected) over the data ID (frame id, 2 bytes little-endian) followed by payload bytes "
    "1..7.",
    "AliveCounter": "Alive counter mod 16, the sender's slot number: the tick (Meas, Cmd, "
    "periodic Est), tick // heartbeat_ticks (Diag), Est frames sent before it "
    "(event-triggered Est). Receivers drop a repeated counter and a step above 3 "
    "(resynchronising on it).",
}
E2E_SIGNALS: tuple[Signal, ...] = (
    Signal("Crc", 0, 8, 1, 0, 0, 255, "1", E2E_COMMENTS["Crc"]),
    Signal("AliveCounter", 8, 4, 1, 0, 0, 15, "1", E2E_COMMENTS["AliveCounter"]),
)


def _power(name: str, start: int, comment: str, unit: str = "1/h") -> Signal:
    """A proportional power or estimate: 20 bits, 1e-5 resolution, -5 .. 5.48574, SNA;
    ``unit`` 1/h (a power), "1" for the SoC estimate (a fraction coded the same way)."""
    return Signal(name, start, 20, 1e-05, -5, -5, 5.48574, unit, comment, sna=True)


def _max_xi(name: str, start: int, channel: str) -> Signal:
    return Signal(
        name,
        start,
        12,
        0.001,
        0,
        0,
        4.094,
        "1",
        f"Largest |xi_ij| of the {channel} channel since the last Diag (funnel margin: the "
        "funnel holds while it is below 1), over the node's edges and sub-steps. The sender "
        "saturates it at 4.094; SNA = not available.",
        sna=True,
    )


MESSAGES: tuple[Message, ...] = (
    Message(
        "Sync",
        SYNC_ID,
        8,
        100,
        "BusSim",
        ("Node",),
        per_node=False,
        e2e=False,
        comment="SYNC from the bus master: starts communication tick Tick. No node-ID and no "
        "E2E protection.",
        signals=(
            Signal(
                "Tick",
                0,
                32,
                1,
                0,
                0,
                4294967295,
                "tick",
                "Tick number, counted from 0 at the start of the run; wraps at 2^32.",
            ),
            Signal(
                "PeriodMs",
                32,
                16,
                1,
                0,
                0,
                65535,
                "ms",
                "Simulated communication period (one tick) in milliseconds of simulated time.",
            ),
        ),
    ),
    Message(
        "Est",
        0x180,
        8,
        100,
        "Node",
        ("Node", "BusSim"),
        per_node=True,
        e2e=True,
        comment="Node estimates (function code 0x180 + node-ID, CANopen TPDO1): the node's "
        "dynamic-average estimates of the mean proportional load and the mean SoC.",
        signals=(
            _power(
                "PowerEstimate",
                16,
                "Phat: estimate of the mean proportional load P_a, positive = discharge.",
            ),
            _power(
                "SocEstimate",
                36,
                "Ehat: estimate of the mean SoC E_a, a fraction of capacity (coded like the "
                "power signals to allow estimator overshoot).",
                unit="1",
            ),
        ),
    ),
    Message(
        "Meas",
        0x200,
        8,
        100,
        "BusSim",
        ("Node",),
        per_node=True,
        e2e=True,
        comment="Measurements from the plant to node n (function code 0x200 + node-ID, "
        "CANopen RPDO1).",
        signals=(
            Signal(
                "SoC",
                16,
                17,
                1e-05,
                0,
                0,
                1.3107,
                "1",
                "State of charge E_i as a fraction of capacity.",
                sna=True,
            ),
            _power("Load", 33, "Local proportional load D_i = K_i^E * D~_i, positive = discharge."),
        ),
    ),
    Message(
        "Cmd",
        0x280,
        8,
        100,
        "Node",
        ("BusSim",),
        per_node=True,
        e2e=True,
        comment="Command from node n to its battery (function code 0x280 + node-ID, CANopen "
        "TPDO2).",
        signals=(
            _power("PowerSetpoint", 16, "Proportional power set-point P_i, positive = discharge."),
            Signal("Mode", 12, 2, 1, 0, 0, 3, "", "Operating mode of the battery.", MODES),
        ),
    ),
    Message(
        "Sense",
        0x300,
        8,
        100,
        "BusSim",
        ("Node",),
        per_node=True,
        e2e=True,
        comment="What node n's BMS measures of its pack (function code 0x300 + node-ID, "
        "CANopen RPDO2): pack terminal voltage and current, with the sensors' noise, offset "
        "and this quantisation. Sent only with a physical plant and [sensors] on, after Meas; "
        "Meas then carries the local load and SoC = SNA (the node estimates its SoC itself).",
        signals=(
            Signal(
                "PackVoltage",
                16,
                18,
                0.001,
                0,
                0,
                262.142,
                "V",
                "Measured pack terminal voltage.",
                sna=True,
            ),
            Signal(
                "PackCurrent",
                34,
                20,
                0.001,
                -524.288,
                -524.288,
                524.286,
                "A",
                "Measured pack current, positive = discharge.",
                sna=True,
            ),
        ),
    ),
    Message(
        "Diag",
        0x380,
        8,
        1000,
        "Node",
        ("BusSim",),
        per_node=True,
        e2e=True,
        comment="Diagnostics of node n (function code 0x380 + node-ID, CANopen TPDO3), sent "
        "with every heartbeat: funnel margin per estimator channel, funnel escapes, dropped "
        "frames, live neighbours.",
        signals=(
            _max_xi("MaxXiPower", 16, "power"),
            _max_xi("MaxXiSoc", 28, "SoC"),
            Signal(
                "FunnelViolations",
                40,
                8,
                1,
                0,
                0,
                255,
                "events",
                "Funnel escapes (|xi_ij| >= 1, both channels) since the node's last reset; "
                "the sender saturates the count at 255.",
            ),
            Signal(
                "DroppedFrames",
                48,
                16,
                1,
                0,
                0,
                65535,
                "frames",
                "Received frames the node dropped (E2E check, Sync rule, SNA) since it "
                "started (a reset does not clear the count); the sender saturates it at 65535.",
            ),
            Signal(
                "Neighbours",
                12,
                4,
                1,
                0,
                0,
                15,
                "nodes",
                "Number of live neighbours in the node's neighbour set; the sender saturates "
                "it at 15.",
            ),
        ),
    ),
    Message(
        "Soc",
        0x480,
        8,
        100,
        "Node",
        ("BusSim",),
        per_node=True,
        e2e=True,
        comment="Node n's own SoC estimate (function code 0x480 + node-ID, CANopen TPDO4): "
        "Coulomb counting of its measured current with OCV correction at rest, the SoC its "
        "estimators and allocation use. Sent every tick after Cmd, only with [sensors] on.",
        signals=(
            Signal(
                "SocMeasured",
                16,
                17,
                1e-05,
                0,
                0,
                1.3107,
                "1",
                "The node's SoC estimate E^_i as a fraction of capacity.",
                sna=True,
            ),
            Signal(
                "Rest",
                33,
                1,
                1,
                0,
                0,
                1,
                "",
                "1: the estimate was set from the OCV at rest this tick.",
                {0: "Counting", 1: "OcvAtRest"},
            ),
        ),
    ),
    Message(
        "Heartbeat",
        0x700,
        1,
        1000,
        "Node",
        ("BusSim",),
        per_node=True,
        e2e=False,
        comment="CANopen heartbeat of node n (CiA 301 NMT error control, function code 0x700 "
        "+ node-ID): one byte, the NMT state; the boot-up message is state 0.",
        signals=(
            Signal(
                "NodeState", 0, 8, 1, 0, 0, 127, "", "CANopen NMT state of the node.", NMT_STATES
            ),
        ),
    ),
)

#: The CiA 301 NMT command (id 0x000), the NMT master's (the bus simulator's): the plain
#: two-byte form. The SecOC profiles secure it in a longer frame (:mod:`dbc.secoc_layout`).
NMT_BASE = Message(
    "Nmt",
    NMT_ID,
    2,
    0,
    "BusSim",
    ("Node",),
    per_node=False,
    e2e=False,
    comment="CANopen NMT command (CiA 301) of the NMT master (the bus simulator): the command "
    "specifier and the addressed node-ID (0 = every node).",
    signals=(
        Signal(
            "Command",
            0,
            8,
            1,
            0,
            0,
            255,
            "",
            "NMT command specifier (0x01 start, 0x02 stop, 0x80 enter pre-operational, 0x81 "
            "reset node, 0x82 reset communication); a node ignores any other value.",
            NMT_COMMANDS,
        ),
        Signal(
            "NodeId",
            8,
            8,
            1,
            0,
            0,
            127,
            "",
            "Addressed node-ID; 0 = every node.",
            {0: "AllNodes"},
        ),
    ),
)
#: The plain NMT message as ``dbc/bess_hil.dbc`` carries it.
NMT = replace(
    NMT_BASE,
    comment=NMT_BASE.comment + " DLC 2, no E2E fields and no authentication: any sender on "
    "the bus can send one; a frame of another length is ignored.",
)

#: The end of a run (id :data:`RUN_END_ID`), sent by the simulator once after its last tick,
#: also when the run was interrupted or failed, and when its boot-up wait failed: node
#: processes exit on it (``bess-hil node --stay`` waits for the next run). Like NMT it is not one
#: of the codec's kinds: the node reads it before its E2E checker (:mod:`bms_node.node`), and the
#: run log does not hold it (it goes out after the last tick's frames were logged).
RUN_END = Message(
    "RunEnd",
    RUN_END_ID,
    8,
    0,
    "BusSim",
    ("Node",),
    per_node=False,
    e2e=False,
    comment="End of the run, from the bus simulator, once after its last tick (also when it "
    "was interrupted or failed, and when the start-up failed): a node process exits, or "
    "waits for the next run (reset, boot-up, pre-operational). Not an NMT command; no E2E "
    "fields (plain: any sender can send one).",
    signals=(
        Signal(
            "Tick",
            0,
            32,
            1,
            0,
            0,
            4294967295,
            "tick",
            "The last tick the simulator started (0 when the run did not start).",
        ),
        Signal(
            "Reason",
            32,
            8,
            1,
            0,
            0,
            255,
            "",
            "Why the run ended; a node ends (or waits) whatever the value.",
            RUN_END_REASONS,
        ),
    ),
)

#: The codec's messages by kind, in the order of their identifiers (NMT is not one of them).
BY_KIND: dict[str, Message] = {m.kind: m for m in MESSAGES}
KINDS: tuple[str, ...] = tuple(BY_KIND)
#: Every message of ``dbc/bess_hil.dbc``, in the order of their identifiers: NMT,
#: :data:`MESSAGES` and :data:`RUN_END`.
DBC_MESSAGES: tuple[Message, ...] = tuple(
    sorted((NMT, *MESSAGES, RUN_END), key=lambda m: m.function_code)
)
#: Kinds a node sends once per heartbeat period (their own cycle time, not the tick's).
HEARTBEAT_KINDS: tuple[str, ...] = ("Diag", "Heartbeat")
#: Kinds only a run with sensors sends (a physical plant with ``[sensors]`` on): a DBC without
#: them still loads, and a run log's DBC lists them only when the run uses them.
SENSOR_KINDS: tuple[str, ...] = ("Sense", "Soc")


def check_layout() -> None:
    """Every message fits its DLC, signals do not overlap, ids are unique (raises ValueError)."""
    ids: dict[int, str] = {}
    for m in DBC_MESSAGES:
        used = 0
        sigs = (*E2E_SIGNALS, *m.signals) if m.e2e else m.signals
        for s in sigs:
            bits = ((1 << s.length) - 1) << s.start
            if s.start + s.length > 8 * m.length:
                raise ValueError(f"{m.kind}.{s.name} ends past {m.length} bytes")
            if used & bits:
                raise ValueError(f"{m.kind}.{s.name} overlaps another signal")
            used |= bits
        nodes = range(NODE_ID_MIN, NODE_ID_MAX + 1) if m.per_node else (None,)
        for n in nodes:
            fid = m.frame_id(n)
            if fid in ids:
                raise ValueError(f"frame id 0x{fid:03X} of {m.name(n)} is also {ids[fid]}")
            ids[fid] = m.name(n)
