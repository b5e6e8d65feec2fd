"""The nodes' own max |xi| per channel over the run (``BusRunResult.node_max_xi``): what their
Diag frames report interval by interval, taken from their state in-process, so that no
figure of a secured run rests on a frame a forger could send. In the classic profile Diag
carries no MAC (CRC and alive counter only): a forged Diag is accepted, and ``node_max_xi``
does not see it; in the fd profile the forged Diag is dropped as ``bad_mac``."""

from __future__ import annotations

import math
import re
from collections import defaultdict
from pathlib import Path

import pytest
from scenario_files import shortened

from bms_node.node import BmsNode, NodeConfig
from bus_sim.core.realtime import RealtimeOptions
from bus_sim.faults.attacks import attack_specs
from bus_sim.mcaplog import McapReader
from bus_sim.runners import run, run_realtime_inprocess
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.codec import get_codec
from dbc.errors import ScenarioError
from hil_scenarios.loader import load_scenario, loads_scenario

ROOT = Path(__file__).resolve().parents[1]
ATTACK = ROOT / "hil_scenarios" / "case1_attack.toml"
#: MaxXiPower / MaxXiSoc resolution (dbc/layout.py): a Diag value is the node's to +-0.0005
DIAG_RESOLUTION = 1e-3
#: node 2's Diag forged with a broken SoC funnel and a power figure just inside it
FORGE_DIAG = """
[[faults]]
kind = "forge"
node = 2
t_h = 0.0
messages = ["Diag"]
max_xi_power = 0.99
max_xi_soc = 3.0
seed = 5
"""


def accepted_diag(log: str, window=(0.0, math.inf)) -> dict[int, list[tuple]]:
    """node id -> (MaxXiPower, MaxXiSoc) of every Diag in the log (logged in ``window``, s of
    simulated time) that the simulator's E2E rule accepts (CRC, alive counter: a repeated
    counter is dropped), in log order."""
    codec = get_codec()
    checker = codec.checker()
    out: dict[int, list[tuple]] = defaultdict(list)
    for msg in McapReader(log):
        if msg.is_extended_id or (codec.parse_id(msg.arbitration_id) or ("",))[0] != "Diag":
            continue
        d = checker.receive(msg)
        if d is not None and window[0] <= msg.timestamp < window[1]:
            out[d.node_id].append((d.signals["MaxXiPower"] or 0.0, d.signals["MaxXiSoc"] or 0.0))
    return out


def diag_max(log: str, window=(0.0, math.inf)) -> dict[int, tuple[float, float]]:
    return {
        nid: (max(p for p, _ in v), max(e for _, e in v))
        for nid, v in accepted_diag(log, window).items()
    }


def assert_matches_diag(node_max_xi, log: str, ids) -> None:
    reported = diag_max(log)
    assert sorted(node_max_xi) == sorted(ids) == sorted(reported)
    for nid in ids:
        own, diag = node_max_xi[nid], reported[nid]
        assert own[0] > 0.0 and own[1] > 0.0, (nid, own)
        for ch in range(2):
            assert own[ch] == pytest.approx(diag[ch], abs=DIAG_RESOLUTION), (nid, ch, own, diag)


@pytest.fixture(scope="module")
def case1_1h(tmp_path_factory):
    return load_scenario(shortened("case1", tmp_path_factory.mktemp("case1"), 1.0))


@pytest.fixture(scope="module")
def simbus_clean(case1_1h, tmp_path_factory):
    log = str(tmp_path_factory.mktemp("simbus") / "clean.mcap")
    return run_simbus(case1_1h, log), log


def test_simbus_node_max_xi_is_the_max_of_the_nodes_diag(case1_1h, simbus_clean):
    result, log = simbus_clean
    assert_matches_diag(result.result.node_max_xi, log, case1_1h.node_ids)


def test_inprocess_virtual_node_max_xi_is_the_max_of_the_nodes_diag(
    case1_1h, simbus_clean, tmp_path
):
    log = str(tmp_path / "virtual.mcap")
    got = run(case1_1h, log, interface="virtual").result.node_max_xi
    assert_matches_diag(got, log, case1_1h.node_ids)
    # the same nodes fed the same frames: the same figures as on the simulated bus
    want = simbus_clean[0].result.node_max_xi
    for nid in case1_1h.node_ids:
        assert got[nid] == pytest.approx(want[nid], abs=1e-12)


def test_realtime_inprocess_fills_node_max_xi(tmp_path):
    """Real time (threads on the virtual bus, x1000): the same field from the nodes' state;
    every Diag the log holds is covered by it (a late frame may be missing from the log)."""
    sc = load_scenario(shortened("case1", tmp_path, 0.2))
    log = str(tmp_path / "rt.mcap")
    got = run_realtime_inprocess(sc, log, RealtimeOptions.make(sc, cycle_ms=10.0)).result
    reported = diag_max(log)
    assert sorted(got.node_max_xi) == sc.node_ids
    for nid, own in got.node_max_xi.items():
        assert own[0] > 0.0 and own[1] > 0.0
        for ch in range(2):
            assert own[ch] >= reported[nid][ch] - DIAG_RESOLUTION / 2, (nid, own, reported[nid])


def test_run_max_xi_is_kept_across_a_reboot(case1_1h, simbus_clean, tmp_path):
    """A rebooted node's figure is over everything it computed: its reset state starts its
    Diag figures again, its run-long max does not."""
    node = BmsNode(NodeConfig.from_scenario(case1_1h, 1))
    node.run_max_xi[:] = [0.5, 0.7]
    node.reset()
    assert node.run_max_xi == [0.5, 0.7]
    path = tmp_path / "reboot.toml"
    path.write_text(
        Path(case1_1h.source).read_text(encoding="utf-8")
        + '\n[[faults]]\nkind = "reboot"\nnode = 1\nt_h = 0.5\n',
        encoding="utf-8",
    )
    log = str(tmp_path / "reboot.mcap")
    got = run_simbus(load_scenario(path), log).result
    assert got.node_faults[1].rebooted == 180
    own = got.node_max_xi[1]
    # up to the reboot (1800 s) node 1 is the clean run's node 1; after it, it starts again
    before = diag_max(simbus_clean[1], (0.0, 1800.0))[1]
    after = diag_max(log, (1800.0, math.inf))[1]
    assert diag_max(log, (0.0, 1800.0))[1] == before
    # power: its peak came before the reboot (0.435; 0.319 after), SoC after it (an escape)
    assert before[0] > after[0] + 0.05 and after[1] > before[1] + 0.05, (before, after)
    assert own[0] == pytest.approx(before[0], abs=DIAG_RESOLUTION)
    assert own[1] == pytest.approx(after[1], abs=DIAG_RESOLUTION)


def _secured(profile: str, hours: float, attack: str = ""):
    """case1_attack.toml with ``profile``, cut to ``hours``, its attacks replaced by ``attack``."""
    text = ATTACK.read_text(encoding="utf-8").split("# The outsider attacks")[0]
    text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", text)
    text = re.sub(r'(?m)^profile = "classic"', f'profile = "{profile}"', text)
    return loads_scenario(text + attack, source=str(ATTACK), base_dir=ATTACK.parent)


@pytest.fixture(scope="module")
def classic_clean(tmp_path_factory):
    sc = _secured("classic", 0.5)
    log = str(tmp_path_factory.mktemp("classic") / "clean.mcap")
    return run_simbus(sc, log).result, log


def test_classic_forged_diag_is_accepted_and_node_max_xi_does_not_see_it(classic_clean, tmp_path):
    clean, clean_log = classic_clean
    assert_matches_diag(clean.node_max_xi, clean_log, [1, 2, 3, 4])
    sc = _secured("classic", 0.5, FORGE_DIAG)
    log = str(tmp_path / "forged.mcap")
    got = run_simbus(sc, log).result
    sec = got.security
    # one forged Diag per Diag of node 2 after its first (the forger copies its other
    # signals), each accepted, each pushing the genuine one out as a repeated counter
    forged = sec["attack_frames"]["forge"]
    assert forged == sc.timing.n_ticks // 10
    assert sec["forged_accepted"] == forged
    assert got.drops["repeated_counter"] == forged
    # the log, read with the receivers' E2E rule, holds node 2's forged figures
    diag = accepted_diag(log)[2]
    assert diag[1:] == [(0.99, 3.0)] * forged
    assert diag_max(log)[2] == (0.99, 3.0)  # a figure from Diag: the funnel broken
    # the nodes' own state does not see the forgery: the clean run's figures, bit for bit
    assert got.node_max_xi == clean.node_max_xi
    assert max(got.node_max_xi[2]) < 1.0


def test_fd_forged_diag_is_dropped_as_bad_mac(classic_clean, tmp_path):
    clean = classic_clean[0]
    sc = _secured("fd", 0.5, FORGE_DIAG)
    log = str(tmp_path / "fd.mcap")
    got = run_simbus(sc, log).result
    sec = got.security
    forged = sec["attack_frames"]["forge"]
    assert forged == sc.timing.n_ticks // 10
    assert sec["forged_accepted"] == 0
    assert sec["drops"] == {"bad_mac": forged}
    assert "repeated_counter" not in got.drops
    # only node 2's genuine Diag frames reached the log
    assert len(accepted_diag(log)[2]) == forged + 1
    assert_matches_diag(got.node_max_xi, log, [1, 2, 3, 4])
    assert got.node_max_xi == clean.node_max_xi


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ('messages = ["Diag"]\nmax_xi_soc = 5.0', r"faults\[0\]\.max_xi_soc.*outside"),
        ('messages = ["Diag"]\nmax_xi_power = -0.1', r"faults\[0\]\.max_xi_power.*outside"),
        ('messages = ["Est"]\nmax_xi_power = 0.5', r"faults\[0\]\.max_xi_power.*Diag"),
    ],
)
def test_forge_max_xi_parameters_are_checked(rows, match):
    attack = f'\n[[faults]]\nkind = "forge"\nnode = 2\nt_h = 0.0\n{rows}\n'
    with pytest.raises(ScenarioError, match=match):
        attack_specs(_secured("classic", 0.1, attack))


def test_replay_does_not_take_diag():
    attack = '\n[[faults]]\nkind = "replay"\nnode = 2\nt_h = 0.0\nmessages = ["Diag"]\n'
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.messages"):
        attack_specs(_secured("classic", 0.1, attack))
