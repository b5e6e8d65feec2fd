"""SocketCAN on vcan0: Case 1 in lockstep, in-process, every node its own socketcan Bus.

Run where the kernel has AF_CAN and a vcan0 interface is up (README, "vcan and real
interfaces"); elsewhere every test here skips with the reason. The bus is shared with whatever
else is on vcan0, so the run uses it alone: nothing else should be sending on it meanwhile.
"""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest

from bus_sim.analysis.metrics import compute
from bus_sim.logs.log_trace import load_run
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

CHANNEL = os.environ.get("BESS_HIL_VCAN", "vcan0")


def _socketcan_skip_reason() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "no AF_CAN in this Python (not Linux)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return "no AF_CAN in this kernel"
    try:
        sock.bind((CHANNEL,))
    except OSError:
        return f"no {CHANNEL} interface (modprobe vcan; ip link add dev {CHANNEL} type vcan; ip link set up {CHANNEL})"
    finally:
        sock.close()
    return None


_REASON = _socketcan_skip_reason()
pytestmark = pytest.mark.skipif(_REASON is not None, reason=_REASON or "")


def test_case1_lockstep_on_vcan_equals_the_virtual_bus(tmp_path):
    scenario = load_scenario(shipped("case1"))
    vcan_log = tmp_path / "vcan.mcap"
    virtual_log = tmp_path / "virtual.mcap"
    run_in_loop(scenario, str(vcan_log), interface="socketcan", channel=CHANNEL)
    run_in_loop(scenario, str(virtual_log))
    on_vcan, on_virtual = load_run(str(vcan_log)), load_run(str(virtual_log))
    assert on_vcan.run_info["interface"] == "socketcan"
    for name in ("phat", "ehat", "power", "soc"):
        assert np.array_equal(getattr(on_vcan.trace, name), getattr(on_virtual.trace, name)), name
    metrics = compute(on_vcan.trace, on_vcan.scenario)
    assert metrics.funnel_held and all(metrics.within_bounds.values()), metrics


def test_socketcan_frames_round_trip_with_the_codec():
    import can

    from dbc.codec import get_codec

    codec = get_codec()
    frame = codec.encode("Est", 3, {"PowerEstimate": 0.0625, "SocEstimate": 0.5}, counter=7)
    with (
        can.Bus(interface="socketcan", channel=CHANNEL) as rx,
        can.Bus(interface="socketcan", channel=CHANNEL) as tx,
    ):
        tx.send(frame)
        got = rx.recv(2.0)
    assert got is not None and got.arbitration_id == frame.arbitration_id
    decoded = codec.decode(got)
    assert decoded.node_id == 3 and decoded.signals["PowerEstimate"] == pytest.approx(0.0625)
