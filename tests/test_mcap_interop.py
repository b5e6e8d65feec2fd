"""Every kind of .mcap bess-hil writes reads in @mcap/core's indexed reader and in the mcap package.

@mcap/core is the MCAP library Foxglove uses; ``tests/interop/read_counts.mjs`` opens a file with
its ``McapIndexedReader`` (which needs message indexes) and prints the message counts per topic.
The node project is installed from its lockfile (``npm ci --prefix tests/interop``, as ``.ci/run``
does). Without node or the package the tests skip with the reason, except where
``BESS_HIL_REQUIRE_NODE=1`` (CI): there they fail.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import pytest
from childproc import default_sigint
from mcap.reader import SeekingReader
from mcap.writer import CompressionType, IndexType, Writer
from test_mcap_plugin import sample_frames

from bus_sim.cli import main
from bus_sim.mcaplog import McapReader, McapWriter
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

INTEROP = Path(__file__).resolve().parent / "interop"
SCRIPT = INTEROP / "read_counts.mjs"


def _node() -> str:
    """The node executable, or skip (fail under BESS_HIL_REQUIRE_NODE=1) saying what is missing."""
    node = shutil.which("node")
    if node is None:
        reason = "node is not installed (needed for @mcap/core's reader)"
    elif not (INTEROP / "node_modules" / "@mcap" / "core" / "package.json").is_file():
        reason = "@mcap/core is not installed: run 'npm ci --prefix tests/interop'"
    else:
        return node
    if os.environ.get("BESS_HIL_REQUIRE_NODE") == "1":
        pytest.fail(f"BESS_HIL_REQUIRE_NODE=1 but {reason}")
    pytest.skip(reason)


def js_read(path: Path) -> dict:
    """What @mcap/core's McapIndexedReader reads in ``path`` (see read_counts.mjs)."""
    done = subprocess.run(
        [_node(), str(SCRIPT), str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def py_read(path: Path) -> Counter:
    """Message counts per topic through the mcap package's seeking (indexed) reader."""
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes is not None
        counts = Counter(channel.topic for _, channel, _ in reader.iter_messages())
        assert summary.statistics.message_count == sum(counts.values())
    return counts


def check(path: Path, frames: int, frame_messages: int | None = None) -> dict:
    """Both readers agree on every topic's count; the /can topics hold ``frame_messages``
    messages (``frames`` when one frame per message) carrying ``frames`` frames."""
    js = js_read(path)
    py = py_read(path)
    assert js["topics"] == dict(py)
    assert js["messages"] == js["statistics"] == sum(py.values())
    assert js["ordered"] is True
    can_messages = sum(n for topic, n in py.items() if topic.startswith("/can/"))
    assert can_messages == (frames if frame_messages is None else frame_messages)
    assert len(list(McapReader(path))) == frames
    return js


@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> Path:
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 0.5", shipped("case1").read_text())
    scenario = loads_scenario(text, source=str(shipped("case1")))
    path = tmp_path_factory.mktemp("interop") / "run.mcap"
    run_in_loop(scenario, str(path))
    return path


def test_run_log(run_log):
    frames = len(list(McapReader(run_log)))
    js = check(run_log, frames)
    assert "/sim/truth" in js["topics"]  # (/sim/events has no message in a run without faults)
    assert any(t.startswith("/signals/") for t in js["topics"])
    assert {"scenario", "versions", "run", "bess_hil.log"} <= set(js["metadata"])
    assert any(name.startswith("dbc/") for name in js["attachments"])


def test_can_logger_api(tmp_path):
    path = tmp_path / "logger.mcap"
    logger = can.Logger(path)
    for msg in sample_frames():
        logger(msg)
    logger.stop()
    check(path, len(sample_frames()))


def test_compact_form(tmp_path):
    frames = [m for _ in range(100) for m in sample_frames()]
    for i, m in enumerate(frames):
        m.timestamp += i
    path = tmp_path / "compact.mcap"
    with McapWriter(path, frames_per_message=256) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    js = check(path, len(frames), frame_messages=_batches(path))
    assert js["schemas"] == ["bess_hil.CanFrameBatch"]


def _batches(path: Path) -> int:
    with open(path, "rb") as f:
        return SeekingReader(f).get_summary().statistics.message_count


def python(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=120, **kwargs
    )


def test_python_can_logconvert(tmp_path):
    frames = sample_frames()
    with can.BLFWriter(tmp_path / "in.blf") as blf:
        for msg in frames:
            blf.on_message_received(msg)
    done = python("-m", "can.logconvert", str(tmp_path / "in.blf"), str(tmp_path / "out.mcap"))
    assert done.returncode == 0, done.stderr
    check(tmp_path / "out.mcap", len(frames))


def test_python_can_logger_module(tmp_path):
    # python -m can.logger on a virtual bus: a frame sent from the same process is logged. The
    # sending thread waits on conditions, not on sleeps: the logger's main thread waiting in
    # its bus's recv (its bus is on the channel), then its queue empty with the main thread back
    # in recv (every frame taken and written); then Ctrl-C.
    path = tmp_path / "cli.mcap"
    script = (
        "import sys, threading, can, can.logger, _thread\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from can.interfaces import virtual\n"
        "from waiting import blocked_in, wait_until\n"
        "main = threading.main_thread().ident\n"
        "def send():\n"
        "    wait_until(lambda: blocked_in(main, '_recv_internal'), 'the logger in recv', 60)\n"
        "    with can.Bus(interface='virtual', channel='vc0') as bus:\n"
        "        for i in range(20): bus.send(can.Message(arbitration_id=0x100 + i, data=[i]))\n"
        "        queues = list(virtual.channels['vc0'])\n"
        "        wait_until(lambda: all(q.empty() for q in queues)\n"
        "                   and blocked_in(main, '_recv_internal'), 'all 20 taken', 60)\n"
        "    _thread.interrupt_main()\n"
        "threading.Thread(target=send, daemon=True).start()\n"
        f"sys.argv = ['can.logger', '-i', 'virtual', '-c', 'vc0', '-f', {str(path)!r}]\n"
        "can.logger.main()\n"
    )
    done = python("-c", script, preexec_fn=default_sigint)
    assert path.is_file(), done.stderr
    check(path, 20)


@pytest.mark.parametrize("compact", [False, True])
def test_export(run_log, tmp_path, compact):
    out = tmp_path / "export.mcap"
    assert main(["export", str(run_log), str(out), *(["--compact"] if compact else [])]) == 0
    frames = len(list(McapReader(run_log)))
    js = check(out, frames, frame_messages=_batches(out) if compact else None)
    assert all(topic.startswith("/can/") for topic in js["topics"])


def test_a_file_without_message_indexes_is_refused_by_the_indexed_reader(tmp_path):
    """The test above can fail: what the issue saw (chunk indexes, no message indexes)."""
    path = tmp_path / "noindex.mcap"
    with open(path, "wb") as f:
        writer = Writer(
            f,
            compression=CompressionType.ZSTD,
            index_types=IndexType.CHUNK | IndexType.METADATA | IndexType.ATTACHMENT,
        )
        writer.start()
        channel = writer.register_channel("/can/can0", "json", 0)
        for i in range(10):
            writer.add_message(channel, 1_000 + i, b"{}", 1_000 + i)
        writer.finish()
    done = subprocess.run(
        [_node(), str(SCRIPT), str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 1
    assert "message index" in done.stderr
