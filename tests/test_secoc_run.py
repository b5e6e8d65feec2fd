"""SecOC in runs on the simulated bus: attacks dropped by reason, 0 forged frames accepted,
Case 1 within the paper's bounds with security on, security off unchanged, log records."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bus_sim.analysis.outcome import evaluate_log
from bus_sim.logs.log_trace import load_run
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.errors import ScenarioError
from hil_scenarios.loader import load_scenario, loads_scenario

ROOT = Path(__file__).resolve().parents[1]
ATTACK = ROOT / "hil_scenarios" / "case1_attack.toml"


def _attack(profile: str, hours: float, count: int):
    text = ATTACK.read_text()
    text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", text)
    text = re.sub(r'(?m)^profile = "classic"', f'profile = "{profile}"', text)
    text = re.sub(r"(?m)^count = 2$", f"count = {count}", text)
    return loads_scenario(text, source=str(ATTACK), base_dir=ATTACK.parent)


@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_no_forged_replayed_or_spoofed_frame_accepted(profile, tmp_path):
    sc = _attack(profile, 0.5, 50)
    run = run_simbus(sc, str(tmp_path / "a.mcap"))
    sec = run.result.security
    assert sec["attack_frames_total"] >= 10_000
    assert sec["forged_accepted"] == 0
    drops = sec["drops"]
    assert drops["bad_mac"] > 0 and drops["stale_freshness"] > 0
    # every attack frame was refused by every party that checked it, by reason
    assert sum(drops.values()) >= sec["attack_frames_total"]
    # the genuine traffic got through: the nodes answered every tick
    assert run.result.timeouts == 0
    info = load_run(str(tmp_path / "a.mcap"))
    assert info.frame_counts["Cmd"] == 4 * sc.timing.n_ticks + 4


def test_case1_attack_within_bounds_and_log_records_key_ids(tmp_path):
    assert load_scenario(ATTACK).security.profile == "classic"
    sc = _attack("classic", 4.5, 2)  # past the settled window (3.55 h): the bounds apply
    log = str(tmp_path / "a.mcap")
    run = run_simbus(sc, log)
    assert run.result.security["forged_accepted"] == 0
    outcome = evaluate_log(log, run)
    checks = outcome.metrics.checks
    # every steady-state bound was computed (4.5 h is past the settled window) and holds
    for name in ("funnel held", "power estimate error", "SoC estimate error"):
        assert checks[name] is True, (name, outcome.verdict())
    assert outcome.metrics.err_soc <= outcome.metrics.bound_soc
    assert outcome.ok and outcome.coverage_line() == "metrics over all 4 nodes", outcome.verdict()
    assert "nodes' own state" in outcome.source
    raw = Path(log).read_bytes()
    assert b"simulation-only" in raw and b"key_ids" in raw and b"link.1:" in raw


def test_security_off_attacks_are_accepted(tmp_path):
    """The same attacks without SecOC: the forged frames carry a valid CRC and counter and
    cross unchecked (the table's 'off' rows)."""
    sc = _attack("off", 0.2, 1)
    run = run_simbus(sc, str(tmp_path / "a.mcap"))
    assert run.result.security["forged_accepted"] > 0


def test_security_profile_is_checked():
    with pytest.raises(ScenarioError, match=r"security.profile"):
        loads_scenario(ATTACK.read_text().replace('profile = "classic"', 'profile = "tls"'))


def test_key_file_run_records_key_ids_and_a_new_epoch(tmp_path):
    from dbc.secoc.keys import all_keys, write_key_file

    sc = _attack("classic", 0.1, 1)
    keys = write_key_file(tmp_path / "keys", all_keys(sc.node_ids))
    for epoch in (1, 2):
        log = tmp_path / f"k{epoch}.mcap"
        run = run_simbus(sc, str(log), key_file=str(keys))
        assert run.result.security["forged_accepted"] == 0
        raw = log.read_bytes()
        assert b'"source": "file"' in raw and b"simulation-only" not in raw
        assert f'"epoch": {epoch},'.encode() in raw
        assert keys.read_text().split()[-1].encode() not in raw  # no key in the log


def test_key_file_errors_are_one_line(tmp_path):
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "run", str(ATTACK), "-q", "-o",
         str(tmp_path / "x.mcap"), "--key-file", str(tmp_path / "missing")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "no such key file" in out.stderr
