"""``bess-hil sim --dut N``: a conformance verdict for a device under test (issue 28).

Case 1, cut short with ``--duration-h``-style copies of the scenario; stock ``bess-hil node``
processes 1, 2, 4 and, as node 3 (the DUT), an external program, all on a private ZeroMQ proxy
(a thread of the test process on an ``ipc://`` path); ``bess-hil sim --dut 3 --check`` judges
node 3 against the reference node run in shadow:

* the example node (examples/dut_node.py) passes every check (deviation 0: it is bit for bit
  the reference), the table, the log's ``/dut/verdict`` and ``/dut/reference``, ``--junit``,
  ``--summary-json`` and ``report``'s figure say so;
* each broken node fails with the reason and the first tick named: the CRC over the data ID
  big-endian (tests/external_nodes/bad_crc_node.py: ``rejected: crc`` at tick 0), a 4 s stall
  (SIGSTOP/SIGCONT: ``late``, ``liveness``, ``rejected: stale`` at the stall's first tick),
  an Est 1e-3 off (tests/external_nodes/faulty_dut.py: ``Est.PowerEstimate`` at tick 0, and
  it passes with ``--tolerance 2e-3``), a node that never obeys NMT Start (``start`` at
  tick 0, ``missing``, ``liveness``), one that sends its Cmd before its Est (``order``);
* several DUTs are judged each on its own (a stock node 1 passes beside the bad-CRC node 3);
* real time (``--realtime``): the example passes, the deviation rows are n/a;
* ``--bounds-only``: the Est 1e-3 off passes on the bounds (its funnel row equals the log's
  metrics for node 3); the bounds rows pass the reference runner's trace of Case 1 and fail
  an estimate 4x the bound off, at its first tick;
* SecOC (classic): the example behind node 3's own SecOC endpoint
  (tests/external_nodes/secoc_dut.py) passes with deviation 0; with its Est MACs broken it
  fails ``rejected: mac`` at tick 0;
* the fault rows at a DUT, the simulator's: ``bad_crc`` on its Est and a ``reboot`` (the
  example passes, the damaged frames counted and not judged); ``frame_loss`` at it (its Meas
  lost before sent, the shadow fed alike: a stock ``bess-hil node --dut`` passes the deviation
  rows); rows it cannot apply (``stuck_estimate`` at the DUT, ``delay`` of a neighbour's Est)
  refused in one line;
* unit checks of the pieces: the JUnit file, the default tolerance against the codec's grid,
  the option refusals.

Each process test is bounded well under 30 s (the node processes' start-up is most of it).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from childproc import wait_for_partial_log
from scenario_files import shortened

from hil_scenarios.loader import load_scenario
from hil_scenarios.node_params import node_params

ROOT = Path(__file__).resolve().parents[1]
BESS_HIL = [sys.executable, "-m", "bus_sim"]
EXAMPLE = ROOT / "examples" / "dut_node.py"
FAULTY = Path(__file__).parent / "external_nodes" / "faulty_dut.py"
BAD_CRC = Path(__file__).parent / "external_nodes" / "bad_crc_node.py"
SECOC = Path(__file__).parent / "external_nodes" / "secoc_dut.py"
DUT = 3
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
ROW = re.compile(r"^(\S+(?: \S+)*?)\s{2,}(pass|fail|n/a)\s{2,}(\S+)\s{2,}(.*)$")


@dataclass
class DutRun:
    returncode: int
    stdout: str
    stderr: str
    log: Path
    junit: Path
    summary: dict
    headline: str
    rows: dict[str, tuple[str, str, str]]  # check -> (result, first tick, detail)
    wall_s: float

    def failed(self) -> dict[str, str]:
        """check -> first tick, of the failed rows."""
        return {name: first for name, (result, first, _) in self.rows.items() if result == "fail"}


@contextlib.contextmanager
def _broker() -> Iterator[str]:
    """A ZeroMQ proxy of the test's own (a thread of this process) on a short ipc path."""
    from bus_sim.zmqbus import Broker

    directory = tempfile.mkdtemp(prefix="dut-", dir="/tmp")
    try:
        with Broker(f"ipc://{directory}/bus") as broker:
            yield broker.channel
    finally:
        shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture
def channel() -> Iterator[str]:
    with _broker() as name:
        yield name


def _table(stdout: str, node: int = DUT) -> tuple[str, dict[str, tuple[str, str, str]]]:
    """The headline and rows of ``node``'s verdict table as printed."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"DUT node {node} "))
    rows = {}
    for line in lines[start + 2 :]:
        found = ROW.match(line)
        if not found:
            break
        rows[found.group(1)] = (found.group(2), found.group(3), found.group(4))
    return lines[start], rows


def _reap(proc: subprocess.Popen, wait_s: float = 5.0) -> None:
    try:
        proc.wait(wait_s)  # a node ends on the simulator's RunEnd
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def _dut_run(tmp_path: Path, channel: str, hours: float, dut: str, *extra: str,
             timeout_s: float = 10.0, stall_s: float | None = None,
             node_args: tuple[str, ...] = (), edit: str = "") -> DutRun:  # fmt: skip
    """Case 1 cut to ``hours`` (``edit``: TOML appended, e.g. ``[security]`` or fault rows),
    stock nodes 1, 2, 4 and ``dut`` as node 3 (``example``, ``bad_crc``, ``faulty:OPTIONS``,
    ``secoc[:OPTIONS]``: the example behind a SecOC endpoint, or ``stock[:OPTIONS]``: ``bess-hil
    node``), judged by ``sim --dut 3`` (``extra``: more options); ``stall_s``: node 3 is
    stopped (SIGSTOP) that long once the run has started."""
    path = shortened("case1", tmp_path, hours, "case1")
    if edit:
        path.write_text(path.read_text(encoding="utf-8") + edit, encoding="utf-8")
    config = tmp_path / "node3.json"
    config.write_text(json.dumps(node_params(load_scenario(path), DUT)), encoding="utf-8")
    bus = ["-i", "zmq", "-c", channel]
    options = dut.split(":")[1:]
    if dut == "bad_crc":
        argv = [sys.executable, str(BAD_CRC), "--node-id", str(DUT), str(path), *bus]
    elif dut.startswith("secoc"):
        argv = [sys.executable, str(SECOC), *options, str(path), str(config), "--interface",
                "zmq", "--channel", channel]  # fmt: skip
    elif dut.startswith("stock"):
        argv = [*BESS_HIL, "node", "--node-id", str(DUT), str(path), *bus, *options]
    else:
        program = [str(EXAMPLE)] if dut == "example" else [str(FAULTY), *options]
        argv = [sys.executable, *program, str(config), "--interface", "zmq", "--channel", channel]
    log, junit, summary = tmp_path / "run.mcap", tmp_path / "dut.xml", tmp_path / "summary.json"
    procs: list[subprocess.Popen] = []
    t0 = time.monotonic()
    try:
        for nid in (1, 2, 4):
            procs.append(subprocess.Popen(
                [*BESS_HIL, "node", "--node-id", str(nid), str(path), *bus, *node_args],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV))  # fmt: skip
        node3 = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                 text=True, env=ENV)  # fmt: skip
        procs.append(node3)
        sim = subprocess.Popen(
            [*BESS_HIL, "sim", str(path), *bus, "-q", "-o", str(log), "--check",
             "--timeout", str(timeout_s), "--startup-timeout", "20", "--dut", str(DUT),
             "--junit", str(junit), "--summary-json", str(summary), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )  # fmt: skip
        procs.append(sim)
        if stall_s is not None:
            wait_for_partial_log(log, timeout_s=20)
            time.sleep(0.2)  # into the run: the log's file is there before Sync(0) is answered
            os.kill(node3.pid, signal.SIGSTOP)
            time.sleep(stall_s)
            os.kill(node3.pid, signal.SIGCONT)
        out, err = sim.communicate(timeout=60)
        wall_s = time.monotonic() - t0
    finally:
        for proc in procs:
            if proc.poll() is None and stall_s is not None:
                os.kill(proc.pid, signal.SIGCONT)
            _reap(proc)
    assert "Traceback" not in err, err
    headline, rows = _table(out)
    return DutRun(sim.returncode, out, err, log, junit, json.loads(summary.read_text()),
                  headline, rows, wall_s)  # fmt: skip


def _logged_verdict(log: Path) -> dict:
    from bus_sim.mcaplog import iter_json

    records = [rec for _, _, rec in iter_json(str(log), "/dut/verdict")]
    assert len(records) == 1, records
    return records[0]


def _findings(log: Path) -> dict[str, int | None]:
    from bus_sim.mcaplog import iter_json

    return {
        rec["detail"]["check"]: rec["detail"]["first_tick"]
        for _, _, rec in iter_json(str(log), "/sim/events")
        if rec["kind"] == "dut_finding" and rec["node"] == DUT
    }


# ------------------------------------------------------------------------------ the example
def test_the_example_node_passes_every_check(tmp_path, channel):
    run = _dut_run(tmp_path, channel, 0.2, "example")
    print(run.headline)
    print("\n".join(f"{k:<18} {v[0]:<5} {v[1]:<5} {v[2]}" for k, v in run.rows.items()))
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.headline.endswith(": PASS"), run.headline
    assert "tolerance 1e-05" in run.headline
    assert not run.failed(), run.failed()
    n = load_scenario(tmp_path / "case1.toml").timing.n_ticks + 1
    for name in ("Est.PowerEstimate", "Est.SocEstimate", "Cmd.PowerSetpoint"):
        result, _, detail = run.rows[name]
        assert result == "pass" and detail.startswith(f"max 0 at tick 0 over {n} ticks"), detail
    for name in ("boot-up", "start", "heartbeat", "missing", "late", "order", "liveness",
                 "rejected: crc", "rejected: stale"):  # fmt: skip
        assert run.rows[name][0] == "pass", (name, run.rows[name])
    assert run.rows["rejected: mac"][0] == "n/a" and run.rows["stop"][0] == "n/a"
    # the log: the verdict, no finding, the reference of every tick
    logged = _logged_verdict(run.log)
    assert logged["ok"] is True and logged["node"] == DUT and logged["tolerance"] == 1e-5
    assert [c["check"] for c in logged["checks"]] == list(run.rows)
    assert _findings(run.log) == {}
    from bus_sim.conformance.verdict import read_log

    _, reference = read_log(str(run.log))
    assert sorted(reference[DUT]["PowerSetpoint"]) == list(range(n))
    # --junit: one test case per check, none failed; --summary-json: the verdict
    suite = ET.parse(run.junit).getroot().find("testsuite")
    assert suite is not None and suite.get("failures") == "0"
    assert [c.get("name") for c in suite.iter("testcase")] == list(run.rows)
    assert run.summary["dut"][0]["ok"] is True and run.summary["exit_code"] == 0
    assert run.wall_s < 30, run.wall_s


@pytest.fixture(scope="module")
def offset_run(tmp_path_factory) -> DutRun:
    """Node 3: the example with every Est 1e-3 off (its PowerEstimate)."""
    with _broker() as name:
        return _dut_run(tmp_path_factory.mktemp("offset"), name, 0.1, "faulty:--est-offset:0.001")


def test_report_draws_the_dut_against_the_reference(offset_run, tmp_path):
    run = offset_run
    assert run.returncode == 1 and "Est.PowerEstimate" in run.failed()
    report = subprocess.run(
        [*BESS_HIL, "report", str(run.log), "-o", str(tmp_path / "rep")],
        capture_output=True, text=True, timeout=60, env=ENV,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    index = (tmp_path / "rep" / "index.md").read_text()
    assert (tmp_path / "rep" / "dut.png").stat().st_size > 10_000
    assert "](dut.png)" in index and f"DUT node {DUT} (lockstep" in index


# ------------------------------------------------------------------------------ broken nodes
@pytest.fixture(scope="module")
def bad_crc_run(tmp_path_factory) -> DutRun:
    """Node 3 with its CRC over the data ID big-endian, and stock node 1, both judged."""
    with _broker() as name:
        return _dut_run(tmp_path_factory.mktemp("bad_crc"), name, 0.1, "bad_crc", "--dut", "1")


def test_a_crc_over_the_data_id_big_endian_fails_rejected_crc_at_tick_0(bad_crc_run):
    run = bad_crc_run
    print(run.headline)
    assert run.returncode == 1, run.stdout + run.stderr
    assert run.failed() == {"rejected: crc": "0"}, run.rows
    result, first, detail = run.rows["rejected: crc"]
    assert detail.startswith("bad_crc ") and "first: Est answering tick 0" in detail, detail
    assert run.rows["Est.PowerEstimate"][0] == "n/a"  # nothing taken to compare
    assert _findings(run.log) == {"rejected: crc": 0}
    failure = ET.parse(run.junit).getroot().find(".//testcase[@name='rejected: crc']/failure")
    assert failure is not None and failure.get("message", "").startswith("first tick 0: bad_crc")


def test_several_duts_are_judged_each_on_its_own(bad_crc_run):
    """--dut 1 --dut 3: stock node 1 passes (the reference's own code), node 3 with the bad
    CRC fails; one table, one logged verdict and one JUnit suite each."""
    from bus_sim.conformance.verdict import read_log

    run = bad_crc_run
    assert run.returncode == 1
    head1, rows1 = _table(run.stdout, 1)
    assert head1.endswith(": PASS") and rows1["Est.PowerEstimate"][2].startswith("max 0 ")
    assert run.failed() == {"rejected: crc": "0"}
    verdicts, _ = read_log(str(run.log))
    assert sorted((v.node, v.ok) for v in verdicts) == [(1, True), (3, False)]
    suites = ET.parse(run.junit).getroot().findall("testsuite")
    assert sorted(x.get("name", "") for x in suites) == [
        "bess-hil DUT node 1",
        "bess-hil DUT node 3",
    ]


@pytest.mark.wallclock
def test_a_node_stalled_4_s_fails_late_and_liveness_at_the_stall(tmp_path, channel):
    # 6 h (2161 ticks): once the stalled node is declared lost the run goes on at full
    # speed without it, and must still be running when the node wakes 4 s after its stall;
    # a reply window of 0.75 s: the 3 silent ticks that declare it lost take about 2.3 s of
    # the 4 (with 1 s a loaded machine's slower ticks could outlast the stall)
    run = _dut_run(tmp_path, channel, 6.0, "example", timeout_s=0.75, stall_s=4.0)
    print(run.headline)
    print("\n".join(f"{k:<18} {v[0]:<5} {v[1]:<5} {v[2]}" for k, v in run.rows.items()))
    assert run.returncode == 1, run.stdout + run.stderr
    failed = run.failed()
    assert {"late", "liveness", "rejected: stale"} <= set(failed), run.rows
    stall = int(failed["liveness"])  # the first tick it was silent
    assert stall > 0 and int(failed["late"]) == stall, failed
    assert run.rows["liveness"][2].startswith("declared lost at tick "), run.rows["liveness"]
    assert "rejoined at tick" in run.rows["liveness"][2]
    # its NMT life was the contract's: stopped, reset, started; after the rejoin it is again
    # the reference bit for bit
    for name in ("stop", "reset", "start", "boot-up", "order", "rejected: crc"):
        assert run.rows[name][0] == "pass", (name, run.rows[name])
    assert run.rows["Est.PowerEstimate"][0] == "pass", run.rows["Est.PowerEstimate"]
    assert run.wall_s < 45, run.wall_s


def test_an_est_off_the_reference_fails_the_deviation_at_tick_0(offset_run):
    run = offset_run
    print(run.headline)
    assert run.returncode == 1
    assert run.failed() == {"Est.PowerEstimate": "0"}, run.rows
    detail = run.rows["Est.PowerEstimate"][2]
    assert "over the tolerance 1e-05" in detail and "max 0.001 " in detail, detail
    assert run.rows["Cmd.PowerSetpoint"][0] == "pass"  # its Cmd is the reference's


def test_the_tolerance_is_settable(tmp_path, channel):
    run = _dut_run(tmp_path, channel, 0.05, "faulty:--est-offset:0.001", "--tolerance", "2e-3")
    assert run.returncode == 0, run.stdout
    assert "tolerance 0.002" in run.headline and run.rows["Est.PowerEstimate"][0] == "pass"


def test_a_node_that_never_obeys_start_fails_start_at_tick_0(tmp_path, channel):
    run = _dut_run(tmp_path, channel, 0.05, "faulty:--ignore-start", timeout_s=0.3)
    print(run.headline)
    assert run.returncode == 1
    failed = run.failed()
    assert failed["start"] == "0" and failed["missing"] == "0", run.rows
    detail = run.rows["start"][2]
    assert detail.startswith("the start-up's Start: no answer to Sync(0); still pre-operational")
    assert failed["liveness"] == "0"
    assert _findings(run.log)["start"] == 0


def test_a_node_that_sends_cmd_before_est_fails_order_at_tick_0(tmp_path, channel):
    run = _dut_run(tmp_path, channel, 0.05, "faulty:--cmd-first")
    assert run.returncode == 1
    assert run.failed()["order"] == "0", run.rows
    assert run.rows["order"][2].startswith("Est(0) after Cmd(0): Cmd must be the node's last")


# ------------------------------------------------------------------------------ modes
@pytest.mark.wallclock
def test_in_real_time_the_example_passes_and_the_deviation_is_not_judged(tmp_path, channel):
    rt = ("--realtime", "--cycle-ms", "50")
    run = _dut_run(tmp_path, channel, 0.1, "example", *rt, node_args=rt)
    assert run.returncode == 0, (run.failed(), run.stdout + run.stderr)
    assert run.headline.startswith(f"DUT node {DUT} (realtime;") and run.headline.endswith("PASS")
    for name in ("Est.PowerEstimate", "Est.SocEstimate", "Cmd.PowerSetpoint"):
        assert run.rows[name][0] == "n/a" and run.rows[name][2].startswith("real time"), name
    assert run.rows["late"] == ("pass", "-", "none after Sync(k+1)")
    assert run.rows["missing"][0] == run.rows["heartbeat"][0] == "pass"


def test_bounds_only_judges_another_algorithm_on_the_bounds_not_the_reference(tmp_path, channel):
    """An Est 1e-3 off the reference passes --bounds-only in 0.2 h (the funnel holds; the
    consensus errors are n/a before the settled window); its funnel row is the log's."""
    from bus_sim.analysis.outcome import evaluate_log
    from bus_sim.conformance.bounds import node_bounds

    run = _dut_run(tmp_path, channel, 0.2, "faulty:--est-offset:0.001", "--bounds-only")
    assert run.returncode == 0, run.stdout
    assert "another algorithm, judged on the paper's bounds" in run.headline
    assert run.rows["Est.PowerEstimate"][0] == "n/a"
    assert run.rows["Est.PowerEstimate"][2].startswith(
        "--bounds-only (another algorithm): max 0.001"
    )
    assert run.rows["funnel"][0] == "pass"
    assert run.rows["power error"][0] == run.rows["SoC error"][0] == "n/a"
    outcome = evaluate_log(str(run.log))
    assert outcome.logged is not None
    from_log = node_bounds(outcome.trace, outcome.logged.scenario, DUT)
    assert [(c.name, c.result, c.when, c.detail) for c in from_log] == [
        (name, *run.rows[name]) for name in ("funnel", "power error", "SoC error")
    ]


def test_bounds_rows_pass_the_reference_and_fail_an_estimate_off_by_more_than_the_bound():
    import dataclasses

    from bus_sim.conformance.bounds import node_bounds
    from bus_sim.reference.runner import simulate
    from hil_scenarios import shipped

    scenario = load_scenario(shipped("case1"))
    trace = simulate(scenario, "fixed")
    rows = {c.name: c for c in node_bounds(trace, scenario, DUT)}
    assert {name: c.result for name, c in rows.items()} == dict.fromkeys(
        ("funnel", "power error", "SoC error"), "pass"
    ), rows
    phat = trace.phat.copy()
    late = trace.t >= 6.0
    phat[late, trace.node_ids.index(DUT)] += 0.02  # 4 x the bound, from t = 6 h
    rows = {c.name: c for c in node_bounds(dataclasses.replace(trace, phat=phat), scenario, DUT)}
    first = int(round(float(trace.t[late][0]) / scenario.timing.period_h))
    assert rows["power error"].result == "fail" and rows["power error"].first_tick == first
    assert rows["SoC error"].result == "pass"


# ------------------------------------------------------------------------------ the pieces
def test_the_default_tolerance_is_one_step_of_the_codec_grid():
    from bus_sim.conformance import DEFAULT_TOLERANCE
    from dbc.codec import get_codec

    codec = get_codec()
    wanted = {("Est", "PowerEstimate"), ("Est", "SocEstimate"), ("Cmd", "PowerSetpoint")}
    scales = {
        sig.scale
        for kind, msg in codec.messages.items()
        for sig in msg.signals
        if (kind, sig.name) in wanted
    }
    assert scales == {DEFAULT_TOLERANCE}


def test_junit_has_one_case_per_check_and_marks_failures_and_skips(tmp_path):
    from bus_sim.conformance.junit import write_junit
    from bus_sim.conformance.verdict import FAIL, NA, PASS, Check, DutVerdict

    verdicts = [
        DutVerdict(2, "lockstep", 1e-5, False, [Check("a", PASS), Check("b", FAIL, 7, "x")]),
        DutVerdict(3, "lockstep", 1e-5, False, [Check("a", NA, None, "why")]),
    ]
    path = tmp_path / "j.xml"
    write_junit(str(path), verdicts, "case1")
    root = ET.parse(path).getroot()
    assert (root.get("tests"), root.get("failures"), root.get("skipped")) == ("3", "1", "1")
    suites = root.findall("testsuite")
    assert [s.get("name") for s in suites] == ["bess-hil DUT node 2", "bess-hil DUT node 3"]
    failure = suites[0].find("testcase[@name='b']/failure")
    assert failure is not None and failure.get("message") == "first tick 7: x"
    assert suites[1].find("testcase/skipped") is not None
    assert not (tmp_path / "j.partial.xml").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--dut", "9"], "--dut 9: not a node of case1"),
        (["--tolerance", "1e-3"], "--tolerance: only with --dut N"),
        (["--junit", "x.xml"], "--junit: only with --dut N"),
        (["--bounds-only"], "--bounds-only: only with --dut N"),
        (["--dut", "3", "--tolerance", "nan"], "not a finite number"),
    ],
)
def test_bad_dut_options_are_one_line_before_the_run(tmp_path, argv, message):
    done = subprocess.run(
        [*BESS_HIL, "sim", str(shortened("case1", tmp_path, 0.05)), "-o",
         str(tmp_path / "x.mcap"), "-i", "zmq", "-c", f"ipc://{tmp_path}/none", *argv],
        capture_output=True, text=True, timeout=60, env=ENV,
    )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr


# ------------------------------------------------------------------------------ SecOC
CLASSIC = '\n[security]\nprofile = "classic"\n'


def test_the_example_behind_a_secoc_endpoint_passes_every_check(tmp_path, channel):
    """The shadow reads the wire through node 3's own endpoint (its key share), the
    simulator verifies node 3's frames: the example under the classic profile is the reference
    on the decoded signals (deviation 0) and no frame of it is refused."""
    run = _dut_run(tmp_path, channel, 0.05, "secoc", edit=CLASSIC)
    print(run.headline)
    print("\n".join(f"{k:<18} {v[0]:<5} {v[1]:<5} {v[2]}" for k, v in run.rows.items()))
    assert run.returncode == 0, run.stdout + run.stderr
    assert not run.failed() and run.headline.endswith(": PASS"), run.rows
    assert run.rows["rejected: mac"] == ("pass", "-", "none"), run.rows["rejected: mac"]
    n = load_scenario(tmp_path / "case1.toml").timing.n_ticks + 1
    for name in ("Est.PowerEstimate", "Est.SocEstimate", "Cmd.PowerSetpoint"):
        assert run.rows[name][2].startswith(f"max 0 at tick 0 over {n} ticks"), run.rows[name]


def test_a_wrong_mac_fails_rejected_mac_at_tick_0(tmp_path, channel):
    run = _dut_run(tmp_path, channel, 0.05, "secoc:--bad-mac", edit=CLASSIC)
    print(run.headline)
    assert run.returncode == 1, run.stdout + run.stderr
    assert run.failed() == {"rejected: mac": "0"}, run.rows
    detail = run.rows["rejected: mac"][2]
    assert detail.startswith("bad_mac ") and "(Est " in detail, detail
    assert "first: Est answering tick 0" in detail, detail
    assert run.rows["Est.PowerEstimate"][0] == "n/a"  # no Est of it taken
    assert run.rows["Cmd.PowerSetpoint"][0] == "pass"  # its Cmd is verified and the reference's
    assert _findings(run.log) == {"rejected: mac": 0}


# ------------------------------------------------------------------------------ faults
def _fault_row(kind: str, t_start_h: float = 0.0, **params) -> str:
    rows = "".join(f"{k} = {json.dumps(v)}\n" for k, v in params.items())
    return f'\n[[faults]]\nkind = "{kind}"\nnode = {DUT}\nt_start_h = {t_start_h}\n{rows}'


def test_the_simulator_damages_the_duts_est_and_the_example_still_passes(tmp_path, channel):
    """bad_crc on node 3's Est (half of them) and a reboot at 0.02 h, applied by the
    simulator: the damaged frames are counted and not held against the DUT; the reset is
    the simulator's NMT command, fed to the shadow alike."""
    edit = _fault_row("bad_crc", rate=0.5, seed=7, messages=["Est"])
    edit += f'\n[[faults]]\nkind = "reboot"\nnode = {DUT}\nt_start_h = 0.02\n'
    run = _dut_run(tmp_path, channel, 0.05, "example", edit=edit)
    print(run.headline)
    print("\n".join(f"{k:<18} {v[0]:<5} {v[1]:<5} {v[2]}" for k, v in run.rows.items()))
    assert run.returncode == 0, run.stdout + run.stderr
    assert not run.failed(), run.rows
    counts = run.summary["dut_faults"][str(DUT)]
    n = load_scenario(tmp_path / "case1.toml").timing.n_ticks + 1
    assert 0.3 * n < counts["bad_crc/Est"] < 0.7 * n and counts["reboot/Nmt"] == 1, counts
    assert f"faults the simulator applied at DUT {DUT}: bad_crc/Est " in run.stdout
    crc = run.rows["rejected: crc"]
    assert crc[0] == "pass" and f"{counts['bad_crc/Est']} damaged by the simulator" in crc[2], crc
    assert run.rows["rejected: counter"][0] == "pass", run.rows["rejected: counter"]
    assert run.rows["reset"][0] == "pass" and run.rows["boot-up"][2].endswith("(1 resets sent)")
    ticks = int(run.rows["Est.PowerEstimate"][2].split(" over ")[1].split()[0])
    # every Est the simulator took is compared: all but the damaged ones and those the
    # receivers' rule drops right after a damaged one
    assert n - counts["bad_crc/Est"] - 3 <= ticks <= n - counts["bad_crc/Est"], ticks
    assert run.rows["Est.PowerEstimate"][2].startswith("max 0 ")


def test_a_loss_of_the_simulators_meas_to_the_dut_is_fed_to_the_shadow_alike(tmp_path, channel):
    """frame_loss at node 3 (30 %), a stock node as DUT started with --dut (it applies none of
    the rows): the simulator loses Meas frames to it before they are sent, the shadow misses
    the same ones, so the DUT is the reference (deviation 0)."""
    edit = _fault_row("frame_loss", t_start_h=0.01, rate=0.3, seed=3)
    run = _dut_run(tmp_path, channel, 0.05, "stock:--dut", edit=edit)
    print(run.headline)
    assert run.returncode == 0, run.stdout + run.stderr
    assert not run.failed(), run.rows
    counts = run.summary["dut_faults"][str(DUT)]
    assert counts["frame_loss/Meas"] > 0, counts
    assert "warning: faults[0] frame_loss at DUT 3: the simulator loses its Meas" in run.stderr
    for name in ("Est.PowerEstimate", "Est.SocEstimate", "Cmd.PowerSetpoint"):
        assert run.rows[name][0] == "pass" and run.rows[name][2].startswith("max 0 "), name


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_fault_row("stuck_estimate"), "--dut with faults[0] stuck_estimate at DUT 3: a fault "
         "of the node's own behaviour"),
        ('\n[[faults]]\nkind = "delay"\nnode = 2\nt_start_h = 0.0\nticks = 2\n',
         "--dut with faults[0] delay at DUT 3: a device under test takes its neighbours' Est"),
    ],
)  # fmt: skip
def test_rows_the_simulator_cannot_apply_at_a_dut_are_refused(tmp_path, edit, message):
    path = shortened("case1", tmp_path, 0.05)
    path.write_text(path.read_text() + edit)
    done = subprocess.run(
        [*BESS_HIL, "sim", str(path), "-o", str(tmp_path / "x.mcap"), "-i", "zmq", "-c",
         f"ipc://{tmp_path}/none", "--dut", "3"],
        capture_output=True, text=True, timeout=60, env=ENV,
    )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
