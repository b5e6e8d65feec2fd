"""Bad input of issue 13: every scenario field and fault parameter range-checked where it is
read (against the DBC's signal ranges and the machine), CLI numbers finite and in range, output
paths checked before anything is written, an earlier log never truncated, names kept inside
the output folder. Each case: one line on stderr naming the field, exit code 2, no traceback."""

from __future__ import annotations

import errno
import io
import math
import os
from pathlib import Path

import pytest
from test_bad_input import _one_error_line as one_error_line

from bus_sim.cli import main
from dbc.errors import ResourceError, ScenarioError
from hil_scenarios import shipped
from hil_scenarios.limits import MAX_SUBSTEPS, period_range_s, power_range
from hil_scenarios.loader import load_scenario, loads_scenario

CASE1 = shipped("case1").read_text()


def _one_error_line(capsys, *needles: str) -> str:
    return one_error_line(capsys, *needles, warnings=True)


def _main(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own errors exit
        return int(exc.code)


def _scenario(tmp_path: Path, text: str, name: str = "s") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _with(old: str, new: str, base: str = CASE1) -> str:
    assert old in base
    return base.replace(old, new, 1)


def _fault(body: str) -> str:
    return CASE1 + "\n[[faults]]\n" + body + "\n"


SHORT = _with("duration_h = 10.0", "duration_h = 0.2")  # 72 ticks

# ---- scenario fields and fault parameters ---------------------------------------------------

BAD_SCENARIOS = [
    # (id, scenario text, field named, reason text)
    ("rate-2", _fault('kind = "frame_loss"\nt_start_h = 1\nrate = 2'), "faults[0].rate", "outside"),
    ("rate-str", _fault('kind = "frame_loss"\nt_start_h = 1\nrate = "abc"'), "faults[0].rate",
     "expected a number"),
    ("rate-nan", _fault('kind = "frame_loss"\nt_start_h = 1\nrate = nan'), "faults[0].rate",
     "nan is outside"),
    ("rate-1", _fault('kind = "frame_loss"\nt_start_h = 1\nrate = 1.0'), "faults[0].rate", "node_loss"),
    ("rate-missing", _fault('kind = "frame_loss"\nt_start_h = 1'), "faults[0].rate", "missing"),
    ("seed-neg", _fault('kind = "frame_loss"\nt_start_h = 1\nrate = 0.1\nseed = -1'),
     "faults[0].seed", "-1 is outside"),
    ("seed-float", _fault('kind = "corrupt"\nt_start_h = 1\nseed = 1.5'), "faults[0].seed",
     "expected an integer"),
    ("rat", _fault('kind = "frame_loss"\nt_start_h = 1\nrat = 0.05'), "faults[0].rat",
     "did you mean 'rate'?"),
    ("probability", _fault('kind = "frame_loss"\nt_start_h = 1\nrate = 0.1\nprobability = 0.9'),
     "faults[0].probability", "unknown frame_loss parameter"),
    ("node-loss-param", _fault('kind = "node_loss"\nnode = 2\nt_h = 1\nprobability = 0.9'),
     "faults[0].probability", "unknown node_loss parameter"),
    ("ticks-inf", _fault('kind = "delay"\nt_start_h = 1\nticks = inf'), "faults[0].ticks",
     "expected an integer"),
    ("stuck-above-dbc", _fault('kind = "stuck_estimate"\nnode = 1\nt_h = 1\npower = 9.0'),
     "faults[0].power", "outside"),
    ("duration-1e308", _with("duration_h = 10.0", "duration_h = 1e308"), "timing.duration_h",
     "Sync.Tick"),
    ("duration-1e9", _with("duration_h = 10.0", "duration_h = 1e9"), "timing.duration_h",
     "3.6e+11 ticks"),
    ("period-above-dbc", _with("period_s = 10.0 ", "period_s = 65.6 "), "timing.period_s",
     "Sync.PeriodMs"),
    ("period-below-dbc", _with("period_s = 10.0 ", "period_s = 0.0004 "), "timing.period_s",
     "Sync.PeriodMs"),
    ("substeps-absurd", _with("substeps = 20 ", "substeps = 1000000000 "), "timing.substeps",
     f"at most {MAX_SUBSTEPS:,}"),
    ("silence-huge", _with("silence_ticks = 3 ", "silence_ticks = 99999999999 "),
     "timing.silence_ticks", "at most"),
    ("load-above-dbc", _with("offset = 0.06", "offset = 6.0"), "nodes[0].load", "Meas.Load"),
    ("load-below-dbc", _with("load = { kind = \"sine\", offset = 0.06", "load = { kind = "
     "\"sine\", offset = -5.5"), "nodes[0].load", "Meas.Load"),
    ("omega-huge", _with("omega = 1.0, phase = 0.0", "omega = 1e300, phase = 0.0"),
     "nodes[0].load.omega", "rad"),
    ("rating-above-dbc", _with("soc0 = 0.8\n", "soc0 = 0.8\nrating = 50.0\n"), "nodes[0].rating",
     "Cmd.PowerSetpoint"),
    ("k_r-huge", _with("k_r = 5.0", "k_r = 1e300"), "estimator.k_r", "above 1e+12"),
    ("rho_inf-huge", _with("rho_inf = 0.005", "rho_inf = 1e300"), "estimator.rho_inf",
     "span of the DBC's Est signals"),
    ("pt-h-huge", CASE1 + "\n[estimator.prescribed_time]\nh = 1e9\n",
     "estimator.prescribed_time.h", "above 1000"),
    ("name-escapes", _with('name = "case1"', 'name = "../../x"'), "name", "plain file name"),
    ("name-absolute", _with('name = "case1"', 'name = "/tmp/x"'), "name", "plain file name"),
    ("name-hidden", _with('name = "case1"', 'name = ".."'), "name", "plain file name"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "field", "reason"), [c[1:] for c in BAD_SCENARIOS],
                         ids=[c[0] for c in BAD_SCENARIOS])  # fmt: skip
def test_bad_scenario_is_one_line_naming_the_field(tmp_path, capsys, text, field, reason):
    path = _scenario(tmp_path, text)
    log = tmp_path / "x.mcap"
    assert _main(["run", str(path), "-o", str(log), "-q"]) == 2
    _one_error_line(capsys, f"{path}: {field}: ", reason)
    assert not log.exists() and not list(tmp_path.glob("*.partial*"))


def test_bad_scenario_fails_simulate_too(tmp_path, capsys):
    path = _scenario(tmp_path, _fault('kind = "frame_loss"\nt_start_h = 1\nrate = 2'))
    assert _main(["simulate", str(path)]) == 2
    _one_error_line(capsys, "faults[0].rate: 2 is outside [0, 1]")


def test_the_limits_are_the_dbc_ranges():
    """The bounds come from dbc/layout.py: PeriodMs is 16 bits of 1 ms, Load -5 .. 5.48574."""
    assert period_range_s() == (0.001, 65.535)
    assert power_range("Meas", "Load") == (-5, 5.48574)
    edge = _with("period_s = 10.0 ", "period_s = 65.535 ")
    edge = _with("duration_h = 10.0", "duration_h = 1.0", edge)
    assert loads_scenario(edge).timing.period_s == 65.535
    top = _with("offset = 0.06, amplitude = 0.01", "offset = 5.0, amplitude = 0.48574")
    assert loads_scenario(top).nodes[0].load.offset == 5.0


def test_period_off_the_ms_grid_is_a_warning():
    sc = loads_scenario(_with("period_s = 10.0 ", "period_s = 10.0004 "))
    assert any("Sync.PeriodMs units" in w and "10 s" in w for w in sc.warnings), sc.warnings


def test_long_horizon_warns_with_the_wall_time():
    sc = loads_scenario(_with("duration_h = 10.0", "duration_h = 100000.0"))
    (warning,) = [w for w in sc.warnings if "wall time" in w]
    assert "36,000,000 ticks of 4 nodes" in warning and "about 30.8 h of wall time" in warning


def test_simulate_refuses_a_horizon_needing_terabytes(tmp_path, capsys):
    # 3.6e9 ticks (inside the Sync.Tick range): the time series would need ~1.8 TB
    path = _scenario(tmp_path, _with("duration_h = 10.0", "duration_h = 1e7"))
    assert _main(["simulate", str(path), "-o", str(tmp_path / "ts.npz")]) == 2
    line = _one_error_line(capsys, "timing: 3,600,000,000 ticks of 4 nodes need about", "TB")
    assert "available" in line
    assert not (tmp_path / "ts.npz").exists()


def test_memory_estimate_refuses_before_allocating():
    from bus_sim.reference.runner import check_memory, trace_bytes

    sc = loads_scenario(CASE1)
    assert trace_bytes(sc) == 3601 * (8 * (1 + 5 * 4 + 2 + 2 * 4) + 4)
    assert check_memory(sc, available=10**9) == 2 * trace_bytes(sc)
    with pytest.raises(ResourceError, match="3,600 ticks of 4 nodes"):
        check_memory(sc, available=1000)


def test_format_md_fault_example_is_a_real_parameter():
    text = (Path(__file__).parents[1] / "hil_scenarios" / "FORMAT.md").read_text()
    assert "probability = 0." not in text
    with pytest.raises(ScenarioError, match="did you mean 'rate'"):
        loads_scenario(_fault('kind = "frame_loss"\nt_start_h = 1\nrat = 0.2'))


def test_default_name_from_an_odd_file_name_is_made_plain(tmp_path):
    body = CASE1.replace('name = "case1"\n', "")
    sc = load_scenario(_scenario(tmp_path, body, name="my case (v2)"))
    assert sc.name == "my_case__v2_"


# ---- command-line options --------------------------------------------------------------------

BAD_OPTIONS = [
    (["run", "SCEN", "--timeout", "inf"], "argument --timeout: inf is not a finite number"),
    (["run", "SCEN", "--timeout", "nan"], "argument --timeout: nan is not a finite number"),
    (["run", "SCEN", "--timeout", "1e9"], "argument --timeout: 1e9 is outside"),
    (["run", "SCEN", "--processes", "--remote-port", "99999"],
     "argument --remote-port: 99999 is outside [1, 65535]"),
    (["run", "SCEN", "--realtime", "--time-scale", "nan"], "argument --time-scale: nan is not"),
    (["run", "SCEN", "--realtime", "--time-scale", "0"], "argument --time-scale: 0 is outside"),
    (["run", "SCEN", "--realtime", "--cycle-ms", "nan"], "argument --cycle-ms: nan is not"),
    (["run", "SCEN", "--realtime", "--cycle-ms", "-5"], "argument --cycle-ms: -5 is outside"),
    (["run", "SCEN", "--time-scale", "100"], "--time-scale 100: only a --realtime run"),
    (["run", "SCEN", "--cycle-ms", "50"], "--cycle-ms 50: only a --realtime run"),
    (["node", "SCEN", "--node-id", "300"], "argument --node-id: 300 is outside [1, 127]"),
    (["sim", "SCEN", "--startup-timeout", "inf"], "argument --startup-timeout: inf is not"),
    (["replay", "LOG", "--start", "nan"], "argument --start: nan is not a finite number"),
    (["replay", "LOG", "--stop", "-1"], "argument --stop: -1 is outside [0, inf]"),
    (["replay", "LOG", "--start", "5", "--stop", "2"], "--stop 2 is before --start 5"),
    (["export", "LOG", "OUT", "--start", "inf"], "argument --start: inf is not"),
    (["dbc", "--tick-ms", "nan"], "argument --tick-ms: nan is not"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "needle"), BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_option_is_one_line(tmp_path, capsys, argv, needle):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")  # replay fails on the options before reading the log
    subs = {"SCEN": str(shipped("case1")), "LOG": str(log), "OUT": str(tmp_path / "o.blf")}
    assert _main([subs.get(a, a) for a in argv]) == 2
    _one_error_line(capsys, needle)


# ---- output paths ----------------------------------------------------------------------------


@pytest.fixture()
def short(tmp_path) -> Path:
    return _scenario(tmp_path, SHORT, name="short")


def _bad_paths(tmp_path: Path, suffix: str) -> dict[str, tuple[Path, str]]:
    afile = tmp_path / "afile.txt"
    afile.write_text("keep me")
    (tmp_path / "adir.d").mkdir()
    return {
        "proc": (Path(f"/proc/bess_hil_test{suffix}"), "/proc"),
        "under-a-file": (afile / f"x{suffix}", "is a file, not a directory"),
        "missing-dir": (tmp_path / "nope" / f"x{suffix}", "does not exist"),
        "a-directory": (tmp_path / f"adir.d{suffix}", ""),
    }


@pytest.mark.parametrize("where", ["proc", "under-a-file", "missing-dir"])
@pytest.mark.parametrize("command", ["run", "simulate"])
def test_unwritable_output_is_one_line(tmp_path, capsys, short, where, command):
    suffix = ".mcap" if command == "run" else ".csv"
    out, needle = _bad_paths(tmp_path, suffix)[where]
    assert _main([command, str(short), "-o", str(out), *(["-q"] if command == "run" else [])]) == 2
    _one_error_line(capsys, f"-o {out}" if where != "proc" else str(out), needle)
    assert not out.exists()
    assert (tmp_path / "afile.txt").read_text() == "keep me"


class _FullDisk(io.FileIO):
    """A file on a disk that fills after ``LIMIT`` bytes (ENOSPC), as a real full disk does."""

    LIMIT = 40_000

    def write(self, b):  # type: ignore[override]
        if self.tell() + len(b) > self.LIMIT:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(b)


def _full_disk_open(name, mode="r", *args, **kwargs):
    assert mode == "wb"
    return _FullDisk(name, "wb")


def test_full_disk_is_one_line_and_the_previous_log_stays(tmp_path, capsys, short, monkeypatch):
    from bus_sim.mcaplog import writer

    log = tmp_path / "run.mcap"
    assert _main(["run", str(short), "-o", str(log), "-q"]) == 0
    before = log.read_bytes()
    capsys.readouterr()
    monkeypatch.setattr(writer, "open", _full_disk_open, raising=False)
    assert _main(["run", str(short), "-o", str(log), "-q"]) == 2
    line = _one_error_line(capsys, "No space left on device", "run.partial.mcap")
    assert log.read_bytes() == before  # the earlier log untouched
    kept = tmp_path / "run.partial.mcap"
    assert kept.exists() and f"kept in {kept}" in line  # what was written is not lost


def test_simulate_full_disk_leaves_the_previous_file(tmp_path, capsys, short, monkeypatch):
    from bus_sim.logs.trace import Trace

    out = tmp_path / "ts.csv"
    out.write_text("previous\n")

    def full(self, path):
        Path(path).write_text("t_h,")  # a partial write, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Trace, "save", full)
    assert _main(["simulate", str(short), "-o", str(out)]) == 2
    _one_error_line(capsys, f"-o {out}: cannot write: No space left on device")
    assert out.read_text() == "previous\n"
    assert list(tmp_path.glob("*.partial*")) == []


def _fail_at(monkeypatch, tick: int, exc: BaseException) -> None:
    """The engine raises ``exc`` when it starts tick ``tick`` (a crash in the middle of a run)."""
    from bus_sim.core.engine import TickEngine

    original = TickEngine.send_tick

    def send_tick(self, t, *args, **kwargs):
        if t == tick:
            raise exc
        return original(self, t, *args, **kwargs)

    monkeypatch.setattr(TickEngine, "send_tick", send_tick)


def test_failure_at_tick_0_does_not_truncate_the_log(tmp_path, capsys, short, monkeypatch):
    from dbc.errors import RunError

    log = tmp_path / "run.mcap"
    assert _main(["run", str(short), "-o", str(log), "-q"]) == 0
    before = log.read_bytes()
    assert len(before) > 10_000
    capsys.readouterr()
    _fail_at(monkeypatch, 0, RunError("the bus went away"))
    assert _main(["run", str(short), "-o", str(log), "-q"]) == 3  # could not complete
    line = _one_error_line(capsys, "the bus went away")
    assert log.read_bytes() == before
    assert list(tmp_path.glob("*.partial*")) == [] and "kept" not in line  # nothing was logged


def test_crash_mid_run_keeps_what_was_logged(tmp_path, capsys, short, monkeypatch):
    from bus_sim.logs.log_trace import load_run
    from dbc.errors import RunError

    log = tmp_path / "run.mcap"
    log.write_bytes(b"an earlier log")
    _fail_at(monkeypatch, 40, RunError("node 2 failed"))
    assert _main(["run", str(short), "-o", str(log), "-q"]) == 3  # could not complete
    kept = tmp_path / "run.partial.mcap"
    _one_error_line(capsys, "node 2 failed", f"(what was logged is kept in {kept})")
    assert log.read_bytes() == b"an earlier log"
    logged = load_run(str(kept))
    assert logged.trace.t.size == 40  # ticks 0..39, finished (summary written)


def test_interrupt_mid_run_finishes_the_log_at_its_name(tmp_path, capsys, short, monkeypatch):
    """Ctrl-C is a way to end a run, not a failure: the clock finishes the log, renamed."""
    from bus_sim.logs.log_trace import load_run

    log = tmp_path / "run.mcap"
    _fail_at(monkeypatch, 30, KeyboardInterrupt())
    assert _main(["run", str(short), "-o", str(log), "-q"]) == 130
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "[interrupted]" in captured.out
    assert load_run(str(log)).trace.t.size == 30
    assert list(tmp_path.glob("*.partial*")) == []


def test_default_log_stays_in_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _scenario(tmp_path, _with('name = "case1"', 'name = "mine"', SHORT), name="mine")
    assert _main(["run", str(path), "-q"]) == 0
    assert (tmp_path / "runs" / "mine.mcap").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.toml", "runs"]


def test_export_to_an_unwritable_path_is_one_line(tmp_path, capsys):
    out = tmp_path / "nope" / "x.blf"
    assert _main(["export", str(tmp_path / "any.mcap"), str(out)]) == 2
    _one_error_line(capsys, f"OUT {out}: directory {out.parent} does not exist")


def test_prescribed_time_substeps_bounded():
    text = CASE1 + "\n[estimator.prescribed_time]\nsubsteps = 100000000\n"
    with pytest.raises(ScenarioError, match="estimator.prescribed_time.substeps: .*at most 10,000"):
        loads_scenario(text)


def test_a_load_profile_built_in_code_must_be_finite():
    from bus_sim.plant.loads import LoadSet
    from hil_scenarios.model import LoadProfile

    with pytest.raises(ValueError, match="load of node 1: sine profile holds nan"):
        LoadSet([LoadProfile("constant", value=0.1), LoadProfile("sine", omega=math.nan)])


def test_prescribed_time_gain_near_t_p_is_capped_not_an_overflow():
    from bms_node.estimators import PrescribedTimeEstimator

    est = PrescribedTimeEstimator(alpha=1.0, beta=0.0, t_p=1.0, h=1000.0, mu_max=50.0)
    assert est.gain(1.0 - 1e-12) == 50.0  # (1e12)^1000 is not a float
    assert est.gain(0.0) == 1.0
