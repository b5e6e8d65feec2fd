"""``run``, ``sim`` and ``report`` print the same metrics for the same log: they all judge
through bus_sim/analysis/outcome.py. Logs of an in-process lockstep run, a real-time run, a node-process
run and a degraded run (every node lost); ``sim``'s own logs are in
tests/test_sim_external_bad_crc.py (a clean and a CRC-broken external node)."""

from __future__ import annotations

import re

import pytest
from test_sim_external_bad_crc import metrics_block

from bus_sim.cli import main
from hil_scenarios import shipped

CASE1 = shipped("case1").read_text(encoding="utf-8")


def _scenario(tmp_path, name: str, extra: str = "") -> str:
    text = re.sub(r"(?m)^duration_h = .*$", "duration_h = 0.3", CASE1) + extra
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


ALL_LOST = "".join(
    f'\n[[faults]]\nkind = "node_loss"\nnode = {n}\nt_h = 0.1\n' for n in range(1, 5)
)

MODES = {
    "in-process": ([], ""),
    "degraded": ([], ALL_LOST),
    "real time": (["--realtime", "--cycle-ms", "10", "-i", "virtual"], ""),
    "node processes": (["--processes"], ""),
}


@pytest.mark.parametrize("mode", list(MODES))
def test_run_and_report_print_the_same_metrics(mode, tmp_path, capsys):
    options, extra = MODES[mode]
    path = _scenario(tmp_path, mode.replace(" ", "_").replace("-", "_"), extra)
    log = tmp_path / "run.mcap"
    code = main(["run", path, "-o", str(log), "-q", *options])
    run_out = capsys.readouterr().out
    assert code == 0, run_out
    assert main(["report", str(log), "-o", str(tmp_path / "report")]) == 0
    report_out = capsys.readouterr().out
    block = metrics_block(run_out)
    assert len(block) > 10 and any(line.startswith("verdict") for line in block)
    assert metrics_block(report_out) == block
    # the report's own table (index.md) has the figures and verdict run printed
    index = (tmp_path / "report" / "index.md").read_text(encoding="utf-8")
    table = index.split("```text\n", 1)[1].split("```", 1)[0].splitlines()
    printed = block[1 : 1 + len(table)]  # the table run printed, after its first line
    # every row but the estimator's label ("ppc (bus)" in the report), padding aside
    assert [line.rstrip() for line in table[2:]] == [line.rstrip() for line in printed[2:]]
    if mode == "degraded":
        assert "no live node at the end" in "\n".join(block)
