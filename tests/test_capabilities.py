"""The capability table (bus_sim/runners/capabilities.py): mode x interface x feature.

Every cell of the table is walked through the real command line (``bess-hil run`` in its four
modes, ``bess-hil node``, ``bess-hil sim``), with a scenario or option that asks for the
feature, on an interface of each class: a cell the table refuses must end in exit code 2 and
exactly the table's one line on stderr; a cell it allows must pass every check and reach the
runner (stopped right there: nothing runs). A few cheap allowed cells run for real, shortened.
README.md's table "What runs where" must be the one the code makes.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from scenario_files import shortened

import bus_sim.runners
from bus_sim.cli import main, node_cmd
from bus_sim.runners import capabilities as cap
from dbc.secoc import keys as K
from hil_scenarios.loader import load_scenario

README = Path(__file__).resolve().parents[1] / "README.md"
HOURS = 0.02  # 8 ticks
#: An interface name of each class, and a channel for it.
NAMES = {"simbus": "simbus", "virtual": "virtual", "zmq": "zmq", "remote": "remote",
         "socketcan": "socketcan", "udp_multicast": "udp_multicast", "other": "pcan"}  # fmt: skip
CHANNELS = {"zmq": "ipc:///tmp/bess-hil-capabilities-none", "remote": "ws://127.0.0.1:9/"}
MODE_ARGS = {
    "lockstep": [],
    "realtime": ["--realtime", "--cycle-ms", "10"],
    "processes": ["--processes"],
    "processes_realtime": ["--processes", "--realtime", "--cycle-ms", "10"],
}


class Started(Exception):
    """The runner (or a node's bus) was reached: the table and every check let the run pass."""


def _variant(directory: Path, name: str, stem: str, edit=None) -> Path:
    path = shortened(name, directory, HOURS, stem)
    if edit is not None:
        text = edit(path.read_text(encoding="utf-8"))
        path.write_text(text, encoding="utf-8")
    return path


def _security_off(text: str) -> str:
    new, count = re.subn(r'(?m)^profile = "classic"', 'profile = "off"', text)
    assert count == 1
    return new


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory) -> dict[str | None, Path]:
    """A scenario per feature that asks for it (and for nothing else the table refuses)."""
    d = tmp_path_factory.mktemp("capabilities")
    base = _variant(d, "case1", "base")
    secured = _variant(d, "case1", "secured", lambda t: t + '\n[security]\nprofile = "classic"\n')
    return {
        None: base,
        "no_channel": base,
        "bus_options": base,
        "security": secured,
        "attacks": _variant(d, "case1_attack", "attacks", _security_off),
        "key_file": secured,
        "event": _variant(d, "case1_event", "event"),
        "plant_channel": _variant(
            d,
            "case1",
            "plant",
            lambda t: t.replace("[timing]\n", "[timing]\nplant_channel = true\n", 1),
        ),
        "wire_faults": _variant(
            d,
            "case1",
            "wire",
            lambda t: t + '\n[[faults]]\nkind = "wire_error"\nt_start_h = 0.0\nrate = 0.1\n',
        ),  # fmt: skip
        "wmsr": _variant(d, "case1_wmsr", "wmsr", _security_off),
        # rows at node 3, the DUT of the sim cells (--dut 3), the simulator cannot apply
        "dut_own_faults": _variant(
            d, "case1", "dut_own", lambda t: t + _row("stuck_estimate", DUT_ID)
        ),
        "dut_rx_delay": _variant(
            d, "case1", "dut_delay", lambda t: t + _row("delay", 2) + "ticks = 2\n"
        ),
    }


#: The DUT of the sim cells of the features that name one.
DUT_ID = 3
DUT_FEATURES = ("dut_own_faults", "dut_rx_delay")


def _row(kind: str, node: int) -> str:
    return f'\n[[faults]]\nkind = "{kind}"\nnode = {node}\nt_start_h = 0.0\n'


@pytest.fixture
def stopped_runners(monkeypatch):
    """Every runner, the sim's run and a node's bus opening raise :class:`Started`."""

    def started(*_a, **_k):
        raise Started

    for name in ("run_simbus", "run_simbus_realtime", "run_simbus_processes", "run_inprocess",
                 "run_processes", "run_external"):  # fmt: skip
        monkeypatch.setattr(bus_sim.runners, name, started)
    # an in-process zmq run without -c would start a proxy of its own first
    monkeypatch.setattr(bus_sim.runners, "zmq_broker", lambda channel, *_: (channel, False))
    monkeypatch.setattr(node_cmd, "open_bus_from_args", started)


def _argv(mode: str, cls: str, feature: str | None, scenario: Path, tmp: Path) -> list[str]:
    name = NAMES[cls]
    bus = ["-i", name]
    if feature != "no_channel":
        bus += ["-c", CHANNELS.get(cls, "vcan0")]
    if feature == "bus_options":
        bus += ["-b", "500000"]
    if feature == "key_file":
        bus += ["--key-file", str(tmp / "keys.txt")]
    if mode == "node":
        return ["node", "--node-id", "1", str(scenario), *bus]
    if mode in ("sim", "sim_realtime"):
        rt = ["--realtime", "--cycle-ms", "10"] if mode == "sim_realtime" else []
        if feature in DUT_FEATURES:
            rt += ["--dut", str(DUT_ID)]
        return ["sim", str(scenario), "-o", str(tmp / "s.mcap"), "-q", *bus, *rt]
    return ["run", str(scenario), "-q", "-o", str(tmp / "r.mcap"), *bus, *MODE_ARGS[mode]]


def _cli(argv, capsys) -> tuple[object, list[str]]:
    try:
        rc = main(argv)
    except Started:
        rc = "started"
    except SystemExit as exc:  # argparse
        rc = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, [line for line in err.splitlines() if line.strip() and "warning:" not in line]


@pytest.mark.parametrize("feature", list(cap.FEATURES), ids=lambda f: f or "base")
def test_every_cell_of_the_table_through_the_command_line(
    feature, scenarios, stopped_runners, tmp_path, capsys
):
    path = scenarios[feature]
    scenario = load_scenario(path)
    if feature == "key_file":  # a real one: a node reads its share before its bus opens
        K.write_key_file(tmp_path / "keys.txt", K.all_keys(scenario.node_ids))
    walked = {"refused": 0, "allowed": 0}
    for mode in cap.MODES:
        for cls in cap.INTERFACES:
            name = NAMES[cls]
            table = cap.refusal(mode, name, [feature] if feature else [])
            rc, err = _cli(_argv(mode, cls, feature, path, tmp_path), capsys)
            cell = f"{mode} x {cls} x {feature}: {rc} {err}"
            asked = cap.features(
                scenario,
                key_file=str(tmp_path / "keys.txt") if feature == "key_file" else None,
                bus_options=["bitrate"] if feature == "bus_options" else (),
                channel=None if feature == "no_channel" else "given",
                duts=[DUT_ID] if feature in DUT_FEATURES and mode.startswith("sim") else (),
            )
            expected = cap.refusal(mode, name, asked, scenario)
            assert (expected is None) == (table is None), cell  # the scenario asks for the cell
            if table is None:
                assert rc == "started", cell
                walked["allowed"] += 1
            else:
                assert rc == 2 and err == [f"bess-hil: error: {expected}"], cell
                walked["refused"] += 1
    assert sum(walked.values()) == len(cap.MODES) * len(cap.INTERFACES)


def test_each_refusal_names_its_feature_and_a_reason():
    """One line each, naming the feature (or the interface); W-MSR, SecOC, attacks and key
    files run wherever the nodes run (no row of their own), every other feature is refused
    somewhere for a reason, and everything but python-can's bus options runs on the simulated
    bus in lockstep."""
    names = {
        None: "-i", "no_channel": "-c", "bus_options": "bus options", "security": "[security]",
        "attacks": "attack faults", "key_file": "--key-file", "event": "est = 'event'",
        "plant_channel": "plant_channel", "wire_faults": "wire_error", "wmsr": "",
        "dut_own_faults": "own behaviour", "dut_rx_delay": "neighbours' Est",
    }  # fmt: skip
    for feature in cap.FEATURES:
        lines = {  # the feature's own refusals (not those of the interface in the mode)
            cap.refusal(mode, NAMES[cls], [feature] if feature else [])
            for mode in cap.MODES
            for cls in cap.INTERFACES
            if feature is None or cap.refusal(mode, NAMES[cls]) is None
        } - {None}
        if feature in ("wmsr", "security", "attacks", "key_file"):
            assert not lines, (feature, lines)  # they run wherever the nodes run
            continue
        assert lines, feature
        own = [line for line in lines if names[feature] in line]
        assert own, (feature, lines)
        for line in lines:
            assert "\n" not in line and len(line) < 300, line
    for feature in set(cap.FEATURES) - {"bus_options"}:  # all of it on the simulated bus
        assert cap.refusal("lockstep", "simbus", [feature] if feature else []) is None


def test_unknown_mode_is_a_programming_error():
    with pytest.raises(ValueError, match="unknown mode"):
        cap.refusal("threads", "virtual")


def test_interface_classes():
    assert cap.interface_class("simbus") == "simbus"
    assert cap.interface_class("udp_multicast") == "udp_multicast"
    assert cap.interface_class("kvaser") == cap.interface_class(None) == "other"
    assert cap.run_mode(False, False) == "lockstep"
    assert cap.run_mode(True, True) == "processes_realtime"


@pytest.mark.parametrize(
    ("feature", "extra"),
    [
        ("plant_channel", []),
        ("wire_faults", []),
        ("attacks", []),
        ("wmsr", ["-i", "virtual"]),
        ("bus_options", ["-i", "virtual", "-b", "500000"]),
    ],
)
def test_cheap_allowed_cells_run(feature, extra, scenarios, tmp_path, capsys):
    """Allowed cells, run for real (8 ticks): the default simulated bus in lockstep, or
    python-can's virtual bus in lockstep."""
    out = tmp_path / "r.mcap"
    code = main(["run", str(scenarios[feature]), "-q", "-o", str(out), *extra])
    assert code == 0, capsys.readouterr().err
    assert out.exists()


def readme_table() -> str:
    text = README.read_text(encoding="utf-8")
    start = text.index("<!-- capabilities table")
    start = text.index("\n", start) + 1
    end = text.index("<!-- end of the capabilities table -->", start)
    return text[start:end].strip()


def test_readme_table_is_the_code_table():
    assert readme_table() == cap.markdown_table(), (
        "README.md's table 'What runs where' differs from the code's; paste:\n"
        + cap.markdown_table()
    )


@pytest.mark.parametrize("mode", cap.RUN_MODES + ("node", "sim"))
def test_wire_error_on_socketcan_is_refused_for_its_own_wire(mode):
    """A real interface has its own wire: wire_error faults there are refused with that reason
    in every mode, not with the general 'needs the simulated bus' line."""
    line = cap.refusal(mode, "socketcan", ["wire_faults"])
    assert line is not None and "a real interface has its own wire" in line, line
    assert "CAN errors on the wire need the simulated bus" not in line, line
