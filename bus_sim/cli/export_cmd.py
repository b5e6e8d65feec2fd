"""``bess-hil export LOG OUT``: convert the raw CAN frames of a log with python-can's writers.

The output format follows OUT's suffix, as ``can.Logger`` picks it: ``.blf``, ``.asc``,
``.log`` (candump), ``.csv``, ``.trc``, ``.txt``, ``.db``, ``.mcap`` (ours), ... LOG is any
format python-can reads, our MCAP included. ``--start``/``--stop`` (seconds from the first frame)
and ``--id-filter`` select frames as in ``bess-hil replay``. ``--compact`` writes a ``.mcap`` OUT
in the compact ``bess_hil.CanFrameBatch`` form (256 frames per message, smaller than BLF).
A ``.blf`` or ``.asc`` OUT numbers the log's N channels 1..N (:class:`ChannelNumbers`).

``--decoded`` (OUT ``.csv``) writes the decoded signals instead of the raw frames, through the
codec: one row per decoded frame (``time_s, tick, message, node, counter`` and one column per
signal); see :mod:`bus_sim.tools.decoded_csv`.

OUT is written as its partial file (``out.partial.blf``, :func:`bus_sim.outpath.partial_path`)
and renamed when complete, so a failed export (a bad input, a full disk) leaves an earlier OUT
as it was; OUT may not be LOG under any name (a symlink, a hard link: compared as files), nor
may its partial file. ``--decoded`` and ``--compact`` exclude each other, and ``--stop`` may not
come before ``--start``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import struct
import sys
from dataclasses import dataclass, field

import can

from bus_sim.cli.logopts import add_selection_arguments
from bus_sim.optional import require_for_log
from bus_sim.tools import replay as rp
from dbc.errors import LogFileError


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "export",
        help="convert a log's raw CAN frames to BLF, ASC, candump log, CSV, ...",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("log", metavar="LOG", help="input log (.mcap, .blf, .asc, .log, ...)")
    p.add_argument("out", metavar="OUT", help="output file; its suffix picks the format")
    add_selection_arguments(p)
    p.add_argument(
        "--decoded",
        action="store_true",
        help="OUT.csv of decoded signals: one row per frame (time_s, tick, message, node,"
        " counter, one column per signal)",
    )
    p.add_argument(
        "--compact",
        action="store_true",
        help="OUT.mcap in the compact form (bess_hil.CanFrameBatch, 256 frames per message)",
    )
    p.set_defaults(func=run)


@dataclass
class ExportStatus(rp.ReplayResult):
    """The read status of an export (:class:`bus_sim.tools.replay.ReplayResult`) and the
    channel number each log channel got in a numbered output (:class:`ChannelNumbers`)."""

    channel_numbers: dict[object, int] = field(default_factory=dict)


#: Output formats that number their channels (see :class:`ChannelNumbers`).
NUMBERED_SUFFIXES = (".blf", ".asc")


def _writable_suffixes() -> list[str]:
    from can.io.logger import MESSAGE_WRITERS, _update_writer_plugins

    _update_writer_plugins()
    return sorted(MESSAGE_WRITERS)


def check_writable(path: str) -> None:
    """One-line :class:`LogFileError` unless python-can has a writer for ``path``'s suffix (and
    its optional package is installed)."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in _writable_suffixes():
        raise LogFileError(
            f"{path}: no writer for {suffix or 'files without a suffix'}"
            f" (writable: {', '.join(_writable_suffixes())})"
        )
    require_for_log(path, "write")


def open_writer(path: str, name: str | None = None, **kwargs) -> can.io.generic.MessageWriter:
    """``can.Logger(path, **kwargs)`` with one-line :class:`LogFileError` messages (naming
    ``name``, the file the user gave, when ``path`` is its partial file)."""
    label = name or path
    check_writable(label)
    try:
        return can.Logger(path, **kwargs)
    except LogFileError:
        raise
    except (OSError, ValueError, ImportError, NotImplementedError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else rp._one_line(exc)
        raise LogFileError(f"{label}: cannot write: {why}") from None


def export(
    log: str,
    out: str,
    *,
    id_filters: list[tuple[int, int]] | None = None,
    start: float | None = None,
    stop: float | None = None,
    writer_kwargs: dict | None = None,
) -> tuple[int, ExportStatus]:
    """Copy the frames of ``log`` into ``out`` (format by suffix); returns (frames written,
    read status).

    ``out`` is written as its partial file (:func:`bus_sim.outpath.partial_path`) and renamed
    when complete: a failed export (a bad input, a full disk) leaves an earlier ``out`` as it
    was. ``out`` must not be ``log`` under any name (symlink, hard link)."""
    from bus_sim.mcaplog.frames import quiet_truncation
    from bus_sim.outpath import atomic_output, check_not_input

    check_not_input(out, [log], "OUT")
    check_writable(out)
    status = ExportStatus()
    frames = rp.iter_log(log, status)  # opens (and checks) the input first
    try:
        with quiet_truncation():
            first = next(frames, None)
        if first is None and status.truncated:
            raise rp.no_frames_error(log, status.problem)
        numbered = os.path.splitext(out)[1].lower() in NUMBERED_SUFFIXES
        numbering = ChannelNumbers(log) if numbered else None
        with atomic_output(out, "OUT") as tmp:
            count = _copy(first, frames, open_writer(tmp, name=out, **(writer_kwargs or {})),
                          numbering, status, id_filters, start, stop)  # fmt: skip
    finally:
        frames.close()
    status.channel_numbers = numbering.renamed if numbering is not None else {}
    return count, status


def _copy(first, frames, writer, numbering, status, id_filters, start, stop) -> int:
    """Write the selected frames (``first``, then the rest of ``frames``) with ``writer``,
    then stop it (close its file); a failed write stops it too and raises the first error."""
    count = 0
    try:
        t0 = first.timestamp if first is not None else 0.0
        for msg in _chain(first, frames) if first is not None else ():
            rel = msg.timestamp - t0
            if start is not None and rel < start:
                continue
            if stop is not None and rel > stop:
                break
            if id_filters and not any((msg.arbitration_id & m) == (i & m) for i, m in id_filters):
                continue
            if numbering is not None:
                msg.channel = numbering(msg.channel)
            try:
                writer.on_message_received(msg)
            except (OverflowError, ValueError, struct.error) as exc:
                # the format cannot hold this frame (a time or id beyond its fields): one line
                raise LogFileError(
                    f"frame {count + 1} (log time "
                    f"{msg.timestamp!r} s, id 0x{msg.arbitration_id:X}) cannot be written in "
                    f"this format: {exc}"
                ) from exc
            count += 1
            status.log_time_reached = rel
    except BaseException:
        with contextlib.suppress(Exception):  # the first error is the one to tell
            writer.stop()
        raise
    writer.stop()  # a failing final flush (a full disk) is an OSError too
    return count


class ChannelNumbers:
    """BLF and ASC number channels 1..N in the file (python-can's channel number + 1), python-can
    taking the number from a name's trailing digits (``can0`` -> 0, ``bess0`` -> 0). Here the N
    channels of a log always get the numbers 0..N-1 (file channels 1..N): a channel whose own
    number is below N, shared with no other channel, keeps it (``can0``, ``can1`` stay channels 1 and 2;
    a run log's ``bess0`` is 1); each other one (``bess-hil-9c117834``, ``vcan7`` alone, a
    frame without a channel) gets the lowest number still free, in order of first appearance
    (:attr:`renamed`). The log is read once beforehand for its channels."""

    def __init__(self, log: str) -> None:
        from can.util import channel2int

        from bus_sim.mcaplog.frames import quiet_truncation

        seen: list[str | int | None] = []
        with quiet_truncation():
            for msg in rp.iter_log(log):
                key = self._key(msg.channel)
                if key not in seen:
                    seen.append(key)
        own = [channel2int(key) if key is not None else None for key in seen]
        keep = {n for n in own if n is not None and 0 <= n < len(seen) and own.count(n) == 1}
        self._map: dict[object, int] = {}
        self.renamed: dict[object, int] = {}
        free = (n for n in range(len(seen)) if n not in keep)
        for key, n in zip(seen, own):
            if n in keep:
                self._map[key] = n
            else:
                self._map[key] = self.renamed[key] = next(free)

    @staticmethod
    def _key(channel: object) -> str | int | None:
        return channel if isinstance(channel, (str, int, type(None))) else str(channel)

    def __call__(self, channel):
        return self._map.get(self._key(channel), channel)


def _chain(first, rest):
    yield first
    yield from rest


def run(args: argparse.Namespace) -> int:
    from bus_sim.outpath import check_not_input, check_output_path

    check_output_path(args.out, "OUT")  # before the log is read
    check_not_input(args.out, [args.log], "OUT")
    if args.decoded and args.compact:
        raise LogFileError(
            "--decoded and --compact: --decoded writes CSV, --compact an .mcap; choose one"
        )
    if args.start is not None and args.stop is not None and args.stop < args.start:
        raise rp.ReplayOptionError(f"--stop {args.stop:g} is before --start {args.start:g}")
    filters = rp.parse_id_filters(args.id_filter)
    suffix = os.path.splitext(args.out)[1].lower()
    if args.decoded:
        if suffix != ".csv":
            raise LogFileError(f"{args.out}: --decoded writes CSV: give OUT a .csv suffix")
        from bus_sim.tools.decoded_csv import export_decoded

        res = export_decoded(
            args.log, args.out, id_filters=filters, start=args.start, stop=args.stop
        )
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(res.by_kind.items()))
        line = f"export: {res.rows} decoded frames written to {args.out} ({kinds or 'none'})"
        if res.skipped:
            line += "; not decoded: " + ", ".join(
                f"{k} {v}" for k, v in sorted(res.skipped.items())
            )
        print(line, file=sys.stderr)
        status = res.status
    else:
        if args.compact and suffix != ".mcap":
            raise LogFileError(f"{args.out}: --compact is for .mcap output")
        count, status = export(
            args.log,
            args.out,
            id_filters=filters,
            start=args.start,
            stop=args.stop,
            writer_kwargs={"frames_per_message": 256} if args.compact else None,
        )
        print(f"export: {count} frames written to {args.out}", file=sys.stderr)
        kind = suffix.lstrip(".").upper()
        for name, number in status.channel_numbers.items():
            print(f"export: channel {name!r} is {kind} channel {number + 1}", file=sys.stderr)
    if status.truncated:
        print(
            f"bess-hil: warning: {args.log} is truncated ({status.problem}):"
            f" exported up to log time {status.log_time_reached:.3f} s",
            file=sys.stderr,
        )
    return 0
