"""``bess-hil dbc [SCENARIO] [--bitrate N]``: the message table and the bus load.

Prints every message of the DBC (ids, cycle time, sender, signals with bit position,
scaling, range, unit, SNA and value tables). With a scenario file (or ``--nodes N``) it adds
the bus load of that traffic at the DBC cycle times, per bitrate (125k, 250k, 500k, 1M, or
the one ``--bitrate`` names), with worst-case bit stuffing, and warns on stderr above 70%.
"""

from __future__ import annotations

import argparse
import sys

from bus_sim import busload


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "dbc",
        help="print the DBC message table and a scenario's bus load",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("scenario", nargs="?", metavar="SCENARIO", help="scenario file (TOML)")
    p.add_argument("--bitrate", type=int, metavar="N", help="only this bitrate, bit/s")
    p.add_argument(
        "--nodes", type=int, metavar="N", help="bus load of nodes 1..N (without a scenario)"
    )
    p.add_argument(
        "--tick-ms",
        type=float,
        metavar="MS",
        help="wall-clock milliseconds per tick on the bus (default: the DBC cycle time)",
    )
    p.set_defaults(func=run)


def _fmt_num(x: float) -> str:
    return f"{x:.10g}"


def _ids(spec) -> str:
    if spec.function_code is None:
        return f"0x{spec.dbc_frame_id:03X}"
    return f"0x{spec.function_code:03X}+n"


def message_table(codec) -> str:
    """The message table as text."""
    lines = [
        f"DBC {codec.path}",
        "Per-node messages: frame id = function code + node-ID n (1..127); the DBC defines",
        "each at node 1's id. Intel byte order, classic CAN, 8 bytes; E2E = CRC-8 SAE J1850",
        "over the frame id (2 bytes LE) and bytes 1..7, alive counter 0..15.",
        "",
    ]
    for kind, spec in codec.messages.items():
        cycle = f"{spec.cycle_time_ms} ms" if spec.cycle_time_ms else "-"
        e2e = "E2E" if spec.e2e else "no E2E"
        lines.append(
            f"{_ids(spec):<9} {kind:<10} cycle {cycle:<8} from {','.join(spec.senders):<7} {e2e}"
        )
        if spec.comment:
            lines.append(f"    {spec.comment}")
        lines.append(
            f"    {'bits':<7} {'signal':<17} {'scale':>7} {'offset':>6}  "
            f"{'range':<22} {'unit':<7} notes"
        )
        dbc_msg = codec.db.get_message_by_frame_id(spec.dbc_frame_id)
        payload = {s.name: s for s in spec.signals}
        for sig in sorted(dbc_msg.signals, key=lambda s: s.start):
            bits = f"{sig.start}..{sig.start + sig.length - 1}"
            ours = payload.get(sig.name)
            if ours is None:  # E2E field
                rng = f"[0, {(1 << sig.length) - 1}]"
                unit = sig.unit or ""
                note = "E2E CRC-8" if sig.name == "Crc" else "E2E alive counter"
                scale, offset = "1", "0"
            else:
                rng = f"[{_fmt_num(ours.minimum)}, {_fmt_num(ours.maximum)}]"
                unit = ours.unit
                notes = []
                if ours.sna is not None:
                    notes.append(f"SNA = raw 0x{ours.sna:X} (None)")
                if ours.choices:
                    notes.append(", ".join(f"{k} {v}" for k, v in ours.choices.items()))
                note = "; ".join(notes)
                scale, offset = _fmt_num(ours.scale), _fmt_num(ours.offset)
            lines.append(
                f"    {bits:<7} {sig.name:<17} {scale:>7} {offset:>6}  {rng:<22} {unit:<7} "
                f"{note}".rstrip()
            )
        lines.append("")
    return "\n".join(lines)


def load_table(report, title: str, marked: int | None = None) -> str:
    """The bus-load report as text."""
    lines = [title]
    for t in report.traffic:
        lines.append(
            f"    {t.name:<10} {t.count:>3} x {t.frames_per_s:>7.3f} frames/s x "
            f"{t.bits_per_frame} bits = {t.bits_per_s:>9.0f} bit/s"
        )
    lines.append(
        f"    total      {report.frames_per_s:.1f} frames/s, {report.bits_per_s:.0f} bit/s "
        f"({report.stuffing}-case bit stuffing)"
    )
    lines.append(f"    {'bitrate':>15} {'load':>6}")
    for bitrate, load in report.loads.items():
        mark = "  (scenario bitrate)" if bitrate == marked else ""
        flag = f"  > {busload.WARN_LOAD:.0%}" if load > busload.WARN_LOAD else ""
        lines.append(f"    {bitrate / 1000:>8g} kbit/s {load:>6.1%}{flag}{mark}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from bms_node.codec import NODE_ID_MAX, get_codec

    codec = get_codec()
    if args.bitrate is not None and not 0 < args.bitrate <= 1_000_000:
        raise busload.BusLoadError(
            f"--bitrate {args.bitrate}: classic CAN bitrates are 1..1000000 bit/s"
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
    bitrates = (args.bitrate,) if args.bitrate is not None else busload.BITRATES

    print(message_table(codec))
    if not (args.scenario or args.nodes):
        return 0
    if args.scenario:
        from hil_scenarios.loader import load_scenario

        scenario = load_scenario(args.scenario)
        node_ids = scenario.node_ids
        marked = scenario.timing.bitrate
        what = (
            f"scenario {scenario.name!r} ({scenario.n} nodes; simulated period "
            f"{scenario.timing.period_s:g} s per tick)"
        )
    else:
        node_ids = list(range(1, args.nodes + 1))
        marked = None
        what = f"nodes 1..{args.nodes}"
    report = busload.node_load(node_ids, bitrates, "worst", tick_s)
    tick = f"{args.tick_ms:g} ms per tick" if tick_s is not None else "DBC cycle times"
    print(load_table(report, f"Bus load of {what} at {tick}:", marked))
    for bitrate in report.over(busload.WARN_LOAD):
        print(
            f"bess-hil: warning: bus load {report.loads[bitrate]:.1%} at "
            f"{bitrate / 1000:g} kbit/s exceeds {busload.WARN_LOAD:.0%}",
            file=sys.stderr,
        )
    return 0


__all__ = ["add_subparser", "run", "message_table", "load_table"]
