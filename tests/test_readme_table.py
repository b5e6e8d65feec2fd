"""The README's Case 1-4 table (section "Scenarios") against the reference runner.

The table is parsed from README.md, so a wrong figure in the README fails here. Each printed
figure is checked to its printed precision: the computed value must round to it, i.e. lie
within half a unit of its last printed digit (0.452 -> within 5e-4, 3.3e-4 -> within 0.05e-4,
5e-3 -> within 0.5e-3, 8.88 h -> within 0.005 h, 0.11 min -> within 0.005 min), rounded to the
printed number of significant digits (so 0.005 does not pass for "1e-2").

The rows, as the README says: `bess-hil simulate` (``simulate(scenario, "fixed")``, the scenario's
PPC estimator), Case 2's row its prescribed-time comparator
(``simulate(scenario, "fixed", "prescribed_time")``, which has no funnel); Case 3's metrics are
over the 3 nodes that remain after the scripted node loss. "a2 reached" is the time the first
BESS reaches a2 (the others follow within "spread"). The sentences under the table and in
"How a tick works" that quote figures of the same runs are checked the same way.

Cost: four fixed-step reference runs, about 6 s.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path

import pytest

from bus_sim.analysis.metrics import Metrics, compute
from bus_sim.reference.runner import simulate
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()

NUMBER = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"
HEADER = [
    "case",
    "max |xi| power / SoC",
    "|Phat - Pa| (bound)",
    "|Ehat - Ea| (bound)",
    "a2 reached",
    "spread",
]
#: row label -> (shipped scenario, estimator kind; None: the scenario's own)
ROWS = {
    "1": ("case1", None),
    "2, prescribed-time": ("case2", "prescribed_time"),
    "3 (3 remaining)": ("case3", None),
    "4 (12 BESSs)": ("case4", None),
}


def _section(title: str) -> str:
    start = README.index(f"\n## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start : end if end > 0 else None]


def _cells(line: str) -> list[str]:
    parts = re.split(r"(?<!\\)\|", line.strip())
    assert parts[0] == "" and parts[-1] == "", line
    return [p.strip().replace("\\|", "|") for p in parts[1:-1]]


def readme_table() -> tuple[list[str], dict[str, dict[str, str]]]:
    """The table of the "Scenarios" section: its header, and row label -> column -> cell."""
    lines = _section("Scenarios").splitlines()
    top = next(i for i, ln in enumerate(lines) if ln.startswith("| case | max"))
    header = _cells(lines[top])
    rows = {}
    for line in lines[top + 2 :]:
        if not line.startswith("|"):
            break
        cells = _cells(line)
        rows[cells[0]] = dict(zip(header, cells))
    return header, rows


HEADER_READ, TABLE = readme_table()


def significant_digits(printed: str) -> int:
    """How many significant digits ``printed`` shows ("0.452" 3, "3.3e-4" 2, "0.004" 1)."""
    mantissa = printed.lower().partition("e")[0].lstrip("+-")
    return max(len(mantissa.replace(".", "").lstrip("0")), 1)


def tolerance(printed: str) -> float:
    """Half a unit in the last printed digit of ``printed`` ("3.3e-4" -> 5e-6)."""
    mantissa, _, exponent = printed.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (int(exponent or 0) - decimals)


def assert_printed(value: float, printed: str, what: str) -> None:
    """``value`` rounds to ``printed`` at its number of significant digits: within half a unit
    of its last digit (``tolerance``), and a figure of another decade does not pass (0.005 is
    not "1e-2")."""
    assert math.isfinite(value), (what, value)
    rounded = float(f"{value:.{significant_digits(printed) - 1}e}")
    assert math.isclose(rounded, float(printed), rel_tol=1e-12), (
        f"{what}: README says {printed} (+/- {tolerance(printed):g}), "
        f"the reference runner gives {value:.6g}"
    )
    assert abs(value - float(printed)) <= tolerance(printed) * (1 + 1e-9), (what, value)


@functools.cache
def row_metrics(label: str) -> Metrics:
    name, kind = ROWS[label]
    scenario = load_scenario(shipped(name))
    trace = simulate(scenario, "fixed", kind) if kind else simulate(scenario, "fixed")
    return compute(trace, scenario)


def test_the_table_has_the_four_cases_and_the_columns():
    assert HEADER_READ == HEADER
    assert list(TABLE) == list(ROWS)


def _error_cell(cell: str) -> tuple[str, str]:
    match = re.fullmatch(rf"({NUMBER}) \(({NUMBER})\)", cell)
    assert match, cell
    return match.group(1), match.group(2)


CELLS = [(label, column) for label in ROWS for column in HEADER[1:]]


@pytest.mark.parametrize(("label", "column"), CELLS)
def test_readme_figure_is_the_reference_runners(label, column):
    cell = TABLE[label][column]
    m = row_metrics(label)
    what = f"case {label}, {column}"
    if column == "max |xi| power / SoC":
        if cell == "no funnel":
            assert not m.has_funnel, what
            return
        assert m.has_funnel, what
        power, soc = re.fullmatch(rf"({NUMBER}) / ({NUMBER})", cell).groups()
        assert_printed(m.max_xi_power, power, what + " (power)")
        assert_printed(m.max_xi_soc, soc, what + " (SoC)")
    elif column == "|Phat - Pa| (bound)":
        err, bound = _error_cell(cell)
        assert_printed(m.err_power, err, what)
        assert_printed(m.bound_power, bound, what + " bound")
    elif column == "|Ehat - Ea| (bound)":
        err, bound = _error_cell(cell)
        assert_printed(m.err_soc, err, what)
        assert_printed(m.bound_soc, bound, what + " bound")
    elif column == "a2 reached":
        hours = re.fullmatch(rf"({NUMBER}) h", cell).group(1)
        assert m.reached == len(m.reach_times_h), what
        assert_printed(min(m.reach_times_h), hours, what)
    elif column == "spread":
        minutes = re.fullmatch(rf"({NUMBER}) min", cell).group(1)
        assert_printed(m.reach_spread_min, minutes, what)
    else:  # pragma: no cover - the header test names every column
        raise AssertionError(column)


def test_row_labels_say_what_the_metrics_are_over():
    assert len(row_metrics("3 (3 remaining)").reach_times_h) == 3  # node 3 lost at 5 h
    assert len(row_metrics("4 (12 BESSs)").reach_times_h) == 12
    assert len(row_metrics("1").reach_times_h) == 4


def test_case2_chattering_sentence():
    """ "chatters about 180 times more than PPC (total variation of P_i 0.72/h against 0.004/h)".

    Case 2 is Case 1 plus comparators (same nodes, graph, timing and PPC gains), so its PPC run
    is Case 1's row."""
    text = " ".join(_section("Scenarios").split())
    match = re.search(
        rf"about ({NUMBER}) times more than PPC \(total variation of P_i ({NUMBER})/h "
        rf"against ({NUMBER})/h\)",
        text,
    )
    assert match, "the chattering sentence is not in the README any more"
    ratio, pt_tv, ppc_tv = match.groups()
    case1, case2 = load_scenario(shipped("case1")), load_scenario(shipped("case2"))
    assert (case2.nodes, case2.edges, case2.timing) == (case1.nodes, case1.edges, case1.timing)
    assert (case2.estimator.power, case2.estimator.soc) == (
        case1.estimator.power,
        case1.estimator.soc,
    )
    pt, ppc = row_metrics("2, prescribed-time"), row_metrics("1")
    assert_printed(pt.chatter_mean, pt_tv, "prescribed-time TV(P)/h")
    assert_printed(ppc.chatter_mean, ppc_tv, "PPC TV(P)/h")
    # "about 180": two significant figures, within 5
    assert abs(pt.chatter_mean / ppc.chatter_mean - float(ratio)) <= 5.0, (
        pt.chatter_mean / ppc.chatter_mean
    )


def test_how_a_tick_works_figures():
    """ "max |xi| 0.968 on Case 1" and "rho(t) within 10 % of rho_inf: 3.55 h on the shipped
    cases"."""
    text = " ".join(_section("How a tick works").split())
    xi = re.search(rf"\(max \|xi\| ({NUMBER}) on Case 1\)", text).group(1)
    assert_printed(row_metrics("1").max_xi_soc, xi, "max |xi| on Case 1")
    settled = re.search(rf"rho\(t\) within 10 % of rho_inf: ({NUMBER}) h on the shipped", text)
    assert settled, "the settling sentence is not in the README any more"
    for label in ROWS:
        assert_printed(row_metrics(label).t_settle_h, settled.group(1), f"t_settle case {label}")


def test_tolerance_is_half_a_unit_of_the_last_printed_digit():
    assert tolerance("0.452") == pytest.approx(5e-4)
    assert tolerance("3.3e-4") == pytest.approx(5e-6)
    assert tolerance("5e-3") == pytest.approx(5e-4)
    assert tolerance("8.88") == pytest.approx(5e-3)
    assert [significant_digits(p) for p in ("0.452", "3.3e-4", "5e-3", "0.11", "0.004")] == [
        3,
        2,
        1,
        2,
        1,
    ]
    for value, printed in ((1.3498e-3, "1.4e-3"), (0.005, "1e-2"), (8.8851, "8.88")):
        with pytest.raises(AssertionError):
            assert_printed(value, printed, "a wrong figure")
    for value, printed in ((1.42e-3, "1.4e-3"), (0.01, "1e-2"), (8.8756, "8.88"), (0.004, "0.004")):
        assert_printed(value, printed, "a right figure")
