"""A forged Diag in a `classic` secured run (Diag carries no MAC there) leaves the verdict of
the clean run: the summary takes max |xi| from the nodes' own state in-process and never from
Diag (README "Verdicts and exit codes")."""

from __future__ import annotations

import re

from bus_sim.analysis.outcome import evaluate_log
from bus_sim.cli import main
from hil_scenarios import shipped

FORGED_DIAG = """
[[faults]]
kind = "forge"
node = 2
t_h = 0.0
messages = ["Diag"]
max_xi_power = 3.0
max_xi_soc = 3.0
seed = 21
"""


def _summary(out: str) -> list[str]:
    lines = out.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("metrics from the log"))
    end = next(i for i, x in enumerate(lines) if x.startswith("verdict"))
    return [x.rstrip() for x in lines[start : end + 1]]


def test_a_forged_diag_does_not_decide_the_verdict(tmp_path, capsys):
    text = shipped("case1_attack").read_text(encoding="utf-8")
    text = re.sub(r"(?m)^duration_h = .*$", "duration_h = 1.0", text)
    outs = {}
    for name, extra in (("clean", ""), ("forged", FORGED_DIAG)):
        path = tmp_path / f"{name}.toml"
        path.write_text(text + extra, encoding="utf-8")
        code = main(["run", str(path), "-o", str(tmp_path / f"{name}.mcap"), "-q", "--check"])
        outs[name] = capsys.readouterr().out
        assert code == 0, outs[name]
    assert _summary(outs["forged"]) == _summary(outs["clean"])
    assert (
        "nodes' own state" in outs["forged"]
        and "funnel held (violations)     yes" in (outs["forged"])
    )
    # the forgeries are in the log: a reader that trusted Diag would have failed the run
    trusting = evaluate_log(str(tmp_path / "forged.mcap"), trust_diag=True)
    assert not trusting.metrics.funnel_held and trusting.metrics.max_xi_power >= 3.0
    # without the run's in-memory state, the log alone reads from authenticated Est frames
    alone = evaluate_log(str(tmp_path / "forged.mcap"))
    assert alone.metrics.funnel_held and "authenticated Est" in alone.source
