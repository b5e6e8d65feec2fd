"""python-can's own bus options (can.cli) on every bess-hil command that opens a bus."""

from __future__ import annotations

import argparse

import can
import pytest

from bus_sim.cli import build_parser, main
from bus_sim.cli.busopts import bus_cli_args, bus_config, open_bus_from_args
from hil_scenarios import shipped

SCENARIO = str(shipped("case1"))
#: The first arguments of each command that opens a bus.
COMMANDS = {
    "run": ["run", SCENARIO],
    "node": ["node", SCENARIO, "--node-id", "1"],
    "sim": ["sim", SCENARIO],
    "replay": ["replay", "x.mcap"],
}
FD_TIMING = (
    "f_clock=80000000 nom_brp=1 nom_tseg1=119 nom_tseg2=40 nom_sjw=40 "
    "data_brp=1 data_tseg1=29 data_tseg2=10 data_sjw=10"
).split()


def parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_python_can_option_is_parsed(command, capsys):
    args = parse(
        *COMMANDS[command],
        *("-i", "virtual", "-c", "vbus", "-b", "500000", "--fd", "--data-bitrate", "2000000"),
        *("--filter", "181:7FF", "200~7F0", "--bus-kwargs", "receive_own_messages=True"),
        *("--timing", *FD_TIMING),
    )
    config = bus_config(args)
    assert config["interface"] == "virtual" and config["channel"] == "vbus"
    assert config["bitrate"] == 500_000 and config["fd"] is True
    assert config["data_bitrate"] == 2_000_000
    assert config["can_filters"] == [
        {"can_id": 0x181, "can_mask": 0x7FF},
        {"can_id": 0x200 | 0x20000000, "can_mask": 0x7F0 & 0x20000000},
    ]
    assert isinstance(config["timing"], can.BitTimingFd)
    assert config["timing"].nom_bitrate == 500_000 and config["timing"].data_bitrate == 2_000_000
    assert config["receive_own_messages"] is True
    assert capsys.readouterr().out == ""  # python-can's tools echo filters and timing; we do not


def test_classic_timing_and_the_defaults():
    args = parse("node", SCENARIO, "--node-id", "1", "--timing",
                 *"f_clock=8000000 brp=1 tseg1=5 tseg2=2 sjw=1 nof_samples=1".split())  # fmt: skip
    assert bus_config(args) == {"timing": can.BitTiming(8_000_000, 1, 5, 2, 1, 1, strict=False)}
    # run: no -i means the mode picks (simbus in lockstep, virtual / remote otherwise)
    assert bus_config(parse("run", SCENARIO)) == {}
    assert bus_config(parse("replay", "x.mcap")) == {"interface": "virtual"}
    assert bus_config(parse("sim", SCENARIO)) == {}  # python-can's configuration decides


def test_filter_reaches_the_bus():
    args = parse("node", SCENARIO, "--node-id", "1", "-i", "virtual", "-c", "busopts-filter",
                 "--filter", "181:7FF", "--bus-kwargs", "receive_own_messages=True")  # fmt: skip
    bus = open_bus_from_args(args)
    try:
        assert bus.filters == [{"can_id": 0x181, "can_mask": 0x7FF}]
        bus.send(can.Message(arbitration_id=0x182, data=b"\x00", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x181  # 0x182 filtered out
    finally:
        bus.shutdown()


def test_node_process_options_give_the_config_back():
    args = parse(
        *COMMANDS["run"],
        *("-i", "remote", "-c", "ws://127.0.0.1:1/", "-b", "250000", "--fd"),
        *("--data-bitrate", "1000000", "--filter", "181:7FF", "200~7F0"),
        *("--timing", *FD_TIMING, "--bus-kwargs", "app_name=bess", "serial=12"),
    )
    config = bus_config(args)
    back = bus_config(parse("node", SCENARIO, "--node-id", "1", *bus_cli_args(config)))
    assert back == config


def test_run_takes_bus_options_to_every_bus(tmp_path, capsys, monkeypatch):
    seen: list[dict] = []
    real = can.Bus

    def recording_bus(*a, **kw):
        seen.append(kw)
        return real(*a, **kw)

    monkeypatch.setattr(can, "Bus", recording_bus)
    text = shipped("case1").read_text().replace("duration_h = 10.0", "duration_h = 0.01")
    (tmp_path / "s.toml").write_text(text)
    rc = main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / "s.mcap"), "-q",
               "-i", "virtual", "--data-bitrate", "2000000", "--fd"])  # fmt: skip
    capsys.readouterr()
    assert rc == 0
    assert len(seen) == 5  # the simulator's and four nodes' buses
    assert all(kw["data_bitrate"] == 2_000_000 and kw["fd"] is True for kw in seen)


@pytest.mark.parametrize(
    "options, needle",
    [
        (["--filter", "zz:7FF"], "--filter"),
        (["--filter", "181"], "--filter"),
        (["--data-bitrate", "fast"], "--data-bitrate"),
        (["--timing", "f_clock=8000000", "brp=1"], "--timing"),
        (["--timing", "f_clock"], "--timing"),
        (["--bus-kwargs", "no value"], "--bus-kwargs"),
        (["-b", "1e6x"], "--bitrate"),
    ],
)
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_bad_bus_option_is_one_line_exit_2(command, options, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*COMMANDS[command], *options])
    captured = capsys.readouterr()
    assert exc.value.code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and needle in lines[0], captured.err
    assert "Traceback" not in captured.err and captured.out == ""


def test_bus_that_cannot_open_is_one_line(capsys):
    rc = main(["node", SCENARIO, "--node-id", "1", "-i", "nosuchbus", "-c", "x"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nosuchbus" in err[0] and "known:" in err[0]
