"""The scenario owns its fault schema: every ``[[faults]]`` row (attacks included) is parsed once,
when the scenario is loaded, into a typed :class:`hil_scenarios.model.FaultSpec` on
``scenario.fault_specs``; one table (hil_scenarios/faults.py, ``KINDS``) holds the kinds and
their parameters; the windows in ticks come from one ``Timing.tick_at``; and no consumer parses
a row again.

Before (commit 70dabeb), a run parsed the fault table 2n + 6 times (n nodes: the loader twice,
each node's fault layer and receive loss, the Meas loss, the simulator's faults, the wire
faults, the security context), and attack parameters were checked only when a run started.
"""

from __future__ import annotations

import math
import pickle
import re
import subprocess
import sys
from collections import Counter

import pytest

import hil_scenarios.faults as fault_table
import hil_scenarios.loader as loader
from bus_sim.cli import main
from dbc.errors import ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario
from hil_scenarios.model import Timing

#: One row of every kind on Case 1's ring of four (security on, so every attack applies).
EVERY_KIND = """
[security]
profile = "classic"
seed = 1

[[faults]]
kind = "forge"
node = 2
t_h = 0.0
power = 0.5
count = 2
seed = 11

[[faults]]
kind = "replay"
node = 2
t_h = 0.0
ticks_back = 2

[[faults]]
kind = "compromised"
node = 1
t_h = 0.005
soc_offset = 0.01
as_node = 2

[[faults]]
kind = "spoof"
node = 3
as_node = 2
crc = "valid"
t_h = 0.0

[[faults]]
kind = "babble"
node = 4
t_start_h = 0.01
t_end_h = 0.015
count = 3

[[faults]]
kind = "frame_loss"
t_start_h = 0.0
rate = 0.1
seed = 2

[[faults]]
kind = "bad_crc"
node = 4
t_start_h = 0.005
rate = 0.3

[[faults]]
kind = "corrupt"
node = 3
t_start_h = 0.005
rate = 0.2
bits = 2

[[faults]]
kind = "wrong_dlc"
node = 1
t_start_h = 0.01
t_end_h = 0.012
dlc = 0

[[faults]]
kind = "frozen_counter"
node = 2
t_start_h = 0.01
messages = ["Est", "Cmd"]

[[faults]]
kind = "stuck_estimate"
node = 1
t_start_h = 0.012

[[faults]]
kind = "delay"
node = 4
t_start_h = 0.0
ticks = 1
jitter = 1

[[faults]]
kind = "reboot"
node = 3
t_h = 0.01

[[faults]]
kind = "wire_error"
t_start_h = 0.0
rate = 0.01
seed = 3

[[faults]]
kind = "node_loss"
node = 4
t_h = 0.015
"""


def _case1(extra: str = "", hours: float = 1.0, period_s: float | None = None) -> str:
    text = shipped("case1").read_text()
    text = re.sub(r"duration_h = [0-9.]+", f"duration_h = {hours}", text)
    if period_s is not None:
        text = re.sub(r"period_s = [0-9.]+", f"period_s = {period_s}", text)
    return text + extra


def _count_parses(monkeypatch) -> Counter:
    """Count the loader's parses of a faults table and the rows parsed (wrapping the one parse
    function, hil_scenarios.faults.parse_row, and the loader's call of parse_faults)."""
    counts: Counter = Counter()
    row, table = fault_table.parse_row, loader.parse_faults

    def counted_row(*a, **k):
        counts["rows"] += 1
        return row(*a, **k)

    def counted_table(*a, **k):
        counts["tables"] += 1
        return table(*a, **k)

    monkeypatch.setattr(fault_table, "parse_row", counted_row)
    monkeypatch.setattr(loader, "parse_faults", counted_table)
    return counts


def test_every_kind_is_in_the_test_scenario():
    """Every kind but the sensor kinds, which need [sensors] (tests/test_sensors_faults.py)."""
    sc = loads_scenario(_case1(EVERY_KIND), str(shipped("case1")))
    kinds = [k for k in fault_table.KINDS.names() if k not in fault_table.SENSOR_KINDS]
    assert sorted({s.kind for s in sc.fault_specs}) == sorted(kinds)


def test_a_run_parses_the_rows_once_at_load_and_never_again(tmp_path, monkeypatch):
    from bus_sim.runners import run

    counts = _count_parses(monkeypatch)
    sc = loads_scenario(_case1(EVERY_KIND, hours=0.02), str(shipped("case1")))
    rows = len(sc.faults)
    assert counts == {"tables": 1, "rows": rows}
    res = run(sc, str(tmp_path / "r.mcap"), interface="simbus")  # what bess-hil run runs
    assert res.result.ticks == sc.timing.n_ticks + 1
    assert counts == {"tables": 1, "rows": rows}  # the whole run parsed nothing


def test_bess_hil_run_parses_once_per_scenario_text_it_reads(tmp_path, monkeypatch, capsys):
    """``bess-hil run``: the scenario file once, and the scenario text embedded in the log once
    more, when the verdict is taken from the log (docs/DESIGN.md section 13)."""
    path = tmp_path / "every.toml"
    path.write_text(_case1(EVERY_KIND))
    counts = _count_parses(monkeypatch)
    argv = ["run", str(path), "-o", str(tmp_path / "e.mcap"), "-q", "--duration-h", "0.02"]
    assert main(argv) == 0, capsys.readouterr().err
    rows = EVERY_KIND.count("[[faults]]")
    assert counts == {"tables": 2, "rows": 2 * rows}


BAD_ATTACKS = {
    "forge count": ('kind = "forge"\nnode = 2\nt_h = 0.0\ncount = 0', "count"),
    "forge max_xi without Diag": (
        'kind = "forge"\nnode = 2\nt_h = 0.0\nmax_xi_soc = 1.0',
        "max_xi_soc",
    ),  # fmt: skip
    "replay ticks_back": ('kind = "replay"\nt_h = 0.0\nticks_back = 1001', "ticks_back"),
    "replay messages": ('kind = "replay"\nt_h = 0.0\nmessages = ["Diag"]', "messages"),
    "compromised as_node": ('kind = "compromised"\nnode = 1\nt_h = 0.0\nas_node = 3', "as_node"),
}


@pytest.mark.parametrize("case", sorted(BAD_ATTACKS))
def test_a_bad_attack_parameter_is_refused_at_load(case):
    row, key = BAD_ATTACKS[case]
    text = _case1(f'\n[[faults]]\nkind = "node_loss"\nnode = 3\nt_h = 0.5\n\n[[faults]]\n{row}\n')
    with pytest.raises(ScenarioError, match=rf"faults\[1\]\.{key}: ") as err:
        loads_scenario(text, "bad.toml")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("command", ["simulate", "report", "dbc", "run"])
def test_every_command_refuses_a_bad_forge_row_in_one_line(tmp_path, command, capsys):
    path = tmp_path / "bad_forge.toml"
    path.write_text(_case1('\n[[faults]]\nkind = "forge"\nnode = 2\nt_h = 0.0\ncount = 101\n'))
    argv = {
        "simulate": ["simulate", str(path)],
        "report": ["report", str(path), "-o", str(tmp_path / "rep")],
        "dbc": ["dbc", str(path)],
        "run": ["run", str(path), "-o", str(tmp_path / "x.mcap"), "-q"],
    }[command]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"bess-hil: error: {path}: faults[0].count: 101 is outside [1, 100]"]
    assert not (tmp_path / "rep").exists() and not (tmp_path / "x.mcap").exists()


def test_windows_in_ticks_come_from_tick_at():
    # 0.925 h at 30 s is tick 111 by tick_at, although 111 * period_h < 0.925 in floating
    # point: every window, frame_loss's included, starts where its /sim/events record does
    timing = Timing(duration_h=2.0, period_s=30.0, substeps=20, bitrate=500_000, silence_ticks=3)
    assert timing.tick_at(0.925) == 111 and 111 * timing.period_h < 0.925
    rows = (
        'kind = "frame_loss"\nt_start_h = 0.925\nt_end_h = 1.725\nrate = 0.99\nseed = 0',
        'kind = "node_loss"\nnode = 3\nt_h = 1.85',
        'kind = "bad_crc"\nt_start_h = 0.1\nt_end_h = 0.35',
    )
    text = _case1("".join(f"\n[[faults]]\n{r}\n" for r in rows), hours=2.0, period_s=30.0)
    sc = loads_scenario(text, str(shipped("case1")))
    for spec in sc.fault_specs:
        assert spec.k0 == sc.timing.tick_at(spec.t_start_h)
        assert spec.k1 == (math.inf if spec.t_end_h is None else sc.timing.tick_at(spec.t_end_h))
    loss, node_loss, _ = sc.fault_specs
    assert (loss.k0, loss.k1, node_loss.k0) == (111, 207, 222)
    assert sc.loss_ticks == {1: math.inf, 2: math.inf, 3: 222, 4: math.inf}

    from bus_sim.faults.kinds import MeasLoss

    meas = MeasLoss(sc)
    assert not meas.drop(110, 1)  # before the window: no draw
    assert meas.drop(111, 1)  # the window's first tick (the first draw of seed 0 is 0.64)


def test_specs_are_typed_and_keep_the_row_as_written():
    sc = loads_scenario(_case1(EVERY_KIND), str(shipped("case1")))
    by_kind = {s.kind: s for s in sc.fault_specs}
    forge = by_kind["forge"].params
    assert isinstance(forge, fault_table.Forge)
    assert (forge.messages, forge.power, forge.soc, forge.count, forge.seed) == (
        ("Est",), 0.5, None, 2, 11,
    )  # fmt: skip
    assert by_kind["babble"].params == fault_table.Babble(id=0x080, count=3, data=b"\xff" * 8)
    assert by_kind["wire_error"].params.messages is None  # not given: every frame
    assert by_kind["frozen_counter"].params.messages == ("Est", "Cmd")
    assert by_kind["stuck_estimate"].params == fault_table.StuckEstimate()
    assert by_kind["forge"].raw == {"power": 0.5, "count": 2, "seed": 11}  # as written
    assert [s.index for s in sc.fault_specs] == list(range(len(sc.faults)))
    for row, spec in zip(sc.faults, sc.fault_specs):
        assert (row.kind, row.node, row.t_start_h, row.t_end_h) == (
            spec.kind, spec.node, spec.t_start_h, spec.t_end_h,
        )  # fmt: skip
        assert row.params == spec.raw
    assert pickle.loads(pickle.dumps(sc)) == sc  # campaigns and processes may pickle it


def test_one_table_of_kinds_and_parameters():
    from bus_sim.campaign.spec import fault_params
    from bus_sim.faults import kinds

    names = fault_table.KINDS.names()
    assert loader.FAULT_KINDS == names
    assert fault_table.attack_kinds() == ("forge", "replay", "compromised")
    assert kinds.FAULT_PARAMS is fault_table.FAULT_PARAMS
    for kind in names:
        decl = fault_table.KINDS[kind]
        assert fault_params(kind) == decl.param_names == fault_table.FAULT_PARAMS[kind]
        assert decl.needs_node == (kind in fault_table.FAULTS_NEEDING_NODE)


def test_an_unknown_attack_parameter_is_named_like_any_other():
    text = _case1('\n[[faults]]\nkind = "forge"\nnode = 2\nt_h = 0.0\ncout = 2\n')
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.cout: unknown forge parameter 'cout'; "
                       r"did you mean 'count'\?"):  # fmt: skip
        loads_scenario(text, "bad.toml")


def test_a_registry_refuses_a_kind_twice():
    from hil_scenarios.registry import Registry

    reg: Registry = Registry("plant model")
    decl = fault_table.FaultKind("ideal", fault_table.NodeLoss, lambda row: fault_table.NodeLoss())
    assert reg.register(decl) is decl and reg.names() == ("ideal",) and "ideal" in reg
    with pytest.raises(ValueError, match="plant model 'ideal' is registered already"):
        reg.register(decl)


def test_detected_losses_join_rows_and_specs_alike():
    sc = loads_scenario(_case1('\n[[faults]]\nkind = "node_loss"\nnode = 3\nt_h = 0.5\n'), "c.toml")
    judged = fault_table.with_node_losses(sc, [(3, 0.2), (2, 0.1)])  # node 3 is scripted
    assert [(f.kind, f.node, f.t_start_h) for f in judged.faults] == [
        ("node_loss", 3, 0.5), ("node_loss", 2, 0.1),
    ]  # fmt: skip
    added = judged.fault_specs[-1]
    assert (added.index, added.node, added.k0) == (1, 2, sc.timing.tick_at(0.1))
    assert judged.loss_ticks[2] == added.k0
    assert fault_table.with_node_losses(sc, []) is sc


def test_the_scenario_layer_loads_every_shipped_scenario_without_bus_sim():
    code = (
        "import sys\n"
        "from hil_scenarios import SCENARIO_DIR\n"
        "from hil_scenarios.loader import load_scenario\n"
        "for p in sorted(SCENARIO_DIR.glob('*.toml')):\n"
        "    load_scenario(p)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'bus_sim'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stderr
