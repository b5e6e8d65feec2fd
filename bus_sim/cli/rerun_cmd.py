"""``bess-hil rerun LOG``: drive fresh nodes from a log's Meas and Sync frames, compare frames.

Each node of the log's scenario (estimator kind from the log's ``run`` record) is fed the
frames it listens to, in log order, without a bus; its Est, Diag, Heartbeat and Cmd frames must
equal the recorded ones, data bytes and order, tick by tick and node by node. Exit 0 and a summary
(frames compared, per message) when they do; exit 1 and the first difference (tick, time,
node, message, signal values recorded vs now) when they do not. This is how to check that a
code change did not alter the nodes' behaviour: record a log before, rerun it after.
"""

from __future__ import annotations

import argparse
import sys


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "rerun",
        help="re-run a log's nodes from its recorded Meas/Sync frames and compare their frames",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("log", metavar="LOG", help="MCAP log of bess-hil run")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.analysis.rerun import rerun_log

    result = rerun_log(args.log, progress=not args.quiet)
    if result.truncated:
        print(
            f"bess-hil: warning: {args.log} is truncated ({result.problem}):"
            " compared up to its last complete tick",
            file=sys.stderr,
        )
    if "realtime" in result.mode:
        print(
            f"bess-hil: warning: {args.log} is a real-time run ({result.mode}): its frames are"
            " logged as they arrived, so a difference may be one of timing, not of the nodes",
            file=sys.stderr,
        )
    print(result.summary())
    if result.difference is not None:
        print(result.difference.describe())
        return 1
    return 0
