"""What runs where: one table of mode x interface x feature, read by every refusal.

A run is composed of a *mode* (:data:`MODES`: the nodes in this process in lockstep or real
time, ``bess-hil node`` processes in lockstep or real time, one ``bess-hil node``, the
simulator of ``bess-hil sim`` against nodes started elsewhere), a python-can *interface*
(:data:`INTERFACES`, classes of interface names: :func:`interface_class`) and the *features*
the scenario and the options ask for (:data:`FEATURES`, found by :func:`features`).

:data:`RULES` is the table: each row refuses one feature (``None``: the interface itself) in
some cells (mode, interface class) with one line naming the feature and the physical reason.
A cell no row refuses is allowed. :func:`refusal` reads the table (the first row that refuses,
or None); :func:`check` raises it as the error of its row (exit code 2), before any bus is
opened. ``bess-hil run`` (:func:`bus_sim.runners.run`), ``bess-hil sim``
(:func:`bus_sim.runners.run_sim`), ``bess-hil node`` (bus_sim/cli/node_cmd.py), the process
runner (:func:`bus_sim.runners.processes.run_processes`) and the echoing-interface check
(:func:`bus_sim.runners.echoing.refuse_echoing`) all ask it; the ``wire_error`` row's line is
:func:`bus_sim.runners.wire_faults.refuse`'s, which names the fault row. README.md's table
"What runs where" is :func:`markdown_table` (tests/test_capabilities.py holds them equal).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from bus_sim.runners import wire_faults
from dbc.errors import BessHilError, BusError

#: Modes: key -> the name a refusal and README.md's table give it.
MODES: dict[str, str] = {
    "lockstep": "in-process lockstep",
    "realtime": "in-process real time",
    "processes": "node processes, lockstep",
    "processes_realtime": "node processes, real time",
    "node": "bess-hil node",
    "sim": "bess-hil sim",
    "sim_realtime": "bess-hil sim --realtime",
}
#: How a refusal names the mode after "in" / "with".
_WHERE: dict[str, str] = {
    "lockstep": "bess-hil run",
    "realtime": "bess-hil run --realtime",
    "processes": "--processes",
    "processes_realtime": "--processes --realtime",
    "node": "a node process (bess-hil node)",
    "sim": "the simulator against node processes (bess-hil sim)",
    "sim_realtime": "the simulator in real time against node processes (bess-hil sim --realtime)",
}
RUN_MODES = ("lockstep", "realtime", "processes", "processes_realtime")
PROCESS_MODES = ("processes", "processes_realtime")

#: python-can interfaces whose buses receive their own frames (a multicast socket receives its
#: own datagrams): the class ``udp_multicast`` of :data:`INTERFACES`.
ECHOING_INTERFACES = frozenset({"udp_multicast"})
#: Interface classes: the named interfaces, the echoing ones, and any other python-can one.
INTERFACES = ("simbus", "virtual", "zmq", "remote", "socketcan", "udp_multicast", "other")
_NAMED = frozenset(INTERFACES) - {"udp_multicast", "other"}

#: Features: key -> what README.md's table calls it.
FEATURES: dict[str | None, str] = {
    None: "the run itself (periodic Est, none of the below)",
    "no_channel": "no `-c`: the run makes its channel",
    "bus_options": "python-can bus options (`-b`, `--fd`, `--timing`, `--bus-kwargs`, ...)",
    "security": "`[security]` profile (SecOC)",
    "attacks": "attack faults (`forge`, `replay`, `compromised`)",
    "key_file": "`--key-file`",
    "event": 'event-triggered Est (`[communication] est = "event"`)',
    "plant_channel": "`[timing] plant_channel = true`",
    "wire_faults": "`wire_error` faults",
    "wmsr": "W-MSR (`[security] resilient_f`)",  # node-side: no row refuses it
    "dut_own_faults": "`--dut N` with a row of the node's own behaviour at N (`node_loss`, "
    "`stuck_estimate`, `frozen_counter`, `compromised`)",
    "dut_rx_delay": "`--dut N` with a `delay` of a neighbour's Est at N",
}
#: The modes that judge devices under test (``bess-hil sim --dut N``).
_DUT_MODES = ("sim", "sim_realtime")

_SIMBUS_LOCKSTEP = (("lockstep", "simbus"),)
#: The simulated bus's cells: in-process lockstep and in-process real time (the wall clock),
#: and the medium hosted by the simulator, in lockstep or on the host's wall clock (node
#: processes, bess-hil sim, and a node process on it: bus_sim/simnet/).
_SIMBUS_WIRE = (
    ("lockstep", "simbus"), ("realtime", "simbus"), ("processes", "simbus"),
    ("processes_realtime", "simbus"), ("sim", "simbus"), ("sim_realtime", "simbus"),
    ("node", "simbus"),
)  # fmt: skip
#: Modes whose simulator waits for every node's answer to a Sync before the next one.
_LOCKSTEP_SIMULATORS = ("lockstep", "processes", "sim")

_EVENT_ORDER = (
    "est = 'event' in lockstep on {interface}: it hands a frame to its receivers one by one "
    "(python-can's virtual bus, also behind python-can-remote), so an Est may overtake the "
    "Sync it answers, and an event Est carries no tick; use -i simbus, zmq, socketcan or "
    "--realtime"
)


@dataclass(frozen=True)
class Rule:
    """One row of the table: ``feature`` (None: the interface itself) is refused in every
    cell of ``modes`` x ``interfaces`` (None: all) but those of ``unless``, in the one line
    ``line`` (``{where}``, ``{mode}``, ``{interface}``, ``{detail}`` filled in), raised as
    ``error``; ``scenario_line(scenario, mode)``, given the scenario, raises the line instead
    (a fault helper that names the fault row)."""

    feature: str | None
    modes: tuple[str, ...] | None
    interfaces: tuple[str, ...] | None
    line: str
    error: type[BessHilError] = BessHilError
    unless: tuple[tuple[str, str], ...] = ()
    scenario_line: Callable[[object, str], None] | None = None

    def refuses(self, mode: str, cls: str) -> bool:
        return (
            (self.modes is None or mode in self.modes)
            and (self.interfaces is None or cls in self.interfaces)
            and (mode, cls) not in self.unless
        )


#: The table, in the order a run is checked: the first row that refuses a cell gives its line.
RULES: tuple[Rule, ...] = (
    Rule(None, (*RUN_MODES, "sim", "sim_realtime"), ("udp_multicast",),
         "-i {interface} with {where}: that interface hands a bus its own frames back, so every "
         "Meas and Sync would be logged twice; use -i remote (one host), socketcan or another "
         "interface", BusError),
    Rule(None, PROCESS_MODES, ("virtual",),
         "--processes: the virtual interface does not cross processes; use -i remote "
         "(python-can-remote on 127.0.0.1), socketcan or another interface", BusError),
    Rule("no_channel", PROCESS_MODES, ("socketcan", "other"),
         "--processes with interface {interface}: give the channel with -c (a run starts a bus "
         "of its own on zmq and remote only)", BusError),
    Rule("bus_options", ("lockstep", "realtime", "processes", "processes_realtime"), ("simbus",),
         "-i simbus: python-can bus options ({detail}) are for other interfaces; the simulated "
         "bus takes [timing] bitrate from the scenario"),
    Rule("event", _LOCKSTEP_SIMULATORS, ("virtual", "remote"), _EVENT_ORDER),
    Rule("plant_channel", None, None,
         "[timing] plant_channel = true puts Meas and Cmd on a second wire (bess1), which only "
         "the simulated bus in lockstep has (-i simbus, the default of bess-hil run); not in "
         "{where} on {interface} (one channel)", unless=_SIMBUS_LOCKSTEP),
    Rule("wire_faults", None, ("socketcan",),
         "wire_error faults: a real interface has its own wire, whose errors its controllers "
         "make and count; the simulated bus (-i simbus) makes them; not "
         "in {mode} on {interface}"),
    Rule("wire_faults", None, None,
         "wire_error faults: CAN errors on the wire need the simulated bus (-i simbus: "
         "in-process or hosted for node processes, lockstep or real time), whose frames are bits "
         "on a wire; {interface} hands frames over whole; not available in {mode} on {interface}",
         unless=_SIMBUS_WIRE, scenario_line=wire_faults.refuse),
    Rule("dut_own_faults", _DUT_MODES, None,
         "--dut with {detail}: a fault of the node's own behaviour (its power supply, its "
         "firmware), which a device under test brings along; the simulator can only lose, damage "
         "or reset through NMT what it exchanges with the DUT; judge the DUT without that row"),
    Rule("dut_rx_delay", _DUT_MODES, None,
         "--dut with {detail}: a device under test takes its neighbours' Est straight from the "
         "bus (the ZeroMQ broker forwards every frame to every subscriber, a CAN bus is one "
         "wire), so no frame can be held for it alone; judge the DUT without that row"),
)  # fmt: skip


def interface_class(interface: str | None) -> str:
    """The class of :data:`INTERFACES` a python-can interface name belongs to."""
    if interface in _NAMED:
        return str(interface)
    if interface in ECHOING_INTERFACES:
        return "udp_multicast"
    return "other"


def run_mode(processes: bool, realtime: bool) -> str:
    """The mode of ``bess-hil run`` with or without ``--processes`` and ``--realtime``."""
    if processes:
        return "processes_realtime" if realtime else "processes"
    return "realtime" if realtime else "lockstep"


def _rule(mode: str, interface: str | None, features: Iterable[str]) -> Rule | None:
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r} (one of {', '.join(MODES)})")
    cls = interface_class(interface)
    asked = set(features)
    for rule in RULES:
        if (rule.feature is None or rule.feature in asked) and rule.refuses(mode, cls):
            return rule
    return None


def _shown(interface: str | None) -> str:
    return interface if interface else "python-can's configured interface"


def _fill(rule: Rule, mode: str, interface: str | None, detail: str) -> str:
    return rule.line.format(
        where=_WHERE[mode], mode=MODES[mode], interface=_shown(interface), detail=detail
    )


def refusal(
    mode: str,
    interface: str | None,
    features: Iterable[str] | Mapping[str, str] = (),
    scenario=None,
) -> str | None:
    """The one line refusing ``features`` (names of :data:`FEATURES`, or a mapping name ->
    what names it, e.g. the bus options given) on ``interface`` in ``mode``; None when the
    table allows every one. With ``scenario``, a row with its own fault helper gives that
    helper's line (it names the fault row)."""
    rule = _rule(mode, interface, features)
    if rule is None:
        return None
    if rule.scenario_line is not None and scenario is not None:
        try:
            rule.scenario_line(scenario, f"{MODES[mode]} on {_shown(interface)}")
        except BessHilError as exc:
            return str(exc)
    detail = ""
    if isinstance(features, Mapping) and rule.feature is not None:  # None: the interface
        detail = features.get(rule.feature, "")
    return _fill(rule, mode, interface, str(detail))


def features(
    scenario=None,
    *,
    key_file: str | None = None,
    bus_options: Iterable[str] = (),
    channel: str | None = "",
    duts: Iterable[int] = (),
) -> dict[str, str]:
    """The features of :data:`FEATURES` a run asks for, each with what names it: the
    scenario's (event-triggered Est, a ``[security]`` profile, attack faults, W-MSR, the
    plant channel, ``wire_error`` faults, the rows at a device under test of ``duts`` the
    simulator cannot apply: :mod:`bus_sim.runners.dut_faults`), a key file, python-can bus
    options, no channel (``channel`` None)."""
    out: dict[str, str] = {}
    if channel is None:
        out["no_channel"] = ""
    options = sorted(bus_options)
    if options:
        out["bus_options"] = ", ".join(options)
    if key_file is not None:
        out["key_file"] = str(key_file)
    if scenario is None:
        return out
    security = getattr(scenario, "security", None)
    if security is not None and security.on:
        out["security"] = f"profile {security.profile!r}"
    from bus_sim.faults.attacks import attack_specs

    attacks = attack_specs(scenario)
    if attacks:
        out["attacks"] = ", ".join(f"faults[{s.index}] {s.kind}" for s in attacks)
    communication = getattr(scenario, "communication", None)
    if communication is not None and communication.event:
        out["event"] = "est = 'event'"
    if getattr(scenario.timing, "plant_channel", False):
        out["plant_channel"] = "plant_channel = true"
    try:  # the fault helper names the first wire_error row when there is one
        wire_faults.refuse(scenario, "")
    except BessHilError as exc:
        out["wire_faults"] = str(exc).partition(":")[0]
    if security is not None and security.resilient_f:
        out["wmsr"] = f"resilient_f = {security.resilient_f}"
    duts = list(duts)
    if duts:
        from bus_sim.runners.dut_faults import dut_features

        out.update(dut_features(scenario, duts))
    return out


def check(
    mode: str,
    interface: str | None,
    scenario=None,
    *,
    key_file: str | None = None,
    bus_options: Iterable[str] = (),
    channel: str | None = "",
    duts: Iterable[int] = (),
) -> None:
    """Raise the table's refusal of this run (one line, exit code 2), or return: see
    :func:`features` for the arguments."""
    asked = features(
        scenario, key_file=key_file, bus_options=bus_options, channel=channel, duts=duts
    )
    rule = _rule(mode, interface, asked)
    if rule is None:
        return
    if rule.scenario_line is not None and scenario is not None:
        rule.scenario_line(scenario, f"{MODES[mode]} on {_shown(interface)}")  # raises its line
    raise rule.error(_fill(rule, mode, interface, asked.get(rule.feature or "", "")))


def allowed_interfaces(mode: str, feature: str | None) -> tuple[str, ...]:
    """The interface classes ``feature`` (None: the run itself) runs on in ``mode``."""
    rep = {cls: (cls if cls != "other" else "pcan") for cls in INTERFACES}
    feats = () if feature is None else (feature,)
    return tuple(cls for cls in INTERFACES if _rule(mode, rep[cls], feats) is None)


def _cell(allowed: tuple[str, ...]) -> str:
    if len(allowed) == len(INTERFACES):
        return "all"
    if not allowed:
        return "no"
    refused = [cls for cls in INTERFACES if cls not in allowed]
    if len(allowed) <= len(refused):
        return ", ".join(f"`{c}`" if c != "other" else "other" for c in allowed)
    return "all but " + ", ".join(f"`{c}`" for c in refused)


def markdown_table() -> str:
    """README.md's table "What runs where": per feature and mode, the interfaces it runs on."""
    head = ["feature", *MODES.values()]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for feature, label in FEATURES.items():
        cells = [_cell(allowed_interfaces(mode, feature)) for mode in MODES]
        lines.append("| " + " | ".join([label, *cells]) + " |")
    return "\n".join(lines)
