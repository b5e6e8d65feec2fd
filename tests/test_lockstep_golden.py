"""Lockstep logs are identical across runs, and a digest of every frame, truth record and event of
three runs must not change: a refactor that keeps behaviour keeps them.

The digests were first captured from the two simulator loops before the tick engine
(bus_sim/core/) replaced them, and the engine reproduced them exactly; they were captured again
when the frame layout changed on purpose (the CiA 301 heartbeat and the Diag message,
dbc/layout.py) and the nodes moved to the shared numerical kernel (bms_node/kernel.py: sums in
ascending neighbour id, so estimates moved in their last bits)."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import can
import pytest

from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop
from dbc.codec import get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

EVERY_FAULT = "".join(
    f"[[faults]]\n{row}\n"
    for row in (
        'kind = "reboot"\nnode = 3\nt_h = 0.5',
        'kind = "stuck_estimate"\nnode = 1\nt_start_h = 0.2\nt_end_h = 0.3',
        'kind = "frozen_counter"\nnode = 2\nt_start_h = 0.3\nt_end_h = 0.35',
        'kind = "bad_crc"\nnode = 4\nt_start_h = 0.1\nt_end_h = 0.6\nrate = 0.2\nseed = 3',
        'kind = "corrupt"\nt_start_h = 0.1\nt_end_h = 0.6\nrate = 0.05\nseed = 4',
        'kind = "wrong_dlc"\nnode = 1\nt_start_h = 0.4\nt_end_h = 0.45\ndlc = 0',
        'kind = "spoof"\nnode = 2\nas_node = 3\nt_start_h = 0.1\nt_end_h = 0.7',
        'kind = "babble"\nnode = 1\nt_start_h = 0.6\nt_end_h = 0.65\nid = 0x181',
        'kind = "delay"\nt_start_h = 0.7\nt_end_h = 0.8\nticks = 2\njitter = 1',
        'kind = "frame_loss"\nt_start_h = 0.1\nrate = 0.02\nseed = 1',
        'kind = "node_loss"\nnode = 4\nt_h = 0.9',
    )
)

#: Digests of the three lockstep logs on python-can's virtual bus (see the module docstring).
GOLDEN = {
    "plain": "18076415c8be41d8ce899c41e412e60b4c9111c10a417d39f6971ea5a696b648",
    "every_fault": "cecb5c4ae0c780cb25fd9d45acdb3e00d65c68cea18ea9e8fc18c6a666767880",
    "garbage": "cfcb260ac9d882ec5d8b38c8fec52b03368cc6fc614cbf42d65a60eff2d69eb0",
}


def _scenario(name: str):
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 1.0", shipped("case1").read_text())
    if name == "every_fault":
        text += "\n" + EVERY_FAULT
    return loads_scenario(text, source=str(shipped("case1")), name=f"golden_{name}")


def _inject(name: str):
    if name != "garbage":
        return None
    codec = get_codec()

    def inject(k: int) -> list[can.Message]:
        if k % 7:
            return []
        bad = codec.encode("Est", 2, {"PowerEstimate": 0.1, "SocEstimate": 0.5}, counter=k)
        bad.data[7] ^= 0x5A
        short = can.Message(
            arbitration_id=codec.frame_id("Meas", 1), data=b"\x01", is_extended_id=False
        )
        return [bad, short, can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False)]

    return inject


def log_digest(path: Path) -> str:
    """SHA-256 over every frame (time, id, data, direction, channel), truth record and event."""
    h = hashlib.sha256()
    for f in load_run(str(path), keep_frames=True).frames:
        h.update(
            f"{f.timestamp!r} {f.arbitration_id} {bytes(f.data).hex()} {f.is_rx} {f.channel}\n".encode()
        )
    for topic in ("/sim/truth", "/sim/events"):
        for _, t, rec in iter_json(str(path), topic):
            h.update(f"{topic} {t} {json.dumps(rec, sort_keys=True)}\n".encode())
    return h.hexdigest()


def _run(name: str, path: Path):
    return run_in_loop(
        _scenario(name),
        str(path),
        interface="virtual",
        channel="golden",
        reply_timeout_s=2.0,
        inject=_inject(name),
    )


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_lockstep_log_equals_its_recorded_digest(tmp_path, name):
    path = tmp_path / f"{name}.mcap"
    result = _run(name, path)
    assert result.timeouts == 0
    assert log_digest(path) == GOLDEN[name]


def test_two_lockstep_runs_give_identical_logs(tmp_path):
    """Every record of every topic, in order, and the files' bytes (a lockstep log's chunks
    close by size only, bus_sim/logs/runlog.py)."""
    paths = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    for p in paths:
        _run("every_fault", p)
    frames = [
        [(f.timestamp, f.arbitration_id, bytes(f.data), f.is_rx, f.channel) for f in
         load_run(str(p), keep_frames=True).frames]
        for p in paths
    ]  # fmt: skip
    assert frames[0] == frames[1] and len(frames[0]) > 5000
    assert log_digest(paths[0]) == log_digest(paths[1])
    assert paths[0].read_bytes() == paths[1].read_bytes()
