"""Bus load: bits per frame by hand, canbusload's counting, a 12-node run, the CLI."""

from __future__ import annotations

import random
from pathlib import Path
from types import SimpleNamespace

import pytest

from bus_sim import busload
from bus_sim.busload import (
    BusLoadError,
    exact_frame_bits,
    frame_bit_sequence,
    frame_bits,
    measured_load,
    mix_load,
    node_load,
    scenario_load,
    stuffed_bit_count,
)
from bus_sim.cli import main
from dbc.codec import get_codec
from dbc.errors import BessHilError

CASE4 = Path(__file__).resolve().parents[1] / "hil_scenarios" / "case4.toml"


def test_standard_8_byte_frame_at_500k_by_hand():
    # Unstuffed: SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 64 + CRC 15
    #   + CRC delimiter 1 + ACK 1 + ACK delimiter 1 + EOF 7 + interframe space 3 = 111 bits.
    # Stuffing applies to SOF..CRC = 1 + 11 + 3 + 4 + 64 + 15 = 98 bits; worst case one stuff
    # bit after the first 5 and then after every 4: (98 - 1) // 4 = 24. Total 111 + 24 = 135.
    assert frame_bits(8, stuffing="none") == 111
    assert frame_bits(8) == 135
    # at 500 kbit/s one such frame takes 135 / 500000 s = 270 us;
    # 1000 of them per second use 135000 / 500000 = 27 % of the bus
    assert frame_bits(8) / 500_000 == pytest.approx(270e-6)
    assert busload.load_fraction(1000 * frame_bits(8), 500_000) == pytest.approx(0.27)


def test_other_counting_modes():
    # canbusload's default (Tindell) estimate: (269 + 48 * 8) // 5 = 653 // 5 = 130
    assert frame_bits(8, stuffing="canbusload") == 130
    # extended id: 67 + 64 = 131 unstuffed, (54 + 64 - 1) // 4 = 29 stuff bits -> 160
    assert frame_bits(8, extended=True, stuffing="none") == 131
    assert frame_bits(8, extended=True) == 160
    assert frame_bits(8, extended=True, stuffing="canbusload") == (389 + 384) // 5 == 154
    assert frame_bits(0) == 47 + (34 - 1) // 4 == 55


def test_exact_count_of_an_all_zero_frame_by_hand():
    # id 0, DLC 0: SOF..DLC are 19 dominant bits; the CRC-15 of all-zero bits (init 0) is 0,
    # so 34 zeros in a row. A stuff bit follows every 5 equal bits and starts a new run:
    # 34 // 5 = 6 stuff bits. 47 + 6 = 53.
    assert exact_frame_bits(0x000, b"") == 53


def test_can_crc15_check_value():
    bits = []
    for byte in b"123456789":
        bits.extend((byte >> k) & 1 for k in range(7, -1, -1))
    assert busload._crc15(bits) == 0x059E  # CRC-15/CAN check value


def _stuff(bits):
    """Independent reference: build the stuffed stream bit by bit."""
    out = []
    for bit in bits:
        out.append(bit)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - bit)
    return out


def test_exact_count_agrees_with_an_explicit_stuffed_stream():
    rng = random.Random(1)
    for _ in range(2000):
        n = rng.randint(0, 8)
        data = bytes(rng.choice((0x00, 0xFF, rng.randrange(256))) for _ in range(n))
        ext = rng.random() < 0.3
        fid = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        bits = frame_bit_sequence(fid, data, ext)
        assert len(bits) == busload.stuffable_bits(n, ext)
        stuffed = _stuff(bits)
        # no six equal bits on the wire
        assert not any(len(set(stuffed[i : i + 6])) == 1 for i in range(len(stuffed) - 5))
        assert stuffed_bit_count(bits) == len(stuffed) - len(bits)
        total = exact_frame_bits(fid, data, ext)
        assert frame_bits(n, ext, "none") <= total <= frame_bits(n, ext, "worst")


def test_our_frames_stay_within_the_worst_case():
    codec = get_codec()
    for node in (1, 2, 127):
        msg = codec.encode("Est", node, {"PowerEstimate": 0.0, "SocEstimate": None}, 3)
        assert 111 <= busload.message_bits(msg) <= 135


def test_twelve_node_scenario_at_the_dbc_cycle_times():
    scenario = SimpleNamespace(node_ids=list(range(1, 13)), security=SimpleNamespace(profile="off"))
    report = scenario_load(scenario)
    # per 100 ms: 1 Sync + 12 x (Est + Meas + Cmd) = 37 frames -> 370 frames/s x 135 bits,
    # plus per second 12 Diag (8 bytes, 135 bits) and 12 heartbeats (CiA 301, 1 byte:
    # 47 + 8 bits and (34 + 8 - 1) // 4 = 10 stuff bits = 65 bits)
    # = 394 frames/s, 382 x 135 + 12 x 65 = 52350 bit/s
    assert frame_bits(1) == 65
    assert report.frames_per_s == pytest.approx(394)
    assert report.bits_per_s == pytest.approx(52_350)
    assert report.loads == pytest.approx(
        {125_000: 0.4188, 250_000: 0.2094, 500_000: 0.1047, 1_000_000: 0.05235}
    )
    by_kind = {t.name: t for t in report.traffic}
    assert (by_kind["Diag"].bits_per_frame, by_kind["Heartbeat"].bits_per_frame) == (135, 65)
    assert report.over() == []


def test_full_bus_of_127_nodes_warns():
    report = node_load(range(1, 128))
    # ((1 + 3 * 127) * 10 + 127) x 135 (Diag) + 127 x 65 (Heartbeat) = 541100 bit/s
    assert report.bits_per_s == pytest.approx(541_100)
    assert report.over(0.70) == [125_000, 250_000, 500_000]


def test_tick_period_override():
    report = node_load([1, 2], bitrates=(500_000,), tick_period_s=1.0)
    # 1 s ticks: (1 + 2 * 3) frames/s + 2 Diag/s + 2 heartbeats/s = 11 frames/s
    assert report.frames_per_s == pytest.approx(11)


def test_mix_and_measured_load():
    assert mix_load({"Sync": 10, "Est": 120}, 500_000) == pytest.approx(130 * 135 / 500_000)
    codec = get_codec()
    frames = [codec.encode("Meas", n, {"SoC": 0.5, "Load": 0.05}, 0) for n in range(1, 11)]
    exact = sum(busload.message_bits(m) for m in frames)
    assert measured_load(frames, 0.1, 250_000) == pytest.approx(exact / 0.1 / 250_000)


def test_bad_inputs_raise_our_error():
    for call in (
        lambda: frame_bits(9),
        lambda: frame_bits(8, stuffing="some"),
        lambda: busload.load_fraction(1, 0),
        lambda: node_load([]),
        lambda: node_load([0, 1]),
        lambda: node_load([1], tick_period_s=0),
        lambda: mix_load({"Status": 1}, 500_000),
        lambda: exact_frame_bits(0x800, b""),
    ):
        with pytest.raises(BusLoadError) as err:
            call()
        assert isinstance(err.value, BessHilError)


# ---------------------------------------------------------------------- CLI
def test_cli_prints_the_message_table(capsys):
    assert main(["dbc"]) == 0
    out = capsys.readouterr().out
    for needle in ("0x080", "0x181..0x1FF", "0x381..0x3FF", "0x701..0x77F", "PowerEstimate"):
        assert needle in out
    assert "1e-05" in out and "[-5, 5.48574]" in out and "SNA = raw 0xFFFFF" in out
    # one row per message kind, not one per DBC message
    rows = [line for line in out.splitlines() if line.startswith("0x")]
    assert len(rows) == 10  # NMT, the eight kinds of the codec (Sense, Soc too), RunEnd
    assert rows[0].split()[:4] == ["0x000", "Nmt", "Nmt", "2"]
    assert "129 ResetNode" in out and "0 AllNodes" in out
    diag = next(r for r in rows if " Diag " in r).split()
    assert diag[:5] == ["0x381..0x3FF", "Diag", "Diag_1..Diag_127", "8", "1000"]
    beat = next(r for r in rows if " Heartbeat " in r).split()
    assert beat[:7] == [
        "0x701..0x77F",
        "Heartbeat",
        "Heartbeat_1..Heartbeat_127",
        "1",
        "1000",
        "ms",
        "Node",
    ]
    assert "0 Idle, 1 Discharge, 2 Charge, 3 Fault" in out


def test_cli_load_and_warning(capsys):
    assert main(["dbc", "--nodes", "12"]) == 0
    captured = capsys.readouterr()
    assert "52350 bit/s" in captured.out and "10.5%" in captured.out
    assert "Diag        12 x   1.000 frames/s x 135 bits" in captured.out
    assert "Heartbeat   12 x   1.000 frames/s x 65 bits" in captured.out
    assert captured.err == ""
    assert main(["dbc", "--nodes", "127", "--bitrate", "125000"]) == 0
    captured = capsys.readouterr()
    assert "warning: bus load 432.9% at 125 kbit/s exceeds 70%" in captured.err


@pytest.mark.parametrize(
    "argv",
    [
        ["dbc", "--bitrate", "0"],
        ["dbc", "--bitrate", "500000"],
        ["dbc", "--nodes", "128"],
        ["dbc", "--nodes", "2", "--tick-ms", "-1"],
        ["dbc", "/no/such/scenario.toml"],
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bess-hil: error: ")


def test_cli_with_a_scenario_file(tmp_path, capsys):
    nodes = "\n".join(
        f"[[nodes]]\nid = {i}\nsoc0 = {0.5 + 0.02 * i:.2f}\nload = 0.05\n" for i in range(1, 13)
    )
    path = tmp_path / "twelve.toml"
    path.write_text(
        f'name = "twelve"\n[timing]\nduration_h = 1.0\nperiod_s = 10.0\nbitrate = 250000\n'
        f'[graph]\nkind = "ring"\n{nodes}'
    )
    assert main(["dbc", str(path)]) == 0
    out = capsys.readouterr().out
    assert "scenario 'twelve' (12 nodes" in out
    assert "20.9%  (scenario bitrate)" in out


@pytest.mark.skipif(not CASE4.exists(), reason="hil_scenarios/case4.toml not shipped yet")
def test_cli_with_case4(capsys):
    assert main(["dbc", str(CASE4)]) == 0
    out = capsys.readouterr().out
    assert "Bus load of scenario" in out and "kbit/s" in out
