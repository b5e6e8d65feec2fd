"""``bess-hil monitor`` (issue 31): a terminal view of a bus or a log, decoded.

* Under a pseudo-terminal (python's pty, the screen read back with the ``pyte`` terminal
  emulator) over a real-time run on a ZeroMQ proxy: every node's Est appears with its rate
  (one a cycle), the NMT states, and the keys sort, filter, pause and quit.
* The model: counters and E2E state, drops by reason (a bad CRC, a repeated counter, an
  unknown id), NMT states and commands, bus load, rates over the window, filter and sort;
  SecOC MACs checked with the run's keys (a forged frame is ``bad_mac``).
* A log as text (output not a terminal), and bad input in one line.
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import termios
import time
from collections.abc import Iterator

import can
import pytest

from bus_sim.live.monitor_model import MonitorModel, SecocWatch, format_screen
from dbc.codec import get_codec
from dbc.nmt import NmtCommand, nmt_frame
from hil_scenarios import shipped

BESS_HIL = [sys.executable, "-m", "bus_sim"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
CASE1 = str(shipped("case1"))
CODEC = get_codec()


# ------------------------------------------------------------------------------ the model
def _est(node: int, counter: int, p: float = 0.06, e: float = 0.5) -> can.Message:
    return CODEC.encode("Est", node, {"PowerEstimate": p, "SocEstimate": e}, counter=counter)


def test_rows_counters_rates_and_drops_by_reason():
    model = MonitorModel(window_s=2.0)
    for k in range(10):  # 10 frames a second of each node's Est
        for n in (1, 2):
            model.feed(_est(n, k), k * 0.1)
    model.feed(CODEC.encode("Heartbeat", 1, {"NodeState": 5}), 1.0)
    model.feed(CODEC.encode("Heartbeat", 2, {"NodeState": 4}), 1.0)
    bad = _est(1, 10)
    bad.data = bytearray(bad.data)
    bad.data[3] ^= 0x40  # a flipped bit: the CRC no longer matches
    model.feed(bad, 1.0)
    model.feed(_est(2, 9), 1.0)  # the counter of its last frame again
    model.feed(can.Message(arbitration_id=0x555, data=b"\x00", is_extended_id=False), 1.0)
    model.feed(nmt_frame(NmtCommand.STOP, 2), 1.0)
    rows = {r.label(): (r, rate) for r, rate in model.table(1.0)}
    est1, rate1 = rows["Est 1"]
    assert est1.count == 11 and est1.counter == 9 and est1.e2e == "bad_crc"
    assert dict(est1.drops) == {"bad_crc": 1}
    assert rate1 == pytest.approx(11 / 1.0)  # 11 frames over the first second
    est2, _ = rows["Est 2"]
    assert est2.e2e == "repeated_counter" and est2.values["SocEstimate"] == 0.5
    assert dict(model.drops) == {"bad_crc": 1, "repeated_counter": 1, "unknown_id": 1}
    assert model.nmt == {1: "operational", 2: "stopped"}
    assert rows["NMT"][0].values == {"Command": "stop", "Node": "2"}
    assert model.bus_load(1.0) > 0
    # filter and sort
    assert [r.label() for r, _ in model.table(1.0, text_filter="est 2")] == ["Est 2"]
    assert [r.label() for r, _ in model.table(1.0, text_filter="bad_crc")] == ["Est 1"]
    by_drops = model.table(1.0, sort="drops")
    assert sum(by_drops[0][0].drops.values()) == 1
    text = format_screen(model, 1.0, "test")
    assert "drops: bad_crc 1, repeated_counter 1, unknown_id 1" in text
    assert "NMT: 1 operational, 2 stopped" in text
    # later: the window forgets the old frames
    assert model.table(5.0)[0][1] == 0.0
    assert rows["Est 1"][0].rate(5.0, model.window_s) == 0.0  # (11 frames, all over 2 s ago)
    # after the window rolled over, the rate is the new one (4 a second), not the run's
    # average since the first frame ((23 - 1) frames over 8 s)
    for k in range(12):
        model.feed(_est(1, 11 + k), 5.25 + 0.25 * k)  # 5.25 ... 8.0
    est1, rate1 = {r.label(): (r, rate) for r, rate in model.table(8.1)}["Est 1"]
    assert est1.count == 23 and rate1 == pytest.approx(8 / 2.0)  # 6.25 ... 8.0 in the window


def test_secoc_macs_are_checked_with_the_keys():
    """A [security] classic run's frames, protected by the simulator's and the nodes'
    endpoints: the monitor's watch verifies them (MAC ok, values decoded); a forged Est (a
    flipped payload bit, the MAC unchanged) is bad_mac."""
    from dbc.secoc import keys as K
    from dbc.secoc.endpoint import SecocEndpoint

    ids = [1, 2]
    keys = K.simulation_keys(7, K.all_keys(ids))
    sim = SecocEndpoint("classic", keys, node_id=None, node_ids=ids)
    nodes = {n: SecocEndpoint("classic", keys, node_id=n, node_ids=ids) for n in ids}
    model = MonitorModel(secoc=SecocWatch("classic", keys))
    assert model.secoc is not None and model.secoc.node_ids == ids
    for k in range(3):
        sim.start_tick(k)
        for msg in [CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10000})] + [
            CODEC.encode("Meas", n, {"SoC": 0.5, "Load": 0.05}, counter=k) for n in ids
        ]:
            model.feed(sim.protect(msg), float(k))
        for n in ids:
            nodes[n].start_tick(k)
            nodes[n].sync_tick = k
            model.feed(nodes[n].protect(_est(n, k)), k + 0.5)
    rows = {r.label(): r for r, _ in model.table(3.0)}
    assert rows["Sync"].mac == "ok" and rows["Sync"].values["Tick"] == 2
    assert rows["Meas 2"].mac == "ok" and rows["Meas 2"].e2e == "ok"
    assert rows["Est 1"].mac == "ok" and rows["Est 1"].values["SocEstimate"] == 0.5
    nodes[1].start_tick(3)
    nodes[1].sync_tick = 3
    forged = nodes[1].protect(_est(1, 3))
    forged.data = bytearray(forged.data)
    forged.data[0] ^= 0x01
    model.feed(forged, 3.5)
    assert rows["Est 1"].mac == "bad_mac" and dict(rows["Est 1"].drops) == {"bad_mac": 1}
    assert "MAC" in format_screen(model, 3.5, "test")


# ------------------------------------------------------------------------------ the command
def test_a_log_as_text_and_bad_input_in_one_line(tmp_path):
    log = tmp_path / "m.mcap"
    subprocess.run(
        [*BESS_HIL, "run", CASE1, "-q", "-o", str(log), "--duration-h", "0.1"],
        check=True, capture_output=True, env=ENV, timeout=60,
    )  # fmt: skip
    out = subprocess.run(
        [*BESS_HIL, "monitor", str(log)], capture_output=True, text=True, env=ENV, timeout=30
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert f"{log}: end of log | 513 frames" in lines[0]
    assert lines[1] == "NMT: 1 operational, 2 operational, 3 operational, 4 operational"
    for n in (1, 2, 3, 4):  # 37 Est over 360 s of log time: 0.1 a second
        assert re.search(
            rf"^0x18{n}\s+Est {n}\s+37\s+0\.10\s+4\s+ok\s+0\s+PowerEstimate=", out.stdout, re.M
        ), out.stdout
    for args, message in (
        ([str(log), "-c", "x"], "a log or a bus (-i, -c), not both"),
        ([str(log), "--key-file", "k"], "there is no MAC to check"),
        (["--secoc-profile", "fd"], "--secoc-profile: only with --key-file"),
        (["-i", "virtual"], "-i virtual: its buses are private"),
        ([str(tmp_path / "none.mcap")], "no such file"),
        ([str(log), "--dbc", str(tmp_path / "none.dbc")], "DBC file not found"),
        (["--window", "0"], "--window"),
    ):
        proc = subprocess.run([*BESS_HIL, "monitor", *args], capture_output=True, text=True,
                              env=ENV, timeout=30)  # fmt: skip
        err = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(err) == 1 and message in err[0], (args, proc.stderr)


# ------------------------------------------------------------------------------ a terminal
pyte = pytest.importorskip("pyte", reason="pyte is not installed (the .[test] extra)")


@pytest.fixture
def channel() -> Iterator[str]:
    """A ZeroMQ proxy of this test's own (a thread of this process) on a short ipc path."""
    from bus_sim.zmqbus import Broker

    directory = tempfile.mkdtemp(prefix="mon-", dir="/tmp")
    try:
        with Broker(f"ipc://{directory}/bus") as broker:
            yield broker.channel
    finally:
        shutil.rmtree(directory, ignore_errors=True)


class Terminal:
    """A process on a pseudo-terminal of ``cols`` x ``rows``, its screen kept by pyte."""

    def __init__(self, argv: list[str], cols: int = 150, rows: int = 40) -> None:
        pytest.importorskip("textual", reason="textual is not installed (.[monitor])")
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        env = dict(ENV, TERM="xterm-256color", COLUMNS=str(cols), LINES=str(rows))
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env,
                                     start_new_session=True)  # fmt: skip
        os.close(slave)
        self.screen = pyte.Screen(cols, rows)
        self.stream = pyte.ByteStream(self.screen)

    def read(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            ready, _, _ = select.select([self.master], [], [], min(left, 0.05))
            if ready:
                try:
                    self.stream.feed(os.read(self.master, 65536))
                except OSError:  # the process closed the terminal
                    return

    def text(self) -> str:
        return "\n".join(line.rstrip() for line in self.screen.display)

    def wait_for(self, pattern: str, seconds: float) -> str:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.read(0.2)
            if re.search(pattern, self.text(), re.M):
                return self.text()
        raise AssertionError(f"{pattern!r} not on the screen:\n{self.text()}")

    def keys(self, text: str) -> None:
        os.write(self.master, text.encode())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        os.close(self.master)


@pytest.mark.wallclock
def test_monitor_on_a_pty_shows_every_nodes_est_with_its_rate(channel, tmp_path):
    """The monitor, then a real-time Case 1 cut (50 ms cycle, 0.3 h: 109 ticks, 5.4 s) on the
    same ZeroMQ proxy: each node's Est at 20 frames a second, every node operational; once
    the run has ended and the window (2 s) rolled over, the rates are 0 (the counts stay);
    s sorts, / filters, p pauses, q quits (exit 0)."""
    term = Terminal([*BESS_HIL, "monitor", "-i", "zmq", "-c", channel, "--window", "2"])
    run = None
    try:
        term.wait_for(r"zmq .* \| 0 frames", 15)
        run = subprocess.Popen(
            [*BESS_HIL, "run", CASE1, "-q", "-o", str(tmp_path / "r.mcap"), "-i", "zmq", "-c",
             channel, "--realtime", "--cycle-ms", "50", "--duration-h", "0.3"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV,
        )  # fmt: skip
        est = r"^ *0x18(\d) +Est \1 +(\d+) +(\d+\.\d+) +\d+ +ok +0 +PowerEstimate="
        term.wait_for(r"NMT: 1 operational, 2 operational, 3 operational, 4 operational", 15)
        end = time.monotonic() + 15
        while True:  # until every Est has a full window (2 s) behind its rate
            term.read(0.3)
            screen = term.text()
            found = [m.groups() for m in re.finditer(est, screen, re.M)]
            rates = {int(n): float(rate) for n, count, rate in found if int(count) >= 50}
            if len(rates) == 4 and all(14 <= r <= 26 for r in rates.values()):
                break
            assert time.monotonic() < end, screen
        print(screen)  # the screen as text (pytest -s shows it)
        assert re.search(r"bus load \d+\.\d+ %", screen)
        # the run ends; a window later every Est's rate is 0 (a rate over the row's whole
        # span would stay near 20, one of a count never forgotten would grow)
        run.wait(15)
        ended = time.monotonic()
        while True:
            term.read(0.3)
            screen = term.text()
            found = [m.groups() for m in re.finditer(est, screen, re.M)]
            rates = {int(n): (int(count), float(rate)) for n, count, rate in found}
            if len(rates) == 4 and all(rate == 0.0 for _, rate in rates.values()):
                break
            assert time.monotonic() < ended + 2.0 + 5, screen  # (the window, then redraws)
        assert all(count >= 109 for count, _ in rates.values()), screen  # (every tick's)
        term.keys("s")  # sort: node
        term.wait_for(r"sort: node", 5)
        term.keys("/")
        term.read(0.3)
        term.keys("Cmd 3\r")
        filtered = term.wait_for(r"filter: Cmd 3", 5)
        assert re.search(r"0x283 +Cmd 3", filtered) and not re.search(r"Est 1 ", filtered)
        term.keys("p")
        term.wait_for(r"paused", 5)
        term.keys("q")
        term.proc.wait(10)
        assert term.proc.returncode == 0
    finally:
        if run is not None and run.poll() is None:
            run.send_signal(signal.SIGINT)
            try:
                run.wait(15)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait(5)
        if run is not None and run.stderr is not None:
            run.stderr.close()
        term.close()
