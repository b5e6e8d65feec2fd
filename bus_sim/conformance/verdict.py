"""A DUT's verdict: its checks, the table ``bess-hil sim --dut`` prints, and what the log keeps.

One :class:`Check` per row: the check's name, its result (``pass``, ``fail`` or ``n/a``), the
first tick it failed at (``start-up`` for a finding before tick 0) and one line of detail.
A DUT fails when any of its checks fails (:attr:`DutVerdict.ok`). The log (``write_log``)
gets, per DUT,

* one record on :data:`VERDICT_TOPIC` (``/dut/verdict``, schema ``bess_hil.DutVerdict``):
  ``{"node", "mode", "tolerance", "bounds_only", "ok", "checks": [{"check", "result",
  "first_tick", "detail"}]}``, at the time of the run's last tick;
* one ``dut_finding`` event on ``/sim/events`` per failed check (``detail``: check,
  first_tick, what), at the time of its first tick;
* the reference's answer of every tick on :data:`REFERENCE_TOPIC` (``/dut/reference``,
  schema ``bess_hil.DutReference``): ``{"tick", "node", "PowerEstimate", "SocEstimate",
  "PowerSetpoint"}`` (null where the reference sent no such frame), which ``bess-hil report``
  draws against the DUT's own Est and Cmd (``/signals/Est/<n>``, ``/signals/Cmd/<n>``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bus_sim.conformance.monitor import DutWatch
    from bus_sim.logs.runlog import RunLog

PASS, FAIL, NA = "pass", "fail", "n/a"
VERDICT_TOPIC = "/dut/verdict"
REFERENCE_TOPIC = "/dut/reference"
FINDING_EVENT = "dut_finding"

VERDICT_SCHEMA = {
    "title": "bess_hil.DutVerdict",
    "type": "object",
    "properties": {
        "node": {"type": "integer"},
        "mode": {"type": "string", "description": "lockstep or realtime"},
        "tolerance": {"type": "number", "description": "on Est and Cmd values"},
        "bounds_only": {"type": "boolean"},
        "ok": {"type": "boolean"},
        "checks": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "check": {"type": "string"},
                    "result": {"type": "string", "enum": [PASS, FAIL, NA]},
                    "first_tick": {"type": ["integer", "null"]},
                    "detail": {"type": "string"},
                },
            },
        },
    },
}
_NUMBER_OR_NULL = {"type": ["number", "null"]}
REFERENCE_SCHEMA = {
    "title": "bess_hil.DutReference",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "node": {"type": "integer"},
        "PowerEstimate": _NUMBER_OR_NULL,
        "SocEstimate": _NUMBER_OR_NULL,
        "PowerSetpoint": _NUMBER_OR_NULL,
    },
}


@dataclass
class Check:
    """One row of the verdict table."""

    name: str
    result: str  # PASS, FAIL or NA
    first_tick: int | None = None  # the first tick it failed at (None: none, or the start-up)
    detail: str = ""

    @property
    def when(self) -> str:
        if self.result != FAIL:
            return "-"
        return "start-up" if self.first_tick is None else str(self.first_tick)


@dataclass
class DutVerdict:
    """The checks of one DUT."""

    node: int
    mode: str  # "lockstep" or "realtime"
    tolerance: float
    bounds_only: bool
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if c.result == FAIL]

    def as_json(self) -> dict[str, Any]:
        return {
            "node": self.node,
            "mode": self.mode,
            "tolerance": self.tolerance,
            "bounds_only": self.bounds_only,
            "ok": self.ok,
            "checks": [
                {
                    "check": c.name,
                    "result": c.result,
                    "first_tick": c.first_tick,
                    "detail": c.detail,
                }
                for c in self.checks
            ],
        }

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> DutVerdict:
        checks = [
            Check(str(c["check"]), str(c["result"]), c.get("first_tick"), str(c.get("detail", "")))
            for c in record.get("checks", [])
        ]
        return cls(
            int(record["node"]),
            str(record.get("mode", "")),
            float(record.get("tolerance", 0.0)),
            bool(record.get("bounds_only")),
            checks,
        )

    def headline(self) -> str:
        what = (
            "another algorithm, judged on the paper's bounds"
            if self.bounds_only
            else (f"tolerance {self.tolerance:g} on Est and Cmd against the reference node")
        )
        if self.ok:
            verdict = "PASS"
        else:
            verdict = "FAIL: " + ", ".join(f"{c.name} (tick {c.when})" for c in self.failed)
        return f"DUT node {self.node} ({self.mode}; {what}): {verdict}"

    def table(self) -> str:
        """The verdict table as printed (aligned columns)."""
        rows = [("check", "result", "first tick", "detail")]
        rows += [(c.name, c.result, c.when, c.detail) for c in self.checks]
        widths = [max(len(r[i]) for r in rows) for i in range(3)]
        lines = [self.headline()]
        for r in rows:
            lines.append("  ".join(r[i].ljust(widths[i]) for i in range(3)) + "  " + r[3])
        return "\n".join(line.rstrip() for line in lines)


def write_log(
    log: RunLog,
    verdicts: list[DutVerdict],
    watches: dict[int, DutWatch],
    dt_h: float,
    last_tick: int,
) -> None:
    """The verdicts, their findings and the reference's answers into the run's log (see the
    module docstring)."""
    mcap = log.log
    mcap.add_channel(REFERENCE_TOPIC, "bess_hil.DutReference", REFERENCE_SCHEMA)
    mcap.add_channel(VERDICT_TOPIC, "bess_hil.DutVerdict", VERDICT_SCHEMA)
    for verdict in verdicts:
        w = watches[verdict.node]
        for tick in sorted(w.ref):
            ref = w.ref[tick].signals
            record = {
                "tick": tick,
                "node": w.node,
                "PowerEstimate": ref.get("Est", {}).get("PowerEstimate"),
                "SocEstimate": ref.get("Est", {}).get("SocEstimate"),
                "PowerSetpoint": ref.get("Cmd", {}).get("PowerSetpoint"),
            }
            mcap.write_json(REFERENCE_TOPIC, record, round(tick * dt_h * 3.6e12))
        for check in verdict.failed:
            at = 0 if check.first_tick is None else check.first_tick
            log.event(
                at * dt_h,
                FINDING_EVENT,
                verdict.node,
                check=check.name,
                first_tick=check.first_tick,
                what=check.detail,
            )
        mcap.write_json(VERDICT_TOPIC, verdict.as_json(), round(max(last_tick, 0) * dt_h * 3.6e12))


def read_log(path: str) -> tuple[list[DutVerdict], dict[int, dict[str, dict[int, float]]]]:
    """The DUT verdicts of a log and, per DUT, the reference's series (signal -> tick ->
    value); empty when the log has none."""
    from bus_sim.mcaplog import iter_json

    verdicts: list[DutVerdict] = []
    series: dict[int, dict[str, dict[int, float]]] = {}
    for topic, _, rec in iter_json(path, [VERDICT_TOPIC, REFERENCE_TOPIC]):
        if topic == VERDICT_TOPIC:
            verdicts.append(DutVerdict.from_json(rec))
            continue
        node = series.setdefault(int(rec["node"]), {})
        for name in ("PowerEstimate", "SocEstimate", "PowerSetpoint"):
            if rec.get(name) is not None:
                node.setdefault(name, {})[int(rec["tick"])] = float(rec[name])
    return verdicts, series
