"""The run summary stays readable at 127 nodes: per-node figures as min / median / max with the
extreme nodes named; ``--per-node`` (or a small network) prints the full tables."""

from __future__ import annotations

import math
from collections import Counter
from types import SimpleNamespace

import numpy as np

from bus_sim.analysis.metrics import Metrics
from bus_sim.cli.summary import PER_NODE_MAX, drops_line, metrics_table, realtime_lines, spread
from bus_sim.core.realtime import NodeRealtime, RealtimeReport

N = 127
IDS = list(range(1, N + 1))


def _metrics(reach: list[float]) -> Metrics:
    return Metrics(
        kind="ppc", max_xi_power=0.5, max_xi_soc=0.4, funnel_held=True, violations=0,
        t_settle_h=1.0, err_power=1e-3, err_soc=1e-3, bound_power=5e-3, bound_soc=5e-3,
        reach_times_h=reach, reach_spread_min=0.5, mismatch=1e-3, bound_mismatch=0.1,
        chatter_mean=0.01, chatter_max=0.02,
    )  # fmt: skip


def _trace(n: int) -> SimpleNamespace:
    return SimpleNamespace(node_ids=IDS[:n], alive=np.ones((3, n), dtype=bool))


def test_spread_names_the_extreme_nodes_and_the_median():
    assert spread({4: 2.0, 7: 1.0, 9: 3.0}) == (
        "min 1.000 (node 7) / median 2.000 / max 3.000 (node 9)"
    )
    assert spread({1: 1.0, 2: 2.0, 3: 4.0, 4: 8.0}, ".1f") == (
        "min 1.0 (node 1) / median 3.0 / max 8.0 (node 4)"
    )
    assert spread({1: math.nan, 2: 5.0}, "d".replace("d", ".0f")).endswith("1 node(s) n/a")
    assert spread({1: math.nan}) == "n/a"


def test_metrics_table_at_127_nodes_is_narrow_and_names_the_extremes():
    reach = [8.0 + 0.001 * i for i in range(N)]
    reach[40] = 7.5  # node 41 first
    reach[99] = 8.9  # node 100 last
    metrics = _metrics(reach)
    full = metrics_table(metrics, _trace(N), per_node=True)
    short = metrics_table(metrics, _trace(N))
    assert max(len(line) for line in full.splitlines()) > 127 * 6  # one figure per node
    assert max(len(line) for line in short.splitlines()) < 120
    [row] = [line for line in short.splitlines() if line.startswith("a2 reached at (h)")]
    assert "min 7.500 (node 41)" in row and "max 8.900 (node 100)" in row
    assert f"median {sorted(reach)[N // 2]:.3f}" in row

    # the other rows are the full table's
    def others(table: str) -> list[str]:
        return [x.rstrip() for x in table.splitlines() if "a2 reached" not in x and "---" not in x]

    assert others(short) == others(full)


def test_small_networks_keep_the_full_table():
    metrics = _metrics([8.0, 8.1, 8.2, 8.3])
    table = metrics_table(metrics, _trace(4))
    assert "8.000 8.100 8.200 8.300" in table
    assert PER_NODE_MAX >= 4


def test_drops_and_real_time_figures_as_spreads():
    drops = {nid: Counter({"bad_crc": nid % 5}) for nid in IDS}
    drops[17]["repeated_counter"] = 50
    line = drops_line(drops)
    assert "bad_crc" in line and "repeated_counter 50" in line
    assert "max 52 (node 17)" in line and "\n" not in line
    nodes = {nid: NodeRealtime(nid, on_time=100, late=nid % 3, missed=0) for nid in IDS}
    for nid, rec in nodes.items():
        rec.arrivals = [0.1 + 1e-4 * nid] * 3
        rec.timer = {"jitter_ms": {"p50": 0.1, "p99": 0.01 * nid, "max": 1.0}, "skipped": 0}
        rec.max_xi = 0.5
    report = RealtimeReport(0.1, 100.0, nodes, sim_intervals=[0.1, 0.1])
    text = realtime_lines(report)
    assert len(text.splitlines()) < 12 and max(len(x) for x in text.splitlines()) < 120
    assert "node timer jitter p99: min 0.01 ms (node 1)" in text and "(node 127)" in text
    assert len(realtime_lines(report, per_node=True).splitlines()) == N + 2


def test_bess_hil_run_summary_of_12_nodes_fits_a_line_and_per_node_gives_every_node(
    tmp_path, capsys
):
    from bus_sim.cli import main

    nodes = "".join(
        f"[[nodes]]\nid = {i}\nsoc0 = {0.5 + 0.02 * i:.2f}\n"
        f'load = {{ kind = "sine", offset = 0.06, amplitude = 0.01, omega = 1.0, phase = {i}.0 }}\n'
        for i in range(1, 13)
    )
    text = (
        'name = "ring12"\na1 = 0.9\na2 = 0.1\n[timing]\nduration_h = 0.5\nperiod_s = 10.0\n'
        'substeps = 20\nbitrate = 500000\n[estimator]\nkind = "ppc"\nk = 3e-3\nk_r = 5.0\n'
        'rho_inf = 0.005\nlambda = 2.0\nrho0 = "auto"\n[graph]\nkind = "ring"\n'
        + nodes
        + '[[faults]]\nkind = "bad_crc"\nnode = 5\nt_start_h = 0.1\nt_end_h = 0.2\n'
    )
    path = tmp_path / "ring12.toml"
    path.write_text(text)
    outs = []
    for extra in ([], ["--per-node"]):
        log = tmp_path / f"r{len(extra)}.mcap"
        assert main(["run", str(path), "-o", str(log), "-q", *extra]) == 0
        outs.append(capsys.readouterr().out)
    short, full = outs
    assert max(len(line.rstrip()) for line in short.splitlines()) < 160, short
    [drops] = [line for line in short.splitlines() if line.startswith("dropped by the nodes")]
    # node 5's neighbours on the ring (4 and 6) drop its bad-CRC Est frames; the others none
    assert "bad_crc" in drops and "min 0 (node 1)" in drops and "(node 6)" in drops, drops
    assert "node 4: " in full and "node 6: " in full and "node 1: " not in full
    [a2] = [line for line in full.splitlines() if line.startswith("a2 reached at (h)")]
    assert "not reached (run ends at 0.5 h)" in a2  # no BESS reaches a2 in half an hour
