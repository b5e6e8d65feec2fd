"""The fixed default channel: byte-identical default runs, private buses per run, BLF/ASC 1..N."""

from __future__ import annotations

import threading

import can
from scenario_files import shortened

from bus_sim.cli import main
from bus_sim.mcaplog import McapWriter
from bus_sim.runners import run_in_loop
from bus_sim.runners.channels import DEFAULT_CHANNEL, run_channels
from hil_scenarios.loader import load_scenario


def short_case1(tmp_path, hours: float = 0.25):
    """Case 1 cut to ``hours``."""
    return shortened("case1", tmp_path, hours, "case1_short")


def test_two_default_runs_write_identical_bytes(tmp_path, capsys):
    scenario = short_case1(tmp_path)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert main(["run", str(scenario), "-o", str(a), "-q"]) == 0
    assert main(["run", str(scenario), "-o", str(b), "-q"]) == 0
    capsys.readouterr()
    assert a.read_bytes() == b.read_bytes()
    channels = {m.channel for m in can.LogReader(str(a))}
    assert channels == {DEFAULT_CHANNEL}


def test_runs_in_two_threads_at_once_do_not_share_a_bus(tmp_path):
    """Same scenario twice at once in one process: each log equals a run made alone (a shared
    bus would double every frame each node sees and the lockstep replies)."""
    scenario = load_scenario(short_case1(tmp_path, 0.1))
    alone = tmp_path / "alone.mcap"
    run_in_loop(scenario, str(alone))
    paths = [tmp_path / "t0.mcap", tmp_path / "t1.mcap"]
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def worker(path):
        try:
            start.wait()
            run_in_loop(scenario, str(path))
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(p,)) for p in paths]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for path in paths:
        assert path.read_bytes() == alone.read_bytes()


def test_logged_and_transport_channel():
    logged, transport = run_channels("virtual", None)
    assert logged == "bess0" and transport != logged
    assert run_channels("virtual", None)[1] != transport  # a fresh private bus per run
    assert run_channels("socketcan", None) == ("can0", "can0")
    assert run_channels("virtual", "mine") == ("mine", "mine")
    assert can.util.channel2int(DEFAULT_CHANNEL) == 0 and len(DEFAULT_CHANNEL) <= 15


def _log_with_channels(path, names):
    with McapWriter(str(path)) as w:
        for k, name in enumerate(names):
            w.on_message_received(
                can.Message(
                    timestamp=k * 0.01, arbitration_id=0x100 + k, data=b"\x01", channel=name
                )
            )


def test_blf_and_asc_exports_number_channels_one_to_n(tmp_path, capsys):
    src = tmp_path / "multi.mcap"
    names = ["bess-hil-9c117834", "can1", "vcan7", "bess-hil-9c117834", "can1"]
    _log_with_channels(src, names)
    for suffix in (".blf", ".asc"):
        out = tmp_path / f"multi{suffix}"
        assert main(["export", str(src), str(out)]) == 0
        back = [m.channel for m in can.LogReader(str(out))]
        # can1 keeps python-can's 1 (file channel 2); the others fill 0 and 2 in order
        assert back == [0, 1, 2, 0, 1], (suffix, back)
        err = capsys.readouterr().err
        kind = suffix[1:].upper()
        assert f"channel 'bess-hil-9c117834' is {kind} channel 1" in err
        assert f"channel 'vcan7' is {kind} channel 3" in err


def test_run_log_exports_as_channel_one(tmp_path, capsys):
    scenario = short_case1(tmp_path, 0.02)
    log = tmp_path / "r.mcap"
    assert main(["run", str(scenario), "-o", str(log), "-q"]) == 0
    for suffix in (".blf", ".asc"):
        out = tmp_path / f"r{suffix}"
        assert main(["export", str(log), str(out)]) == 0
        assert {m.channel for m in can.LogReader(str(out))} == {0}  # file channel 1
    rows = [
        line.split() for line in (tmp_path / "r.asc").read_text().splitlines() if " Rx " in line
    ]
    assert rows and {row[1] for row in rows} == {"1"}
    assert "is ASC channel" not in capsys.readouterr().err  # bess0 is python-can's 0 already


# Two whole runs of Case 1 write the same bytes: tests/test_run_cli.py (the main job).
