"""``bess-hil dbc [SCENARIO] [--bitrate N] [--write PATH]``: the message table and the bus load.

Prints every message kind of the DBC (id range over the node-IDs, DLC, cycle time, sender,
signals with bit position, scaling, range, unit, SNA and value tables). With a scenario file
(or ``--nodes N``) it adds the bus load of that traffic at the DBC cycle times, per bitrate
(125k, 250k, 500k, 1M, or the one ``--bitrate`` names), with worst-case bit stuffing, and
warns on stderr above 70%. The load counts the frames of the scenario's SecOC profile
(``[security] profile``; ``--profile classic|fd`` for another one, or for ``--nodes``):
``classic`` keeps 8-byte classic frames, ``fd`` sends 24-byte CAN FD frames whose data phase
runs at 2 Mbit/s, as on the simulated bus. ``--profile`` alone prints the secured layout.
``--write PATH`` writes the DBC generated from ``dbc/layout.py`` (every message for every
node-ID 1..127; with ``--profile`` its secured DBC) to PATH and prints nothing else.
"""

from __future__ import annotations

import argparse
import sys

from bus_sim import busload
from bus_sim.cli.argtypes import finite_float
from dbc import layout
from dbc.codec import NODE_ID_MAX, NODE_ID_MIN
from dbc.errors import DbcError


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "dbc",
        help="print the DBC message table and a scenario's bus load",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("scenario", nargs="?", metavar="SCENARIO", help="scenario file (TOML)")
    p.add_argument("--bitrate", type=int, metavar="N", help="only this bitrate, bit/s")
    p.add_argument(
        "--nodes",
        type=int,
        metavar="N",
        help="bus load of nodes 1..N (without a scenario)",
    )
    p.add_argument(
        "--tick-ms",
        type=finite_float(),  # range checked in run()
        metavar="MS",
        help="wall-clock milliseconds per tick on the bus (default: the DBC cycle time)",
    )
    p.add_argument(
        "--write",
        metavar="PATH",
        help="write the DBC (generated from dbc/layout.py) to PATH and exit",
    )
    p.add_argument(
        "--profile",
        choices=("off", "classic", "fd"),
        help="the secured layout of a SecOC profile (with --write: its DBC; with SCENARIO or "
        "--nodes: the bus load in its frames, instead of the scenario's profile); docs/secoc.md",
    )
    p.set_defaults(func=run)


def _fmt_num(x: float) -> str:
    return f"{x:.10g}"


def _ids(spec) -> str:
    if spec.function_code is None:
        return f"0x{spec.dbc_frame_id:03X}"
    lo, hi = spec.frame_id(NODE_ID_MIN), spec.frame_id(NODE_ID_MAX)
    return f"0x{lo:03X}..0x{hi:03X}"


def _names(kind: str, spec) -> str:
    if spec.function_code is None:
        return kind
    return f"{kind}_{NODE_ID_MIN}..{kind}_{NODE_ID_MAX}"


def message_table(codec) -> str:
    """The message table as text: one block per message kind (all node-IDs in one row)."""
    lines = [
        f"DBC {codec.path}",
        f"Per-node messages: frame id = function code + node-ID n ({NODE_ID_MIN}..{NODE_ID_MAX});",
        "the DBC holds one message per node (<kind>_<n>, attributes FunctionCode and NodeId).",
        "Intel byte order, classic CAN; E2E = CRC-8 SAE J1850 over the frame id (2 bytes LE)",
        "and bytes 1..7, alive counter 0..15. Heartbeat: CiA 301, DLC 1, the NMT state.",
        "",
        f"{'ids':<13} {'kind':<10} {'DBC names':<27} {'DLC':>3}  {'cycle':<8} {'from':<7} E2E",
    ]
    # not codec kinds (dbc/nmt.py and the node read them), in the DBC for DBC tools
    extra = (layout.NMT, layout.RUN_END)
    table: list[tuple[int, str]] = [
        (
            m.function_code,
            f"0x{m.function_code:03X}{'':<8} {m.kind:<10} {m.kind:<27} {m.length:>3}  "
            f"{'-':<8} {m.sender:<7} no",
        )
        for m in extra
    ]
    for kind, spec in codec.messages.items():
        cycle = f"{spec.cycle_time_ms} ms" if spec.cycle_time_ms else "-"
        first = spec.frame_id(NODE_ID_MIN) if spec.function_code is not None else spec.dbc_frame_id
        table.append(
            (
                first,
                f"{_ids(spec):<13} {kind:<10} {_names(kind, spec):<27} {spec.length:>3}  "
                f"{cycle:<8} {','.join(spec.senders):<7} {'yes' if spec.e2e else 'no'}",
            )
        )
    lines += [text for _, text in sorted(table, key=lambda r: r[0])]
    lines.append("")
    for m in extra:
        lines.append(f"{m.kind} (0x{m.function_code:03X}): {m.comment}".rstrip())
        lines.append(f"    {'bits':<7} {'signal':<17} notes")
        for sig in m.signals:
            values = ", ".join(f"{k} {v}" for k, v in (sig.choices or {}).items())
            bits = f"{sig.start}..{sig.start + sig.length - 1}"
            note = values or f"unit {sig.unit}"
            lines.append(f"    {bits:<7} {sig.name:<17} {note}".rstrip())
        lines.append("")
    for kind, spec in codec.messages.items():
        lines.append(f"{kind} ({_ids(spec)}): {spec.comment}".rstrip())
        lines.append(
            f"    {'bits':<7} {'signal':<17} {'scale':>7} {'offset':>6}  "
            f"{'range':<22} {'unit':<7} notes"
        )
        rows = []
        if spec.e2e:
            rows.append((0, "0..7", "Crc", "1", "0", "[0, 255]", "1", "E2E CRC-8"))
            rows.append((8, "8..11", "AliveCounter", "1", "0", "[0, 15]", "1", "E2E alive counter"))
        for sig in spec.signals:
            notes = []
            if sig.sna is not None:
                notes.append(f"SNA = raw 0x{sig.sna:X} (None)")
            if sig.choices:
                notes.append(", ".join(f"{k} {v}" for k, v in sig.choices.items()))
            rows.append(
                (
                    sig.start,
                    f"{sig.start}..{sig.start + sig.length - 1}",
                    sig.name,
                    _fmt_num(sig.scale),
                    _fmt_num(sig.offset),
                    f"[{_fmt_num(sig.minimum)}, {_fmt_num(sig.maximum)}]",
                    sig.unit,
                    "; ".join(notes),
                )
            )
        for _start, bits, name, scale, offset, rng, unit, note in sorted(rows):
            lines.append(
                f"    {bits:<7} {name:<17} {scale:>7} {offset:>6}  {rng:<22} {unit:<7} "
                f"{note}".rstrip()
            )
        lines.append("")
    return "\n".join(lines)


def load_table(report, title: str, marked: int | None = None) -> str:
    """The bus-load report as text."""
    lines = [title]
    data_rate = f"{report.data_bitrate / 1e6:g} Mbit/s"
    for t in report.traffic:
        if t.data_bits_per_frame:
            lines.append(
                f"    {t.name:<10} {t.count:>3} x {t.frames_per_s:>7.3f} frames/s x "
                f"{t.bits_per_frame} + {t.data_bits_per_frame} bits (CAN FD: nominal + data "
                f"phase) = {t.bits_per_s:.0f} + {t.data_bits_per_s:.0f} bit/s"
            )
            continue
        lines.append(
            f"    {t.name:<10} {t.count:>3} x {t.frames_per_s:>7.3f} frames/s x "
            f"{t.bits_per_frame} bits = {t.bits_per_s:>9.0f} bit/s"
        )
    data = (
        f" + {report.data_bits_per_s:.0f} bit/s of CAN FD data phase at {data_rate}"
        if report.data_bits_per_s
        else ""
    )
    lines.append(
        f"    total      {report.frames_per_s:.1f} frames/s, {report.bits_per_s:.0f} bit/s"
        f"{data} ({report.stuffing}-case bit stuffing)"
    )
    lines.append(f"    {'bitrate':>15} {'load':>6}")
    for bitrate, load in report.loads.items():
        mark = "  (scenario bitrate)" if bitrate == marked else ""
        flag = f"  > {busload.WARN_LOAD:.0%}" if load > busload.WARN_LOAD else ""
        lines.append(f"    {bitrate / 1000:>8g} kbit/s {load:>6.1%}{flag}{mark}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from dbc.codec import get_codec

    profile = args.profile
    if args.write:
        from dbc.generate import write

        if (
            args.scenario
            or args.nodes is not None
            or args.bitrate is not None
            or args.tick_ms is not None
        ):
            raise busload.BusLoadError("--write takes no SCENARIO, --nodes, --bitrate or --tick-ms")
        try:
            print(write(args.write, None if profile == "off" else profile))
        except OSError as exc:
            raise DbcError(f"{args.write}: cannot write the DBC: {exc.strerror}") from exc
        return 0
    codec = get_codec()
    if args.bitrate is not None and not 0 < args.bitrate <= 1_000_000:
        raise busload.BusLoadError(
            f"--bitrate {args.bitrate}: CAN (nominal) bitrates are 1..1000000 bit/s"
        )
    if args.nodes is not None and not 1 <= args.nodes <= NODE_ID_MAX:
        raise busload.BusLoadError(f"--nodes {args.nodes}: must be 1..{NODE_ID_MAX}")
    if args.scenario and args.nodes is not None:
        raise busload.BusLoadError("give a SCENARIO or --nodes, not both")
    if (args.bitrate is not None or args.tick_ms is not None) and not (args.scenario or args.nodes):
        raise busload.BusLoadError("--bitrate and --tick-ms need a SCENARIO or --nodes")
    tick_s = None
    if args.tick_ms is not None:
        if not args.tick_ms > 0:
            raise busload.BusLoadError(f"--tick-ms {args.tick_ms}: must be positive")
        tick_s = args.tick_ms / 1000.0
        if not tick_s > 0:
            raise busload.BusLoadError(f"--tick-ms {args.tick_ms:g}: too small to be a tick")
    bitrates = (args.bitrate,) if args.bitrate is not None else busload.BITRATES

    scenario = None
    if args.scenario:  # read (and checked) before anything is printed
        from hil_scenarios.loader import load_scenario

        scenario = load_scenario(args.scenario)
    if profile not in (None, "off"):
        from bus_sim.cli.secoc_table import profile_table

        print(profile_table(profile))
    else:
        print(message_table(codec))
    if not (args.scenario or args.nodes):
        return 0
    if scenario is not None:
        node_ids = scenario.node_ids
        marked = scenario.timing.bitrate
        own = scenario.security.profile
        what = (
            f"scenario {scenario.name!r} ({scenario.n} nodes; simulated period "
            f"{scenario.timing.period_s:g} s per tick)"
        )
        if profile is None:
            profile = own
            frames = f"SecOC profile {own} ([security])" if own != "off" else "plain frames"
        else:
            frames = f"SecOC profile {profile} (--profile; the scenario's: {own})"
    else:
        node_ids = list(range(1, args.nodes + 1))
        marked = None
        what = f"nodes 1..{args.nodes}"
        profile = profile or "off"
        frames = f"SecOC profile {profile} (--profile)" if profile != "off" else "plain frames"
    sensors = scenario is not None and scenario.sensors is not None  # its Sense and Soc frames
    report = busload.node_load(node_ids, bitrates, "worst", tick_s, profile, sensors)
    tick = f"{args.tick_ms:g} ms per tick" if tick_s is not None else "DBC cycle times"
    print(load_table(report, f"Bus load of {what} at {tick}, {frames}:", marked))
    for bitrate in report.over(busload.WARN_LOAD):
        print(
            f"bess-hil: warning: bus load {report.loads[bitrate]:.1%} at "
            f"{bitrate / 1000:g} kbit/s exceeds {busload.WARN_LOAD:.0%}",
            file=sys.stderr,
        )
    return 0


__all__ = ["add_subparser", "run", "message_table", "load_table"]
