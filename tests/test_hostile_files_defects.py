"""Hostile input files (docs/bad_input.md, "Files"; docs/campaigns.md): the defects found and
fixed, one test (or a few) each.

1. inputs read without limit: a scenario, a load CSV, the DBC or a campaign file that is
   /dev/zero, a FIFO or larger than its limit (dbc/textfile.py);
2. TOML nested 100,000 deep (a RecursionError traceback before);
3. campaigns of 1e9 points (a grid, samples, replicates: a MemoryError before);
4. a damaged campaign table given to ``report`` or to a resumed ``sweep``, and an ``integers``
   sample bound beyond int64 (tracebacks before);
5. every write of the table to a partial file renamed over it;
6. the attack fault kinds' parameters (forge, replay, compromised) in a campaign.

What could eat the memory or block (/dev/zero, a FIFO, 1e9 points) runs in a child process
(:func:`run_guarded`) with its address space limited to 2 GiB and an alarm per case, so a
regression fails the test instead of the machine.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bus_sim.campaign import build_points, load_spec, run_campaign
from bus_sim.campaign import table as table_mod
from bus_sim.cli import main
from dbc import textfile
from dbc.errors import BessHilError, ScenarioError
from hil_scenarios.loader import load_scenario, loads_scenario

ROOT = Path(__file__).resolve().parents[1]
FILES = ROOT / "tests" / "hostile_inputs" / "files"
BASE = FILES / "base.toml"

#: The child of :func:`run_guarded`: runs ``bess-hil`` in-process for each case (its own
#: environment, a fresh codec), stderr and stdout captured, an alarm per case; prints JSON.
_DRIVER = r"""
import contextlib, io, json, os, resource, signal, sys, traceback
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from bus_sim.cli import main
from dbc import codec

class Alarm(Exception):
    pass

def on_alarm(signum, frame):
    raise Alarm("no answer within the case's time (blocked?)")

signal.signal(signal.SIGALRM, on_alarm)
cases = json.load(sys.stdin)
results = {}
for case in cases:
    saved = dict(os.environ)
    os.environ.update(case.get("env", {}))
    codec.get_codec.cache_clear()
    err, out = io.StringIO(), io.StringIO()
    rc, exc = None, None
    signal.alarm(case.get("timeout", 30))
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            rc = main(case["argv"])
    except SystemExit as e:
        rc = e.code
    except BaseException as e:
        exc = "".join(traceback.format_exception_only(type(e), e)).strip()[-400:]
    finally:
        signal.alarm(0)
    os.environ.clear()
    os.environ.update(saved)
    results[case["id"]] = {"rc": rc, "stderr": err.getvalue()[-3000:], "exc": exc}
print(json.dumps(results))
"""


def run_guarded(cases: list[dict], limit: int = 2 << 30, timeout: float = 900) -> dict[str, dict]:
    """Run ``cases`` (``{"id", "argv", "env"?, "timeout"?}``) in one child process whose
    address space is limited to ``limit`` bytes; ``{id: {"rc", "stderr", "exc"}}``."""
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER, str(limit)],
        input=json.dumps(cases),
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=str(ROOT),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def one_error_line(result: dict, *needles: str) -> str:
    """The one ``bess-hil: error:`` line of a refused case (exit 2, no traceback)."""
    assert result["exc"] is None, result["exc"]
    err = result["stderr"]
    lines = [s for s in err.strip().splitlines() if "warning:" not in s]
    assert "Traceback" not in err, err
    assert result["rc"] == 2, result
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _one_line_in_process(capsys, argv: list[str], *needles: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    return one_error_line({"rc": rc, "stderr": err, "exc": None}, *needles)


def _campaign(tmp_path: Path, body: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    head = (
        f'scenario = "{BASE.as_posix()}"\nmode = "reference"\nmetrics = ["max_xi", "funnel_held"]\n'
    )
    path.write_text(head + textwrap.dedent(body))
    return path


def _csv_scenario(tmp_path: Path, file: str) -> Path:
    text = BASE.read_text().replace("load = 0.06", f'load = {{ kind = "csv", file = "{file}" }}')
    path = tmp_path / "csv_scenario.toml"
    path.write_text(text)
    return path


# ---- 1. bounded reading ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def special_files(tmp_path_factory) -> dict[str, Path]:
    """A FIFO, /dev/zero under the names of each kind, sparse files beyond each limit."""
    d = tmp_path_factory.mktemp("special")
    files = {}
    for kind, suffix in (
        ("scenario", ".toml"),
        ("csv", ".csv"),
        ("dbc", ".dbc"),
        ("campaign", ".toml"),
    ):
        fifo = d / f"{kind}_fifo{suffix}"
        os.mkfifo(fifo)
        zero = d / f"{kind}_zero{suffix}"
        zero.symlink_to("/dev/zero")
        files[f"{kind}_fifo"], files[f"{kind}_zero"] = fifo, zero
    for kind, suffix, limit in (
        ("scenario", ".toml", textfile.LIMITS["scenario"]),
        ("csv", ".csv", textfile.LIMITS["load CSV"]),
        ("dbc", ".dbc", textfile.LIMITS["DBC"]),
        ("campaign", ".toml", textfile.LIMITS["campaign"]),
    ):
        big = d / f"{kind}_big{suffix}"
        with big.open("wb") as fh:  # sparse: no disk used
            fh.truncate(limit + 1)
        files[f"{kind}_big"] = big
    return files


def _bounded_cases(files: dict[str, Path], tmp: Path) -> list[dict]:
    cases = []
    for which in ("fifo", "zero", "big"):
        cases.append({"id": f"scenario_{which}", "argv": ["dbc", str(files[f"scenario_{which}"])]})
        csv_scen = tmp / f"csv_{which}.toml"
        csv_scen.write_text(
            BASE.read_text().replace(
                "load = 0.06", f'load = {{ kind = "csv", file = "{files[f"csv_{which}"]}" }}'
            )
        )
        cases.append({"id": f"csv_{which}", "argv": ["dbc", str(csv_scen)]})
        cases.append(
            {
                "id": f"dbc_{which}",
                "argv": ["dbc"],
                "env": {"BESS_HIL_DBC": str(files[f"dbc_{which}"])},
            }
        )
        cases.append(
            {"id": f"campaign_{which}",
             "argv": ["sweep", str(files[f"campaign_{which}"]), "-o", str(tmp / f"t_{which}.csv")]}
        )  # fmt: skip
    return cases


@pytest.fixture(scope="module")
def bounded_results(special_files, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bounded")
    return run_guarded(_bounded_cases(special_files, tmp))


WHAT = {"fifo": "not a regular file (a FIFO)", "zero": "not a regular file (a character device)"}


@pytest.mark.parametrize("which", ["fifo", "zero", "big"])
@pytest.mark.parametrize("kind", ["scenario", "csv", "dbc", "campaign"])
def test_an_input_that_is_a_fifo_a_device_or_too_large_is_one_line(bounded_results, kind, which):
    needle = WHAT.get(which, "may have")
    line = one_error_line(bounded_results[f"{kind}_{which}"], needle)
    assert f"{kind}_{which}" in line  # names the file


def test_the_reader_refuses_a_directory_and_reads_at_most_the_limit(tmp_path, monkeypatch):
    with pytest.raises(textfile.InputFileError, match=r"not a regular file \(a directory\)"):
        textfile.read_bytes(tmp_path, "scenario")
    monkeypatch.setitem(textfile.LIMITS, "scenario", 100)
    (tmp_path / "a.toml").write_bytes(b"#" * 100)
    assert len(textfile.read_bytes(tmp_path / "a.toml", "scenario")) == 100
    (tmp_path / "a.toml").write_bytes(b"#" * 101)
    with pytest.raises(textfile.InputFileError, match=r"101 bytes is more than a scenario file"):
        textfile.read_bytes(tmp_path / "a.toml", "scenario")


def test_a_file_that_grows_after_its_size_was_checked_is_refused(tmp_path, monkeypatch):
    """At most limit + 1 bytes are read: a file growing between fstat and read is refused."""
    path = tmp_path / "a.toml"
    path.write_bytes(b"#" * 10)
    monkeypatch.setitem(textfile.LIMITS, "scenario", 50)
    real_fstat = os.fstat

    def fstat_then_grow(fd):
        st = real_fstat(fd)
        with path.open("ab") as fh:
            fh.write(b"#" * 1000)
        return st

    monkeypatch.setattr(textfile.os, "fstat", fstat_then_grow)
    with pytest.raises(textfile.InputFileError, match="more than 50 bytes"):
        textfile.read_bytes(path, "scenario")


# ---- 2. nesting ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("nested", "field"),
    [
        ("a1 = " + "[" * 100_000 + "]" * 100_000, "toml"),
        ("a1 = " + "{ a = " * 100_000 + "1" + " }" * 100_000, "toml"),
        ("description = " + "[" * 40 + "]" * 40, "description[0][0]"),
    ],
    ids=["arrays_100k", "inline_tables_100k", "arrays_40"],
)
def test_deeply_nested_toml_is_one_line(tmp_path, capsys, nested, field):
    scen = tmp_path / "deep.toml"
    scen.write_text(nested + "\n")
    line = _one_line_in_process(capsys, ["dbc", str(scen)], "nested more than 32 deep")
    assert f"deep.toml: {field}" in line
    spec = _campaign(tmp_path, "[set]\n" + nested.replace("a1 = ", '"a1" = ').replace(
        "description = ", '"a2" = '
    ) + "\n")  # fmt: skip
    _one_line_in_process(
        capsys,
        ["sweep", str(spec), "-o", str(tmp_path / "t.csv")],
        "c.toml: ",
        "nested more than 32 deep",
    )


def test_the_scenario_format_nests_within_the_limit():
    text = BASE.read_text().replace(
        "load = 0.06", 'load = { kind = "piecewise_linear", points = [[0.0, 0.06], [0.05, 0.07]] }'
    )
    assert loads_scenario(text).nodes[0].load.kind == "piecewise_linear"
    assert (
        textfile.too_deep({"a": [[1]]}, 2) is None and textfile.too_deep({"a": [[1]]}, 1) == "a[0]"
    )


# ---- 3. campaign size --------------------------------------------------------------------------


BIG_CAMPAIGNS = {
    "grid_linspace": ('[grid]\n"estimator.k" = { linspace = [1e-3, 3e-3, 1000000000] }\n',
                      'grid."estimator.k".linspace: count 1,000,000,000 is more than the 100,000'),
    "grid_product": ("[grid]\n" + "".join(
        f'"{f}" = {{ linspace = [{lo}, {hi}, 1000] }}\n'
        for f, lo, hi in (("nodes[0].soc0", 0.5, 0.8), ("nodes[1].soc0", 0.3, 0.7), ("estimator.k", 1e-3, 3e-3))),
        'grid."nodes[1].soc0": the campaign would have 1,000,000 points (1,000 x 1,000 x ...)'),
    "samples": ('[sample]\ncount = 1000000000\n"estimator.k" = { uniform = [1e-3, 3e-3] }\n',
                "sample.count: the campaign would have 1,000,000,000 points"),
    "replicates": ('replicates = 1000000000\n[grid]\n"estimator.k" = [1e-3, 3e-3]\n',
                   "replicates: the campaign would have 2,000,000,000 points (2 x 1,000,000,000 replicates)"),
}  # fmt: skip


def test_a_campaign_of_a_billion_points_is_refused_up_front(tmp_path):
    cases = [
        {"id": name, "argv": ["sweep", str(_campaign(tmp_path, body, f"{name}.toml")),
                              "-o", str(tmp_path / f"{name}.csv")], "timeout": 120}
        for name, (body, _) in BIG_CAMPAIGNS.items()
    ]  # fmt: skip
    results = run_guarded(cases)
    for name, (_, needle) in BIG_CAMPAIGNS.items():
        one_error_line(results[name], f"{name}.toml: {needle}")
        assert not (tmp_path / f"{name}.csv").exists()


def test_a_campaign_at_the_limit_is_counted_not_refused(tmp_path, monkeypatch):
    from bus_sim.campaign import spec as spec_mod

    monkeypatch.setattr(spec_mod, "MAX_POINTS", 6)
    ok = _campaign(tmp_path, 'replicates = 3\n[grid]\n"estimator.k" = [1e-3, 3e-3]\n')
    assert load_spec(ok).n_points == 6
    over = _campaign(tmp_path, 'replicates = 7\n[grid]\n"estimator.k" = [1e-3]\n', "d.toml")
    with pytest.raises(ScenarioError, match="replicates: the campaign would have 7 points"):
        load_spec(over)


# ---- 4. damaged tables, int64 bounds -------------------------------------------------------------


REF_BODY = '[grid]\n"estimator.k" = [1e-3, 3e-3]\n"timing.period_s" = [10, 20]\n'


@pytest.fixture()
def done_table(tmp_path) -> tuple[Path, Path]:
    """A campaign (4 points) and its complete CSV table."""
    spec = _campaign(tmp_path, REF_BODY)
    table = tmp_path / "t.csv"
    assert main(["sweep", str(spec), "-o", str(table), "-q", "--workers", "1"]) == 0
    return spec, table


def _rewrite(table: Path, change) -> None:
    with table.open(newline="") as fh:
        rows = list(csv.reader(fh))
    change(rows)
    with table.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)


@pytest.mark.parametrize(
    ("damage", "resumed", "reported"),
    [
        (lambda rows: rows[1].__setitem__(0, "x"),
         "row 1, column 'point': 'x' is not an integer >= 0", "same"),
        # a key that is no point of the campaign: before, the row stayed and point 1 ran again
        (lambda rows: rows[2].__setitem__(1, rows[2][1].replace("0.001", "0.002")),
         "row 2 (point 1): its key '[[\"estimator.k\",0.002]", None),
        (lambda rows: rows.__setitem__(3, rows[3][:5]),
         "row 3 (line 4): 5 cells, the header has 15", "same"),
        (lambda rows: rows[1].__setitem__(0, "3"), "row 4: point 3 is also row 1", "same"),
        (lambda rows: rows[1].__setitem__(6, "not a number"),
         "row 1, column 'max_xi': 'not a number' is not a number", "same"),
    ],
    ids=["point_text", "key_not_a_point", "row_truncated", "point_twice", "metric_text"],
)  # fmt: skip
def test_a_damaged_table_is_one_line_on_resume_and_report(
    done_table, tmp_path, capsys, damage, resumed, reported
):
    spec, table = done_table
    _rewrite(table, damage)
    before = table.read_bytes()
    argv = ["sweep", str(spec), "-o", str(table), "-q", "--workers", "1"]
    _one_line_in_process(capsys, argv, resumed)
    assert table.read_bytes() == before  # not rewritten
    if reported:  # report checks the table itself (it knows no campaign to match the keys)
        argv = ["report", str(table), "-o", str(tmp_path / "maps")]
        _one_line_in_process(capsys, argv, resumed if reported == "same" else reported)


def test_a_table_cut_inside_its_last_quoted_cell_is_refused(done_table, capsys):
    spec, table = done_table
    table.write_bytes(table.read_bytes()[:-40])
    _one_line_in_process(
        capsys,
        ["sweep", str(spec), "-o", str(table), "-q", "--workers", "1"],
        "t.csv: cannot read the campaign table: unexpected end of data",
    )


def test_a_parquet_table_with_a_list_column_is_one_line(capsys, tmp_path):
    _one_line_in_process(capsys, ["report", str(FILES / "table_list_column.parquet"), "-o", str(tmp_path / "m")],
                         "row 1, column 'max_xi': list [1.0, 2.0] is not a plain value")  # fmt: skip


def test_a_parquet_table_that_expands_beyond_the_limit_is_refused(tmp_path, monkeypatch):
    """A small file of repeated values decodes to far more than its size: read in batches, it
    is refused once the decoded rows pass 4 x the table limit."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    bomb = tmp_path / "bomb.parquet"
    pq.write_table(pa.table({"point": [7] * 20_000, "verdict": ["x" * 50] * 20_000}), bomb)
    assert bomb.stat().st_size < 2000
    monkeypatch.setitem(textfile.LIMITS, "campaign table", 100_000)
    with pytest.raises(BessHilError, match=r"bomb.parquet: its 20,000 rows are more than "):
        table_mod.read_table(bomb)


def test_an_integers_bound_beyond_int64_is_one_line(tmp_path, capsys):
    spec = _campaign(
        tmp_path,
        '[sample]\ncount = 2\n"timing.substeps" = { integers = [1, 9223372036854775808] }\n',
    )
    _one_line_in_process(capsys, ["sweep", str(spec), "-o", str(tmp_path / "t.csv")],
                         'sample."timing.substeps".integers[1]: 9223372036854775808 must be at most 9223372036854775807')  # fmt: skip
    spec = _campaign(
        tmp_path, '[sample]\ncount = 2\n"estimator.k" = { uniform = [-1e308, 1e308] }\n'
    )
    _one_line_in_process(
        capsys, ["sweep", str(spec), "-o", str(tmp_path / "t.csv")], "is not a finite number"
    )


# ---- 5. the table is written to a partial file and renamed -------------------------------------


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_write_that_fails_midway_leaves_the_old_table_and_no_partial_file(
    tmp_path, monkeypatch, suffix
):
    spec = load_spec(_campaign(tmp_path, REF_BODY))
    table = tmp_path / f"t{suffix}"
    run_campaign(spec, table, workers=1, points=2)
    before = table.read_bytes()
    if suffix == ".csv":
        real = csv.writer

        class Failing:
            def __init__(self, fh):
                self.w, self.n = real(fh), 0

            def writerow(self, row):
                self.n += 1
                if self.n == 3:
                    raise OSError(28, "No space left on device")
                return self.w.writerow(row)

        monkeypatch.setattr(table_mod.csv, "writer", Failing)
    else:
        import pyarrow.parquet as pq

        def failing(tbl, where, **kw):
            with contextlib.ExitStack() as stack:
                if not hasattr(where, "write"):
                    where = stack.enter_context(open(where, "wb"))
                where.write(b"PAR1 half a table")
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(pq, "write_table", failing)
    with pytest.raises(BessHilError, match="No space left on device") as info:
        run_campaign(spec, table, workers=1)
    assert "\n" not in str(info.value) and str(table) in str(info.value)
    assert table.read_bytes() == before  # the old table, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", f"t{suffix}"]  # no partial


def test_a_written_table_is_synced_before_it_is_renamed(tmp_path, monkeypatch):
    spec = load_spec(_campaign(tmp_path, REF_BODY))
    order = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(table_mod.os, "fsync", lambda fd: (order.append("fsync"), real_fsync(fd)))
    import bus_sim.outpath as outpath

    monkeypatch.setattr(
        outpath.os, "replace", lambda a, b: (order.append("replace"), real_replace(a, b))
    )
    run_campaign(spec, tmp_path / "t.csv", workers=1, points=1)
    assert order[:2] == ["fsync", "replace"]


# ---- 6. attack faults in a campaign --------------------------------------------------------------


ATTACKS = """
mode = "bus"
[set]
"timing.duration_h" = 0.02
"faults.f.messages" = ["Est"]
"faults.f.offset" = 0.001
"faults.r.ticks_back" = 2
"faults.r.messages" = ["Est", "Cmd"]
"faults.c.soc_offset" = 0.001
[faults.f]
kind = "forge"
node = 1
t_start_h = 0.005
[faults.r]
kind = "replay"
node = 2
t_start_h = 0.005
[faults.c]
kind = "compromised"
node = 2
t_start_h = 0.005
[grid]
"faults.f.count" = [1, 2]
[sample]
count = 1
"faults.c.power_offset" = { uniform = [0.0, 0.001] }
"""


def test_campaigns_take_every_attack_parameter_the_loader_takes(tmp_path):
    path = tmp_path / "a.toml"
    path.write_text(f'scenario = "{BASE.as_posix()}"\nmetrics = ["max_xi"]\n' + ATTACKS)
    spec = load_spec(path)
    tasks = build_points(spec)
    assert [t.params["faults.f.count"] for t in tasks] == [1, 2]
    # the point's scenario is the loader's: its forge fault has the point's own seed
    scen = loads_scenario(tasks[0].text, bus=True)
    forge = next(f for f in scen.faults if f.kind == "forge")
    assert forge.params["count"] == 1 and forge.params["seed"] == tasks[0].seed
    result = run_campaign(spec, tmp_path / "a.csv", workers=1)
    assert (result.ran, result.failed) == (2, 0)
    # compromised's as_node too (built and validated; not run here)
    path.write_text(path.read_text().replace("[faults.f]", '"faults.c.as_node" = 1\n[faults.f]'))
    assert len(build_points(load_spec(path))) == 2


@pytest.mark.parametrize(
    ("row", "needle"),
    [
        ('"faults.f.cont" = [1, 2]', "'faults.f.cont': a forge fault takes no 'cont'"),
        ('"faults.f.count" = [1, 1000]', "point 1 (faults.f.count = 1000): faults.f.count"),
    ],
)
def test_a_bad_attack_parameter_is_one_line_before_any_point_runs(tmp_path, capsys, row, needle):
    path = tmp_path / "a.toml"
    path.write_text(
        f'scenario = "{BASE.as_posix()}"\nmode = "bus"\nmetrics = ["max_xi"]\n'
        f'[faults.f]\nkind = "forge"\nnode = 1\nt_start_h = 0.005\n[grid]\n{row}\n'
    )
    _one_line_in_process(capsys, ["sweep", str(path), "-o", str(tmp_path / "t.csv")], needle)
    assert not (tmp_path / "t.csv").exists()


def test_scenario_loader_still_reads_a_scenario_file():
    assert load_scenario(BASE).name == "hostile_base"
