"""Decoded signals of a CAN log as CSV (``bess-hil export LOG out.csv --decoded``).

Long format, one row per frame the codec decodes (Sync, Meas, Est, Cmd, Diag, Heartbeat), in log
order. Columns:

``time_s``     the frame's timestamp, s (exact: Python's shortest float repr)
``tick``       the lockstep tick the frame belongs to: the Tick of the last Sync before it;
               Meas frames, which the simulator sends just before the Sync of their tick, take
               the next Sync's Tick (empty when no Sync follows, e.g. in a cut log)
``message``    Sync, Meas, Est, Cmd, Diag or Heartbeat
``node``       node-ID from the frame id (empty for Sync)
``counter``    E2E alive counter (empty for Sync and Heartbeat)
then one column per signal of every message, in DBC order:
``Tick, PeriodMs, PowerEstimate, SocEstimate, SoC, Load, PowerSetpoint, Mode, MaxXiPower,
MaxXiSoc, FunnelViolations, DroppedFrames, Neighbours, NodeState``. A row fills the signals of its message;
the others are empty. An empty signal of the row's own message is SNA (not available).
Values are physical (DBC units: 1/h, fractions, ms), enums as their numbers.

Frames that do not decode (unknown id, wrong length, bad CRC) and Sync frames out of sequence
(the receivers' rule, dbc/syncrule.py: another period, a repeated or older Tick, an
unconfirmed jump ahead) are not written;
they are counted by reason in :attr:`DecodedExport.skipped`.

Long rather than wide (one row per tick): a tick's frames vary with faults (lost nodes, lost
frames, garbage), and a long table keeps every frame with its own time; pivot it with
``pandas.pivot_table(index="tick", columns=["message", "node"])`` when a wide one is wanted.
"""

from __future__ import annotations

import csv
from collections import Counter
from dataclasses import dataclass, field

from bus_sim.tools import replay as rp
from dbc.codec import KINDS, SIGNALS, get_codec
from dbc.errors import DecodeError
from dbc.syncrule import SyncRule

SIGNAL_COLUMNS: tuple[str, ...] = tuple(name for kind in KINDS for name in SIGNALS[kind])
COLUMNS: tuple[str, ...] = ("time_s", "tick", "message", "node", "counter", *SIGNAL_COLUMNS)

#: a Sync whose Tick is this far ahead of the last one still opens a tick (as in the receivers)


@dataclass
class DecodedExport:
    rows: int = 0
    by_kind: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)  # by reason
    status: rp.ReplayResult = field(default_factory=rp.ReplayResult)


def _text(value) -> str:
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


def export_decoded(
    log: str,
    out: str,
    *,
    id_filters: list[tuple[int, int]] | None = None,
    start: float | None = None,
    stop: float | None = None,
) -> DecodedExport:
    """Write the decoded frames of ``log`` (any format python-can reads) to the CSV ``out``.

    ``out`` is written as its partial file (:func:`bus_sim.outpath.partial_path`) and renamed
    when complete, so a failed export (a bad input, a full disk: one-line
    :class:`LogFileError`) leaves an earlier ``out`` as it was; ``out`` must not be ``log``
    under any name (symlink, hard link)."""
    from bus_sim.mcaplog.frames import quiet_truncation
    from bus_sim.outpath import atomic_output, check_not_input

    check_not_input(out, [log], "OUT")
    codec = get_codec()
    result = DecodedExport()
    frames = rp.iter_log(log, result.status)
    try:
        with quiet_truncation():
            first = next(frames, None)  # opens (and checks) the input first
        if first is None and result.status.truncated:
            raise rp.no_frames_error(log, result.status.problem)
        with atomic_output(out, "OUT") as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
            _write(codec, csv.writer(f), first, frames, result, id_filters, start, stop)
    finally:
        frames.close()
    return result


def _write(codec, writer, first, frames, result, id_filters, start, stop) -> None:
    """The rows of :func:`export_decoded`, header first."""
    writer.writerow(COLUMNS)
    if first is None:
        return
    t0 = first.timestamp
    tick: int | None = None
    sync_rule = SyncRule()  # the receivers' Sync acceptance rule (dbc/syncrule.py)
    pending: list[tuple[str, list]] = []  # (message, row) since the last Sync

    def flush(new_tick: int | None) -> None:
        for kind, row in pending:
            row[1] = _text(new_tick if kind == "Meas" else tick)
            writer.writerow(row)
        pending.clear()

    for msg in _chain(first, frames):
        try:
            d = codec.decode(msg)
        except DecodeError as exc:
            result.skipped[exc.kind] += 1
            continue
        rel = msg.timestamp - t0
        if stop is not None and rel > stop:
            break
        if d.kind == "Sync":
            new = int(d.signals["Tick"])
            reason = sync_rule.judge(new, d.signals["PeriodMs"])
            if reason is not None:
                result.skipped[reason] += 1
                continue
            flush(new)
            tick = new
        keep = (start is None or rel >= start) and (
            not id_filters or any((msg.arbitration_id & m) == (i & m) for i, m in id_filters)
        )
        if not keep:
            continue
        row = [repr(float(msg.timestamp)), "", d.kind, _text(d.node_id), _text(d.counter)]
        row += [_text(d.signals.get(name)) if name in d.signals else "" for name in SIGNAL_COLUMNS]
        if d.kind == "Sync":
            row[1] = _text(tick)
            writer.writerow(row)
        else:
            pending.append((d.kind, row))
        result.rows += 1
        result.by_kind[d.kind] += 1
        result.status.log_time_reached = rel
    flush(None)


def _chain(first, rest):
    yield first
    yield from rest
