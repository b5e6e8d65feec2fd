"""bess-hil rerun: fresh nodes driven by a log's recorded frames reproduce its node frames.

The log is Case 1 cut to 1 h (361 ticks, 4 nodes) to keep the test short.
"""

from __future__ import annotations

import re
import shutil

import can
import pytest

import bms_node.node
from bus_sim.analysis.rerun import rerun_log
from bus_sim.cli import main
from bus_sim.mcaplog import McapLog, McapReader
from bus_sim.runners import run_in_loop
from dbc.codec import get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

ALTERED_TICK = 100
ALTERED_NODE = 2


@pytest.fixture(scope="module")
def case1_log(tmp_path_factory):
    text = shipped("case1").read_text()
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 1.0", text)
    scenario = loads_scenario(text, source=str(shipped("case1")), name="case1_1h")
    path = tmp_path_factory.mktemp("rerun") / "case1_1h.mcap"
    run_in_loop(scenario, str(path))
    return path, scenario


def _rewrite(src, dst, change, **log_options) -> int:
    """Copy the log's frames and metadata to ``dst`` through McapLog, ``change(msg)`` returning
    the frame to write; returns how many frames were changed."""
    reader = McapReader(str(src))
    frames = list(reader)
    changed = 0
    with McapLog(str(dst), **log_options) as log:
        for name, record in reader.metadata.items():
            log.add_metadata(name, record)
        for msg in frames:
            new = change(msg)
            changed += new is not msg
            log.write_frame(new)
    return changed


def test_rerun_of_an_unchanged_log_passes(case1_log, capsys):
    path, scenario = case1_log
    assert main(["rerun", str(path), "-q"]) == 0
    out = capsys.readouterr().out
    ticks = scenario.timing.n_ticks + 1
    assert f"{ticks} ticks" in out and "identical" in out
    beats = 4 * (ticks // 10 + 1)
    assert f"Est {4 * ticks}, Cmd {4 * ticks}, Diag {beats}, Heartbeat {beats}" in out


def test_rerun_reads_the_compact_mcap_form(case1_log, tmp_path, capsys):
    path, _ = case1_log
    compact = tmp_path / "compact.mcap"
    _rewrite(path, compact, lambda m: m, frames_per_message=256)
    assert compact.stat().st_size < path.stat().st_size / 4
    assert main(["rerun", str(compact), "-q"]) == 0
    assert "identical" in capsys.readouterr().out


def test_rerun_fails_at_an_altered_estimate(case1_log, tmp_path, capsys):
    path, _ = case1_log
    codec = get_codec()
    est_id = codec.frame_id("Est", ALTERED_NODE)
    tick = -1
    altered = {}

    def change(msg):
        nonlocal tick
        if msg.arbitration_id == codec.frame_id("Sync"):
            tick = int(codec.decode(msg).signals["Tick"])
        if msg.arbitration_id != est_id or tick != ALTERED_TICK:
            return msg
        d = codec.decode(msg)
        signals = dict(d.signals)
        signals["PowerEstimate"] += 1e-3
        new = codec.encode("Est", ALTERED_NODE, signals, counter=d.counter)  # valid CRC
        new.timestamp, new.channel, new.is_rx = msg.timestamp, msg.channel, msg.is_rx
        altered["recorded"] = signals["PowerEstimate"]
        return new

    bad = tmp_path / "altered.mcap"
    assert _rewrite(path, bad, change) == 1
    assert main(["rerun", str(bad), "-q"]) == 1
    out = capsys.readouterr().out
    # the altered frame itself is the first difference: its tick, node and message. (The
    # neighbours of node 2 consume it at tick 101, but they are fed the recorded frames and
    # their re-run frames of tick 101 would differ only after this one.)
    assert f"first difference: tick {ALTERED_TICK}," in out
    assert f"node {ALTERED_NODE}, Est" in out
    r = rerun_log(str(bad))
    diff = r.difference
    assert (diff.tick, diff.node, diff.position) == (ALTERED_TICK, ALTERED_NODE, 0)
    rec, now = codec.decode(diff.recorded), codec.decode(diff.now)
    assert rec.signals["PowerEstimate"] == pytest.approx(altered["recorded"])
    assert now.signals["PowerEstimate"] == pytest.approx(altered["recorded"] - 1e-3, abs=1e-5)
    assert diff.time_s == pytest.approx(ALTERED_TICK * 10.0, abs=0.01)
    # every frame logged before the altered one compared equal
    assert r.compared["Est"] == 4 * ALTERED_TICK + (ALTERED_NODE - 1)


def test_rerun_detects_a_changed_gain(case1_log, monkeypatch, capsys):
    """A code change in the node (here: the PPC coupling gain k of the power channel 10 %
    higher) makes rerun fail at the first estimate it changes: tick 1 (tick 0 integrates
    nothing), node 1's Est (the lowest id of the tick)."""
    path, _ = case1_log
    original = bms_node.node.make_pair

    def make_pair(spec, kind=None):
        power, soc = original(spec, kind)
        power.k *= 1.1
        return power, soc

    monkeypatch.setattr(bms_node.node, "make_pair", make_pair)
    assert main(["rerun", str(path), "-q"]) == 1
    out = capsys.readouterr().out
    assert "first difference: tick 1," in out and "node 1, Est" in out
    assert "PowerEstimate=" in out


FAULTS = {
    "node_loss": '[[faults]]\nkind = "node_loss"\nnode = 3\nt_h = 0.5\n',
    "frame_loss": '[[faults]]\nkind = "frame_loss"\nt_start_h = 0.01\nrate = 0.05\nseed = 7\n',
}


@pytest.mark.parametrize("fault", ["node_loss", "frame_loss", "garbage"])
def test_rerun_reproduces_faulty_runs(tmp_path, fault, capsys):
    """A lost node is fed nothing from its loss; frame_loss receptions are drawn as the node
    agents drew them; garbage frames on listened ids reach the checkers as in the run."""
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 1.0", shipped("case1").read_text())
    text += "\n" + FAULTS.get(fault, "")
    scenario = loads_scenario(text, source=str(shipped("case1")), name=f"case1_{fault}")
    inject = None
    if fault == "garbage":
        codec = get_codec()

        def inject(k):  # every 7th tick a bad-CRC Est of node 2, a short Meas, a stray id
            if k % 7:
                return []
            bad = codec.encode("Est", 2, {"PowerEstimate": 0.1, "SocEstimate": 0.5}, counter=k)
            bad.data[7] ^= 0x5A
            return [
                bad,
                can.Message(
                    arbitration_id=codec.frame_id("Meas", 1), data=b"\x01", is_extended_id=False
                ),
                can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False),
            ]

    path = tmp_path / f"{fault}.mcap"
    result = run_in_loop(scenario, str(path), reply_timeout_s=1.0, inject=inject)
    assert result.timeouts == 0
    if fault == "frame_loss":
        assert sum(result.node_lost.values()) > 0
    if fault == "garbage":
        # nodes 1 and 3 listen to node 2's Est (ring), node 1 to its Meas: they dropped some
        assert sum(result.node_drops[1].values()) > 0 and sum(result.node_drops[3].values()) > 0
    assert main(["rerun", str(path), "-q"]) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    assert "identical" in out


def test_rerun_of_a_cut_log_compares_its_complete_ticks(case1_log, tmp_path, capsys):
    path, _ = case1_log
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)
    with open(cut, "r+b") as f:
        f.truncate(path.stat().st_size // 2)
    assert main(["rerun", str(cut), "-q"]) == 0
    captured = capsys.readouterr()
    assert "truncated" in captured.err and "identical" in captured.out


def test_rerun_of_a_file_that_is_not_a_log(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_text("not mcap")
    assert main(["rerun", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
