"""``bess-hil dbc``: the bus load in the frames of the scenario's SecOC profile, and
``--profile`` combined with ``--nodes``, ``--bitrate`` and SCENARIO (never ignored)."""

from __future__ import annotations

import random

import pytest

from bus_sim import busload
from bus_sim.cli import main
from hil_scenarios import shipped

CASE1 = str(shipped("case1"))
ATTACK = str(shipped("case1_attack"))  # [security] profile = "classic"


@pytest.fixture
def fd_scenario(tmp_path):
    path = tmp_path / "case1_fd.toml"
    text = shipped("case1_attack").read_text(encoding="utf-8")
    path.write_text(text.replace('profile = "classic"', 'profile = "fd"', 1), encoding="utf-8")
    return str(path)


def _load_at(out: str, kbit: int) -> float:
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0] == f"{kbit:g}" and parts[1] == "kbit/s":
            return float(parts[2].rstrip("%"))
    raise AssertionError(f"no {kbit} kbit/s row in\n{out}")


def _dbc(capsys, *argv: str) -> str:
    assert main(["dbc", *argv]) == 0
    return capsys.readouterr().out


def test_fd_scenario_load_counts_can_fd_frames(capsys, fd_scenario):
    plain = _load_at(_dbc(capsys, CASE1, "--bitrate", "500000"), 500)
    out = _dbc(capsys, fd_scenario, "--bitrate", "500000")
    assert "SecOC profile fd ([security])" in out
    assert "CAN FD: nominal + data phase" in out
    fd = _load_at(out, 500)
    assert fd != plain
    # 24-byte FD frames: 34 nominal bits at 500 kbit/s + 278 data-phase bits at 2 Mbit/s each
    report = busload.node_load([1, 2, 3, 4], (500_000,), profile="fd")
    assert fd == pytest.approx(report.loads[500_000] * 100, abs=0.05)


def test_classic_scenario_load_names_its_profile(capsys):
    out = _dbc(capsys, ATTACK)
    assert "SecOC profile classic ([security])" in out
    assert "x 135 bits" in out  # 8-byte classic frames, as the plain layout


@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_profile_with_nodes_and_bitrate_gives_the_load(capsys, profile):
    out = _dbc(capsys, "--profile", profile, "--nodes", "4", "--bitrate", "250000")
    assert f"SecOC profile {profile}" in out  # the layout table
    assert "Bus load of nodes 1..4" in out
    assert f"SecOC profile {profile} (--profile)" in out
    rows = [line.split()[0] for line in out.splitlines() if line.strip().endswith("%")]
    assert rows == ["250"]  # only the --bitrate asked for
    expected = busload.node_load(range(1, 5), (250_000,), profile=profile).loads[250_000]
    assert _load_at(out, 250) == pytest.approx(expected * 100, abs=0.05)


def test_profile_overrides_the_scenarios_for_the_load(capsys, fd_scenario):
    out = _dbc(capsys, "--profile", "classic", fd_scenario)
    assert "SecOC profile classic (--profile; the scenario's: fd)" in out
    assert "CAN FD" not in out.split("Bus load of")[1]
    out = _dbc(capsys, "--profile", "off", fd_scenario)
    assert "SecOC profile off (--profile; the scenario's: fd)" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--profile", "fd", "--bitrate", "500000"], "need a SCENARIO or --nodes"),
        (["--profile", "classic", "--tick-ms", "50"], "need a SCENARIO or --nodes"),
        (["--profile", "fd", "--nodes", "4", CASE1], "not both"),
        (["--profile", "fd", "--write", "x.dbc", "--nodes", "4"], "--write takes no"),
        (["--write", "x.dbc", "--bitrate", "0"], "--write takes no"),
    ],
)
def test_profile_combinations_that_cannot_apply_are_refused(tmp_path, capsys, argv, needle):
    argv = [str(tmp_path / a) if a == "x.dbc" else a for a in argv]
    assert main(["dbc", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bess-hil: error: "), err
    assert needle in err
    assert not (tmp_path / "x.dbc").exists()


def test_fd_worst_case_bounds_the_simulated_bus():
    """The planning bound is never below the wire time the simulated bus gives a real frame."""
    from bus_sim.simbus.bitcount import fd_bits

    rng = random.Random(7)
    for length in (8, 24, 64):
        nominal, data = busload.fd_frame_bits(length)
        for _ in range(500):
            payload = bytes(
                rng.choice((0, 0xFF, 0x0F, 0xAA, rng.randrange(256))) for _ in range(length)
            )
            a, b = fd_bits(rng.randrange(0x800), False, True, False, payload)
            assert a / 500e3 + b / 2e6 <= nominal / 500e3 + data / 2e6


def test_run_summary_load_uses_the_scenarios_profile():
    from types import SimpleNamespace

    fd = SimpleNamespace(node_ids=[1, 2, 3, 4], security=SimpleNamespace(profile="fd"))
    plain = SimpleNamespace(node_ids=[1, 2, 3, 4], security=SimpleNamespace(profile="off"))
    assert busload.scenario_load(fd).loads != busload.scenario_load(plain).loads
