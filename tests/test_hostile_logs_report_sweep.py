"""``bess-hil report`` of a cut event-triggered log runs its periodic twin to the log's horizon,
and ``bess-hil sweep --scheduler`` with an address no Dask scheduler answers fails fast.

Before: the twin ran the embedded scenario's full ``timing.duration_h`` (3,601 ticks beside a
0.5 h log of 181, 13 s instead of 2 s); ``--scheduler bogus`` printed its error and then hung
20 s at exit (the half-made Dask client closing itself) with a traceback, and a refused port
took Dask's 10 s connect timeout.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading

import pytest
from waiting import DEADLINE_S

from bus_sim.cli import main
from hil_scenarios import shipped

# -- defect 3: the periodic twin of an event-triggered log ----------------------------------------


@pytest.fixture(scope="module")
def event_log(tmp_path_factory):
    """Case 1 with event-triggered Est, cut to 0.5 h (181 ticks)."""
    path = tmp_path_factory.mktemp("event") / "event.mcap"
    scenario = shipped("case1").with_name("case1_event.toml")
    assert main(["run", str(scenario), "--duration-h", "0.5", "-o", str(path)]) == 0
    return path


def _traces(path):
    from bus_sim.cli.report_cmd import _from_log

    _, traces, notes, _ = _from_log(str(path), "fixed")
    event = next(v for k, v in traces.items() if k.endswith(", event"))
    periodic = next(v for k, v in traces.items() if k.endswith(", periodic"))
    return event, periodic


def test_the_periodic_twin_of_a_cut_event_log_has_as_many_ticks(event_log):
    event, periodic = _traces(event_log)
    assert event.t.size == 181
    assert periodic.t.size == event.t.size  # before: 3601, the file's 10 h
    assert float(periodic.t[-1]) == pytest.approx(float(event.t[-1]))


def _small_chunks(src, dst) -> None:
    """``src`` rewritten record by record in 4 kB chunks (metadata and attachments first), so
    that a cut keeps the chunks before it, as a killed run's log does."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        atts = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
        msgs = list(reader.iter_messages())
    with open(dst, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start(profile="", library="crafted")
        sids = {
            k: w.register_schema(v.name, v.encoding, v.data) for k, v in summary.schemas.items()
        }
        cids = {k: w.register_channel(c.topic, c.message_encoding, sids.get(c.schema_id, 0))
                for k, c in summary.channels.items()}  # fmt: skip
        for name, media, data in atts:
            w.add_attachment(create_time=0, log_time=0, name=name, media_type=media, data=data)
        for name, fields in meta:
            w.add_metadata(name, fields)
        for _, channel, m in msgs:
            w.add_message(cids[channel.id], m.log_time, m.data, m.publish_time)
        w.finish()


def test_the_periodic_twin_of_a_killed_event_log_ends_at_its_last_tick(event_log, tmp_path):
    chunked = tmp_path / "chunked.mcap"
    _small_chunks(event_log, chunked)
    data = chunked.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])  # a run killed at about 60 %
    event, periodic = _traces(cut)
    assert 2 <= event.t.size < 181
    assert periodic.t.size == event.t.size
    assert float(periodic.t[-1]) == pytest.approx(float(event.t[-1]))


# -- defect 6: --scheduler that is not a Dask scheduler ------------------------------------------------


def _sweep(tmp_path, address: str) -> subprocess.CompletedProcess:
    spec = shipped("case1").parent / "campaigns" / "case1_stability.toml"
    return subprocess.run(
        [sys.executable, "-m", "bus_sim", "sweep", str(spec), "-o", str(tmp_path / "t.csv"),
         "--points", "1", "-q", "--scheduler", address],
        capture_output=True, text=True, timeout=15,  # before: 21 s for "bogus"
    )  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("address", "says"),
    [
        ("bogus", "missing port number"),
        ("tcp://127.0.0.1", "missing port number"),
        ("tcp://:8786", "no host"),
        ("foo://x:1", "unknown transport foo://"),
        ("refused", "Connection refused"),
    ],
)
def test_a_scheduler_address_that_answers_no_dask_fails_fast_in_one_line(tmp_path, address, says):
    pytest.importorskip("distributed")
    if address == "refused":
        address = f"tcp://127.0.0.1:{_free_port()}"
    done = _sweep(tmp_path, address)
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("bess-hil: error: --scheduler")]
    assert len(errors) == 1 and says in errors[0], done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr


def test_a_server_that_is_no_dask_scheduler_fails_fast_in_one_line(tmp_path):
    pytest.importorskip("distributed")
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    server.settimeout(0.2)
    stop = threading.Event()

    def serve() -> None:  # answers every connection as a web server would
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                continue
            with conn:
                conn.sendall(b"HTTP/1.0 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 4)

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        done = _sweep(tmp_path, f"tcp://127.0.0.1:{server.getsockname()[1]}")
    finally:
        stop.set()
        thread.join(DEADLINE_S)
        server.close()
    assert done.returncode == 2, done.stderr
    assert "is a Dask scheduler listening there?" in done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr
