"""Campaigns (bus_sim/campaign/, ``bess-hil sweep``): the same table from every executor, errors
in one line for bad specs and for fields the mode ignores, resume after an interrupt."""

from __future__ import annotations

import csv
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bus_sim.campaign import build_points, load_spec, run_campaign
from bus_sim.campaign.columns import VOLATILE
from bus_sim.campaign.tomlw import dumps
from bus_sim.cli import main
from hil_scenarios import SCENARIO_DIR, shipped

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

CASE1 = shipped("case1").as_posix()

#: A tiny bus campaign (0.2 h of Case 1 per point): random frame loss (the point's own seed)
#: on a grid x random Est delays, four points.
BUS_SPEC = f"""
scenario = "{CASE1}"
mode = "bus"
seed = 3
metrics = ["max_xi", "max_xi_soc", "funnel_held", "err_soc", "meas_lost", "rx_lost",
           "delay_held"]
[set]
"timing.duration_h" = 0.2
[faults.loss]
kind = "frame_loss"
t_start_h = 0.01
[faults.lag]
kind = "delay"
t_start_h = 0.01
[grid]
"faults.loss.rate" = [0.0, 0.3]
[sample]
count = 2
"faults.lag.ticks" = {{ integers = [1, 3] }}
"""

#: A tiny reference campaign: period x k, six points of 1 h, with a funnel narrowing fast
#: (lambda 4.5 /h) so that the stiff end (rho near rho_inf) is within the hour.
REF_SPEC = f"""
scenario = "{CASE1}"
mode = "reference"
metrics = ["max_xi", "funnel_held", "stability_period_s"]
[set]
"timing.duration_h" = 1.0
"timing.substeps" = 1
"estimator.lambda" = 4.5
[grid]
"estimator.k" = [1e-3, 3e-2]
"timing.period_s" = [2, 10, 40]
"""

DASK_RUN = """
import sys
from distributed import LocalCluster
from bus_sim.cli import main
if __name__ == "__main__":  # the worker processes import this file again
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        code = main(["sweep", sys.argv[1], "-o", sys.argv[2], "-q",
                     "--scheduler", cluster.scheduler_address])
    sys.exit(code)
"""


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def _cells(path: Path) -> list[dict[str, str]]:
    """The table's rows as the CSV text has them, without the columns that may differ."""
    with path.open(newline="") as fh:
        return [{k: v for k, v in r.items() if k not in VOLATILE} for r in csv.DictReader(fh)]


def test_toml_writer_round_trips_every_shipped_scenario():
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        doc = tomllib.loads(path.read_text())
        assert tomllib.loads(dumps(doc)) == doc, path.name


def test_point_seeds_are_their_own_and_repeat(tmp_path):
    spec = load_spec(_write(tmp_path, BUS_SPEC.replace("seed = 3", "seed = 3\nreplicates = 2")))
    tasks = build_points(spec)
    assert len(tasks) == spec.n_points == 8
    assert len({t.seed for t in tasks}) == 8  # replicates of a point differ
    again = build_points(load_spec(tmp_path / "c.toml"))
    assert [(t.key, t.seed, t.text) for t in tasks] == [(t.key, t.seed, t.text) for t in again]
    # the seed goes into the campaign faults that take one
    doc = tomllib.loads(tasks[0].text)
    assert [f["seed"] for f in doc["faults"]] == [tasks[0].seed] * 2
    # the random delays are integers in their range, drawn from the campaign seed
    assert {t.params["faults.lag.ticks"] for t in tasks} <= {1, 2, 3}


def test_local_pool_and_dask_cluster_give_the_same_table(tmp_path):
    pytest.importorskip("distributed")
    spec = _write(tmp_path, BUS_SPEC)
    serial, pool, dask = tmp_path / "serial.csv", tmp_path / "pool.csv", tmp_path / "dask.csv"
    assert main(["sweep", str(spec), "-o", str(serial), "-q", "--workers", "1"]) == 0
    assert main(["sweep", str(spec), "-o", str(pool), "-q", "--workers", "2"]) == 0
    script = tmp_path / "dask_run.py"
    script.write_text(DASK_RUN)
    done = subprocess.run([sys.executable, str(script), str(spec), str(dask)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    rows = _cells(serial)
    assert len(rows) == 4
    assert _cells(pool) == rows
    assert _cells(dask) == rows
    # the points really differ: frames lost at 30 % and none without loss
    lost = {r["faults.loss.rate"]: int(r["rx_lost"]) for r in rows}
    assert lost["0.0"] == 0 and lost["0.3"] > 0
    with dask.open(newline="") as fh:
        workers = {r["worker"] for r in csv.DictReader(fh)}
    assert len(workers) >= 1 and all(":" in w for w in workers)


def test_parquet_table_holds_the_same_rows_as_csv(tmp_path):
    pytest.importorskip("pyarrow")
    from bus_sim.campaign.table import read_table

    spec = _write(tmp_path, REF_SPEC)
    assert main(["sweep", str(spec), "-o", str(tmp_path / "t.csv"), "-q", "--workers", "1"]) == 0
    assert (
        main(["sweep", str(spec), "-o", str(tmp_path / "t.parquet"), "-q", "--workers", "1"]) == 0
    )
    cols_c, rows_c = read_table(tmp_path / "t.csv")
    cols_p, rows_p = read_table(tmp_path / "t.parquet")
    assert cols_c == cols_p
    strip = [{k: v for k, v in r.items() if k not in VOLATILE} for r in rows_p]
    assert strip == [{k: v for k, v in r.items() if k not in VOLATILE} for r in rows_c]
    # one explicit step per tick: stable at 2 s with k = 1e-3, escapes at 40 s with k = 3e-2
    held = {(r["estimator.k"], r["timing.period_s"]): r["funnel_held"] for r in rows_p}
    assert held[(1e-3, 2)] is True and held[(3e-2, 40)] is False


def test_resume_after_an_interrupt_runs_only_the_missing_points(tmp_path):
    spec = load_spec(_write(tmp_path, REF_SPEC))
    table = tmp_path / "t.csv"

    class Interrupt:
        total = 0

        def update(self, done, failed=0, force=False):
            if done == 2 and not force:
                raise KeyboardInterrupt

        def close(self, done, failed=0):
            pass

    with pytest.raises(KeyboardInterrupt):
        run_campaign(spec, table, workers=1, progress=Interrupt())
    first = _cells(table)
    assert [r["point"] for r in first] == ["0", "1"]
    with table.open(newline="") as fh:
        walls = [r["wall_s"] for r in csv.DictReader(fh)]
    result = run_campaign(spec, table, workers=1)
    assert (result.total, result.skipped, result.ran) == (6, 2, 4)
    with table.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["point"] for r in rows] == [str(i) for i in range(6)]
    assert [r["wall_s"] for r in rows[:2]] == walls  # the two done were not run again
    again = run_campaign(spec, table, workers=1)
    assert again.ran == 0 and again.skipped == 6


def test_points_option_runs_the_first_n(tmp_path):
    spec = _write(tmp_path, REF_SPEC)
    table = tmp_path / "t.csv"
    assert main(["sweep", str(spec), "-o", str(table), "-q", "--points", "2"]) == 0
    assert [r["point"] for r in _cells(table)] == ["0", "1"]


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        # a fault the reference runner does not model is an error, not a silent no-op
        ('[faults.loss]\nkind = "frame_loss"\nrate = 0.1\nt_start_h = 0.01\n',
         "faults.loss.kind: 'frame_loss' is not modelled by the reference runner"),
        # a wire field the reference runner has no use for
        ('[sample]\ncount = 2\n"timing.bitrate" = { choice = [250000, 500000] }\n',
         'sample."timing.bitrate": \'timing.bitrate\': the reference runner has no wire'),
        # a gain the point's estimator does not use
        ('[sample]\ncount = 2\n"estimator.linear.k" = { uniform = [0.1, 1.0] }\n',
         "estimator.linear.k: the ppc estimator ignores it"),
    ],
)  # fmt: skip
def test_a_field_the_mode_ignores_is_an_error(tmp_path, capsys, change, expected):
    spec = _write(tmp_path, REF_SPEC + change)
    err = _one_line_error(capsys, ["sweep", str(spec), "-o", str(tmp_path / "t.csv")])
    assert expected in err
    assert not (tmp_path / "t.csv").exists()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (REF_SPEC.replace("[grid]", "[gird]"), "c.toml: gird: unknown key 'gird'; did you mean 'grid'?"),
        (REF_SPEC.replace('"timing.period_s" = [2, 10, 40]', '"timing.period_s" = [2, "x"]'),
         "point 1 (estimator.k = 0.001, timing.period_s = 'x'): timing.period_s: expected a number"),
        (REF_SPEC.replace('"timing.period_s"', '"timing.periodd_s"'),
         "timing.periodd_s: unknown key 'periodd_s'; did you mean 'period_s'?"),
        (BUS_SPEC.replace('"faults.loss.rate" = [0.0, 0.3]', '"faults.loss.rate" = [0.0, 1.5]'),
         "faults.loss.rate: 1.5 is outside [0, 1]"),
        (BUS_SPEC.replace('"faults.loss.rate"', '"faults.loss.rat"'),
         "'faults.loss.rat': a frame_loss fault takes no 'rat'"),
        (REF_SPEC.replace('"stability_period_s"', '"meas_lost"'),
         "metrics[2]: 'meas_lost' is a bus figure; mode 'reference' has none"),
        (REF_SPEC.replace('mode = "reference"', 'mode = "fast"'), "mode: 'fast' is not one of"),
    ],
)  # fmt: skip
def test_a_bad_spec_field_gets_one_line(tmp_path, capsys, text, expected):
    spec = _write(tmp_path, text)
    err = _one_line_error(capsys, ["sweep", str(spec), "-o", str(tmp_path / "t.csv")])
    assert expected in err


def test_a_table_of_another_campaign_is_refused(tmp_path, capsys):
    spec = _write(tmp_path, REF_SPEC)
    table = tmp_path / "t.csv"
    assert main(["sweep", str(spec), "-o", str(table), "-q", "--points", "1"]) == 0
    spec.write_text(REF_SPEC.replace("[1e-3, 3e-2]", "[1e-3, 2e-2]"))
    err = _one_line_error(capsys, ["sweep", str(spec), "-o", str(table), "-q"])
    assert "written by another campaign or an earlier version" in err


def test_shipped_campaigns_load():
    root = SCENARIO_DIR / "campaigns"
    sizes = {p.stem: len(build_points(load_spec(p))) for p in sorted(root.glob("*.toml"))}
    assert sizes == {"case1_battery_r0_tau": 16, "case1_loss_delay": 25, "case1_stability": 104}


def test_report_draws_the_maps_of_a_campaign_table(tmp_path):
    spec = _write(tmp_path, REF_SPEC)
    table = tmp_path / "t.csv"
    assert main(["sweep", str(spec), "-o", str(table), "-q", "--workers", "1"]) == 0
    rows = {(r["estimator.k"], r["timing.period_s"]): r for r in _cells(table)}
    out = tmp_path / "maps"
    assert main(["report", str(table), "-o", str(out), "--format", "png,svg"]) == 0
    for name in ("c_max_xi.png", "c_max_xi.svg"):
        assert (out / name).stat().st_size > 1000
    index = (out / "index.md").read_text()
    assert "![c_max_xi](c_max_xi.png)" in index
    # the limits table: per k, the largest period the funnel held at, the first escape and the
    # loader's estimate, as the rows of the table give them
    for k in ("0.001", "0.03"):
        periods = ("2", "10", "40")
        ok = [rows[(k, p)]["funnel_held"] == "True" for p in periods]
        first_bad = ok.index(False) if False in ok else len(ok)
        est = float(rows[(k, "2")]["stability_period_s"])
        line = next(s for s in index.splitlines() if s.startswith(f"| {k} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == (periods[first_bad - 1] if first_bad else "none")
        assert cells[2] == (periods[first_bad] if first_bad < len(ok) else "-")
        assert cells[4] == f"{est:.3g}"
    assert rows[("0.03", "40")]["funnel_held"] == "False"


def test_sampled_fields_are_mapped_as_scatter_plots(tmp_path):
    text = REF_SPEC.replace(
        '[grid]\n"estimator.k" = [1e-3, 3e-2]\n"timing.period_s" = [2, 10, 40]\n',
        '[sample]\ncount = 30\n"estimator.k" = { log_uniform = [1e-3, 3e-2] }\n'
        '"timing.period_s" = { choice = [2, 10, 40] }\n',
    ).replace('"timing.duration_h" = 1.0', '"timing.duration_h" = 0.2')
    spec = _write(tmp_path, text)
    table = tmp_path / "t.csv"
    assert main(["sweep", str(spec), "-o", str(table), "-q", "--workers", "1"]) == 0
    rows = _cells(table)
    assert len(rows) == 30 and len({r["estimator.k"] for r in rows}) == 30
    out = tmp_path / "maps"
    assert main(["report", str(table), "-o", str(out)]) == 0
    assert "(sampled fields: see the maps)" in (out / "index.md").read_text()
    assert (out / "c_max_xi.png").stat().st_size > 1000
