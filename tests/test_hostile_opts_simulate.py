"""``bess-hil simulate`` says what it leaves out: the reference runner has no bus, so of the
faults it models node_loss only; every other kind is one warning line on stderr naming the
kind and the scenario's entries, and the run goes on (exit 0)."""

from __future__ import annotations

import pytest

from bus_sim.cli import main
from hil_scenarios import shipped

ROWS = {
    "frame_loss": 'kind = "frame_loss"\nt_start_h = 0.1\nrate = 0.02\nseed = 1',
    "delay": 'kind = "delay"\nt_start_h = 0.1\nt_end_h = 0.2\nticks = 2\njitter = 1',
    "corrupt": 'kind = "corrupt"\nt_start_h = 0.1\nt_end_h = 0.2\nrate = 0.05\nseed = 4',
    "bad_crc": 'kind = "bad_crc"\nnode = 4\nt_start_h = 0.1\nt_end_h = 0.2\nrate = 0.2',
    "babble": 'kind = "babble"\nnode = 1\nt_start_h = 0.1\nt_end_h = 0.15\nid = 0x181',
    "spoof": 'kind = "spoof"\nnode = 2\nas_node = 3\nt_start_h = 0.1\nt_end_h = 0.2',
    "wire_error": 'kind = "wire_error"\nt_start_h = 0.0\nrate = 0.05\nseed = 3',
    "forge": 'kind = "forge"\nnode = 2\nt_start_h = 0.1\nmessages = ["Est"]',
    "replay": 'kind = "replay"\nt_start_h = 0.1\nmessages = ["Est"]\nticks_back = 3',
    "compromised": 'kind = "compromised"\nnode = 2\nt_h = 0.1\npower_offset = 0.05',
}
TAIL = "the reference runner has no bus; run it with bess-hil run"


def _scenario(tmp_path, kinds, extra: str = "") -> str:
    text = shipped("case1").read_text(encoding="utf-8") + extra
    text += "".join(f"\n[[faults]]\n{ROWS[k]}\n" for k in kinds)
    path = tmp_path / "faulty.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def _warnings(err: str) -> list[str]:
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("bess-hil: warning:")]


@pytest.mark.parametrize("kind", sorted(ROWS))
def test_each_bus_fault_kind_is_named_as_ignored(tmp_path, capsys, kind):
    path = _scenario(tmp_path, [kind])
    assert main(["simulate", path, "--duration-h", "0.5", "--estimator", "ppc"]) == 0
    lines = [w for w in _warnings(capsys.readouterr().err) if TAIL in w]
    assert len(lines) == 1, lines
    assert f"faults[0]: {kind} ignored" in lines[0]


def test_one_line_per_kind_naming_every_entry(tmp_path, capsys):
    kinds = ["frame_loss", "delay", "frame_loss", "forge"]
    extra = '\n[[faults]]\nkind = "node_loss"\nnode = 3\nt_h = 0.3\n'
    path = _scenario(tmp_path, kinds, extra)
    assert main(["simulate", path, "--duration-h", "0.5", "--estimator", "ppc"]) == 0
    lines = [w for w in _warnings(capsys.readouterr().err) if TAIL in w]
    # node_loss (faults[0]) is modelled; the others are 1..4 in file order
    assert [line.split(".toml: ", 1)[1] for line in lines] == [
        f"faults[1], faults[3]: frame_loss ignored: {TAIL}",
        f"faults[2]: delay ignored: {TAIL}",
        f"faults[4]: forge ignored: {TAIL}",
    ]


def test_node_loss_alone_warns_nothing(capsys):
    assert main(["simulate", str(shipped("case3")), "--duration-h", "0.5"]) == 0
    assert _warnings(capsys.readouterr().err) == []


def test_a_security_profile_is_named_as_ignored(capsys):
    assert main(["simulate", str(shipped("case1_attack")), "--duration-h", "0.5"]) == 0
    lines = _warnings(capsys.readouterr().err)
    assert any("security.profile: 'classic' ignored" in line and TAIL in line for line in lines)
    assert sum("ignored" in line for line in lines) == 4  # forge, replay, spoof, the profile
