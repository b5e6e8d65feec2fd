"""An adversarial pass over the command-line options and outputs of run, sim, node, simulate,
dbc, export, replay, report and rerun: contradicting options, extreme numbers, outputs that are
directories, inputs that are outputs (under another name too), unwritable paths.

Every crafted combination ends in one of three ways, never in a traceback:

- ``refuse``: exit 2 and exactly one error line on stderr (warnings aside) containing a needle
  that names the option or the problem;
- ``starts``: the option checks pass and the run (or the node's bus) is reached -- these tests
  stop it right there, so nothing runs for long;
- ``ok``: a quick command that completes with exit 0 (optionally printing a needle).

Counts when the pass was added: 97 combinations tried; 64 handled before as here, 3 more
refused before in one line for another reason (``# improved``: now before the run, naming the
option); 29 not handled before (``# fixed``: rc 0 with an option ignored or an input or the
log overwritten, or a run started); 2 are hazards of export's new partial file (``# new``).
"""

from __future__ import annotations

import os

import pytest
from runstop import RunStarted as _Started
from runstop import block_runs
from scenario_files import shortened

from bus_sim.cli import main
from hil_scenarios import shipped


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """A short scenario and its run log, made once; every case gets its own copies."""
    d = tmp_path_factory.mktemp("hostile_opts")
    s = shortened("case1", d, 0.02, "s")
    log = d / "log.mcap"
    assert main(["run", str(s), "-q", "-o", str(log)]) == 0
    return s.read_text(encoding="utf-8"), log.read_bytes()


@pytest.fixture
def box(tmp_path, pristine):
    """A sandbox per case (a case that overwrites something spoils no other): the scenario
    under several names, the run log, directories, links."""
    d = tmp_path
    text, log_bytes = pristine
    s = d / "s.toml"
    s.write_text(text, encoding="utf-8")
    (d / "s.mcap").write_text(text, encoding="utf-8")  # a scenario with a log's name
    (d / "s.csv").write_text(text, encoding="utf-8")  # ... with a time series' name
    log = d / "log.mcap"
    log.write_bytes(log_bytes)
    (d / "dir").mkdir()
    (d / "dir.mcap").mkdir()
    (d / "dir.csv").mkdir()
    (d / "xp.partial.mcap").mkdir()  # where the run log xp.mcap would be written first
    (d / "o.partial.blf").mkdir()
    (d / "afile").write_text("not a directory\n")
    (d / "link.mcap").symlink_to("s.toml")
    (d / "loglink.blf").symlink_to("log.mcap")
    os.link(log, d / "loghard.mcap")
    (d / "in.partial.mcap").write_bytes(log_bytes)
    return {
        "t": str(d),
        "s": str(s),
        "smcap": str(d / "s.mcap"),
        "scsv": str(d / "s.csv"),
        "log": str(log),
        "dotlog": os.path.join(str(d), ".", "log.mcap"),
        "dir": str(d / "dir"),
        "dmcap": str(d / "dir.mcap"),
        "dcsv": str(d / "dir.csv"),
        "afile": str(d / "afile"),
        "link": str(d / "link.mcap"),
        "loglink": str(d / "loglink.blf"),
        "loghard": str(d / "loghard.mcap"),
        "inpartial": str(d / "in.partial.mcap"),
        "event": str(shipped("case1_event")),
        "attack": str(shipped("case1_attack")),
    }


#: Cases refused inside bus_sim.runners.run (before it starts anything): the runner is real.
REAL_RUNNER = {"run-processes-simbus", "run-realtime-simbus", "run-bus-kwargs-simbus",
               "run-event-virtual", "run-attack-virtual"}  # fmt: skip


@pytest.fixture
def no_run(monkeypatch):
    block_runs(monkeypatch)


def refuse(needle: str):
    return ("refuse", needle)


STARTS = ("starts", None)


def ok(needle: str | None = None):
    return ("ok", needle)


# (id, argv with {placeholders} of the sandbox, expectation)
CASES = [
    # ---- run: outputs
    ("run-o-dir", "run {s} -q -o {dmcap}", refuse("is a directory")),
    ("run-o-missing-dir", "run {s} -q -o {t}/no/such/x.mcap", refuse("does not exist")),
    ("run-o-under-a-file", "run {s} -q -o {afile}/x.mcap", refuse("is a file, not a directory")),
    ("run-o-not-mcap", "run {s} -q -o {t}/x.blf", refuse("written as .mcap")),
    ("run-o-is-scenario", "run {smcap} -q -o {smcap}", refuse("is the scenario")),  # fixed
    ("run-o-links-scenario", "run {s} -q -o {link}", refuse("is the scenario")),  # fixed
    ("run-o-partial-dir", "run {s} -q -o {t}/xp.mcap", refuse("xp.partial.mcap is a directory")),  # improved
    ("run-summary-dir", "run {s} -q -o {t}/a.mcap --summary-json {dir}", refuse("is a directory")),
    ("run-summary-is-log", "run {s} -q -o {t}/a.mcap --summary-json {t}/a.mcap",
     refuse("is the run log")),  # fixed
    ("run-summary-is-partial", "run {s} -q -o {t}/a.mcap --summary-json {t}/a.partial.mcap",
     refuse("the run log's partial")),  # fixed
    ("run-summary-is-scenario", "run {s} -q -o {t}/a.mcap --summary-json {s}",
     refuse("is the scenario")),  # fixed
    # ---- run: numbers and contradictions
    ("run-duration-0", "run {s} -q --duration-h 0 -o {t}/r.mcap", refuse("argument --duration-h")),
    ("run-duration-beyond", "run {s} -q --duration-h 5 -o {t}/r.mcap", refuse("--duration-h 5: at most")),
    ("run-timeout-inf", "run {s} -q --timeout inf -o {t}/r.mcap", refuse("not a finite number")),
    ("run-processes-simbus", "run {s} -q --processes --realtime -i simbus -b 250000 -o {t}/r.mcap", refuse("-i simbus: python-can bus options (bitrate)")),
    ("run-realtime-simbus", "run {s} -q --realtime -i simbus -b 250000 -o {t}/r.mcap", refuse("-i simbus:")),
    ("run-broker-without-zmq", "run {s} -q --broker -o {t}/r.mcap", refuse("--broker")),  # fixed
    ("run-remote-port-without-remote", "run {s} -q --remote-port 5000 -o {t}/r.mcap",
     refuse("--remote-port 5000")),  # fixed
    ("run-sync-timeout-lockstep", "run {s} -q --sync-timeout 5 -o {t}/r.mcap", refuse("--sync-timeout 5")),  # fixed
    ("run-sync-timeout-nan", "run {s} -q --processes --sync-timeout nan -o {t}/r.mcap",
     refuse("--sync-timeout nan")),
    ("run-bus-kwargs-simbus", "run {s} -q --bus-kwargs x=1 -o {t}/r.mcap", refuse("-i simbus")),
    ("run-time-scale-lockstep", "run {s} -q --time-scale 100 -o {t}/r.mcap", refuse("only a --realtime run")),
    ("run-time-scale-tiny", "run {s} -q --realtime --time-scale 1e-9 -o {t}/r.mcap",
     refuse("1 ms .. 1 h")),  # fixed
    ("run-time-scale-huge", "run {s} -q --realtime --time-scale 1e6 -o {t}/r.mcap",
     refuse("1 ms .. 1 h")),  # fixed
    ("run-cycle-vs-scale", "run {s} -q --realtime --cycle-ms 10 --time-scale 50 -o {t}/r.mcap",
     refuse("disagree")),  # fixed
    ("run-cycle-below-1ms", "run {s} -q --realtime --cycle-ms 0.5 -o {t}/r.mcap", refuse("--cycle-ms")),  # fixed
    ("run-key-file-no-security", "run {s} -q --key-file {t}/none.keys -o {t}/r.mcap",
     refuse("no [security] profile")),  # fixed
    ("run-event-linear", "run {event} -q --estimator linear -o {t}/r.mcap", refuse("needs the ppc")),  # fixed
    ("run-event-virtual", "run {event} -q -i virtual -o {t}/r.mcap", refuse("est = 'event'")),
    ("run-attack-virtual", "run {attack} -q -i virtual --key-file {t}/none.keys -o {t}/r.mcap",
     refuse("no such key file")),  # SecOC runs on virtual: the missing key file is refused
    ("run-realtime-cycle", "run {s} -q -o {t}/rt.mcap --realtime --cycle-ms 10", STARTS),
    ("run-realtime-both-agree", "run {s} -q -o {t}/rt.mcap --realtime --cycle-ms 10 "
     "--time-scale 1000", STARTS),
    ("run-estimator-linear", "run {s} -q -o {t}/lin.mcap --estimator linear", STARTS),
    ("run-key-file-security", "run {attack} -q -o {t}/k.mcap --key-file {t}/none.keys", STARTS),
    # ---- sim
    ("sim-o-dir", "sim {s} -o {dmcap}", refuse("is a directory")),
    ("sim-o-partial-dir", "sim {s} -o {t}/xp.mcap", refuse("xp.partial.mcap is a directory")),  # improved
    ("sim-echoing", "sim {s} -o {t}/u.mcap -i udp_multicast", refuse("udp_multicast")),
    ("sim-startup-0", "sim {s} --startup-timeout 0", refuse("--startup-timeout")),
    ("sim-key-file", "sim {s} --key-file k", refuse("no [security] profile")),
    ("sim-estimator", "sim {s} --estimator linear", refuse("unrecognized arguments")),
    # ---- node
    ("node-not-a-node", "node --node-id 9 {s}", refuse("--node-id 9")),
    ("node-id-0", "node --node-id 0 {s}", refuse("argument --node-id")),
    ("node-sync-timeout-neg", "node --node-id 1 {s} --sync-timeout -1", refuse("--sync-timeout")),
    ("node-time-scale-lockstep", "node --node-id 1 {s} --time-scale 100",
     refuse("only a --realtime node")),  # fixed
    ("node-cycle-vs-scale", "node --node-id 1 {s} --realtime --cycle-ms 10 --time-scale 50",
     refuse("disagree")),  # fixed
    ("node-time-scale-tiny", "node --node-id 1 {s} --realtime --time-scale 1e-9",
     refuse("1 ms .. 1 h")),  # fixed
    ("node-event-linear", "node --node-id 1 {event} --estimator linear", refuse("linear")),  # improved
    ("node-realtime", "node --node-id 1 {s} --realtime --cycle-ms 10", STARTS),
    # ---- simulate
    ("simulate-o-mcap", "simulate {s} -o {t}/x.mcap", refuse(".csv or .npz")),
    ("simulate-o-dir", "simulate {s} -o {dcsv}", refuse("is a directory")),
    ("simulate-o-is-scenario", "simulate {scsv} -o {scsv}", refuse("is the scenario")),  # fixed
    ("simulate-summary-is-series", "simulate {s} -o {t}/ts.csv --summary-json {t}/ts.csv",
     refuse("is the time series")),  # fixed
    ("simulate-continuous-pt", "simulate {s} --mode continuous --estimator prescribed_time",
     refuse("prescribed_time")),
    ("simulate-event-linear", "simulate {event} --estimator linear --duration-h 0.5",
     refuse("needs the ppc")),  # fixed
    ("simulate-unwritable", "simulate {s} -o /proc/ts.csv", refuse("cannot write")),
    ("simulate-duration-beyond", "simulate {s} --duration-h 5", refuse("--duration-h 5")),
    ("simulate-ok", "simulate {s}", ok("case1")),
    # ---- dbc
    ("dbc-nodes-0", "dbc --nodes 0", refuse("--nodes 0")),
    ("dbc-bitrate-2M", "dbc --bitrate 2000000 --nodes 2", refuse("--bitrate 2000000")),
    ("dbc-tick-underflow", "dbc --tick-ms 5e-324 --nodes 2", refuse("tick")),
    ("dbc-write-dir", "dbc --write {dir}", refuse("Is a directory")),
    ("dbc-write-missing-dir", "dbc --write {t}/no/such/x.dbc", refuse("cannot write the DBC")),
    ("dbc-write-tick-0", "dbc --write {t}/w.dbc --tick-ms 0", refuse("--write takes no")),  # fixed
    ("dbc-write-bitrate-0", "dbc --write {t}/w.dbc --bitrate 0", refuse("--write takes no")),  # fixed
    ("dbc-scenario-and-nodes", "dbc {s} --nodes 4", refuse("not both")),
    ("dbc-profile-bitrate-alone", "dbc --profile fd --bitrate 500000",
     refuse("need a SCENARIO or --nodes")),  # fixed
    ("dbc-not-toml", "dbc {log}", refuse("log.mcap")),
    ("dbc-profile-nodes", "dbc --profile fd --nodes 4", ok("Bus load of nodes 1..4")),  # fixed
    ("dbc-profile-scenario", "dbc --profile classic {s}",
     ok("SecOC profile classic (--profile; the scenario's: off)")),  # fixed
    # ---- export
    ("export-out-dir", "export {log} {dir}", refuse("is a directory")),
    ("export-out-is-log", "export {log} {log}", refuse("is the input")),
    ("export-out-dot-log", "export {log} {dotlog}", refuse("is the input")),
    ("export-out-symlink", "export {log} {loglink}", refuse("is the input")),  # fixed
    ("export-out-hardlink", "export {log} {loghard}", refuse("is the input")),  # fixed
    ("export-partial-is-input", "export {inpartial} {t}/in.mcap", refuse("is the input")),  # new
    ("export-partial-dir", "export {log} {t}/o.blf", refuse("o.partial.blf is a directory")),  # new
    ("export-unknown-suffix", "export {log} {t}/out.xyz", refuse("no writer for .xyz")),
    ("export-decoded-compact", "export {log} {t}/out.csv --decoded --compact",
     refuse("choose one")),  # fixed
    ("export-decoded-mcap", "export {log} {t}/out.mcap --decoded", refuse("--decoded writes CSV")),
    ("export-stop-before-start", "export {log} {t}/o1.blf --start 10 --stop 5",
     refuse("--stop 5 is before --start 10")),  # fixed
    ("export-unwritable", "export {log} /proc/out.blf", refuse("cannot write")),
    ("export-input-dir", "export {dir} {t}/o2.blf", refuse("is a directory")),
    ("export-input-scenario", "export {s} {t}/o3.blf", refuse("unknown log format")),
    ("export-ok", "export {log} {t}/ok.blf", ok()),
    # ---- replay
    ("replay-speed-0", "replay {log} --speed 0", refuse("--speed")),
    ("replay-loop-0", "replay {log} --loop 0", refuse("--loop")),
    ("replay-max-and-speed", "replay {log} --max --speed 2", refuse("not allowed with")),
    ("replay-dir", "replay {dir}", refuse("is a directory")),
    ("replay-stop-before-start", "replay {log} --max --start 5 --stop 2", refuse("--stop 2")),
    ("replay-bad-interface", "replay {log} --max -i nosuch", refuse("nosuch")),
    # ---- report
    ("report-o-is-log", "report {log} -o {log}", refuse("not a directory")),
    ("report-o-file", "report {log} -o {afile}", refuse("not a directory")),
    ("report-bad-format", "report {log} -o {t}/r --format bmp", refuse("bmp")),
    ("report-not-a-log", "report {afile} -o {t}/r2", refuse("afile")),
    # ---- rerun
    ("rerun-dir", "rerun {dir}", refuse("dir")),
    ("rerun-scenario", "rerun {s}", refuse("not an MCAP file")),
    ("rerun-missing", "rerun {t}/no/such.mcap", refuse("no such file")),
]  # fmt: skip


@pytest.mark.parametrize(("case", "argv", "expect"), CASES, ids=[c[0] for c in CASES])
def test_hostile_option(box, capsys, request, case, argv, expect):
    if case not in REAL_RUNNER:
        request.getfixturevalue("no_run")
    args = [part.format(**box) for part in argv.split()]
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse
        rc = exc.code
    except _Started:
        rc = "started"
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    kind, needle = expect
    if kind == "starts":
        assert rc == "started", err
        return
    if kind == "ok":
        assert rc == 0, err
        if needle:
            assert needle in out
        return
    assert rc == 2, (rc, err)
    lines = [line for line in err.strip().splitlines() if "warning:" not in line]
    assert len(lines) == 1, err
    assert "error: " in lines[0], lines[0]
    assert needle in lines[0], lines[0]


def test_the_pass_is_large_enough():
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)
