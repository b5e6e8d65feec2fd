"""The options every judging command shares (``run``, ``simulate``, ``sim``): ``--check``,
``--duration-h``, ``--summary-json``, and writing the machine-readable result."""

from __future__ import annotations

import argparse
import json
import math

from bus_sim.cli.argtypes import positive_float


def add_result_arguments(parser: argparse.ArgumentParser, check: bool = True) -> None:
    """``--check``, ``--duration-h H`` and ``--summary-json FILE`` on ``parser``."""
    if check:
        parser.add_argument(
            "--check",
            action="store_true",
            help="exit 1 when the verdict is outside (a metric beyond its bound, no live "
            "node, no Cmd, an unscripted loss, a split graph); see the README's exit codes",
        )
    parser.add_argument(
        "--duration-h",
        type=positive_float(),
        metavar="H",
        help="run the scenario for H hours (at most its timing.duration_h; recorded in the "
        "log's run metadata) without editing its file",
    )
    parser.add_argument(
        "--summary-json",
        metavar="FILE",
        help="write the result as JSON: metrics, bounds, verdict, node coverage, losses, "
        "exit code (README: 'Machine-readable result')",
    )


def check_summary_path(args: argparse.Namespace) -> None:
    """Refuse a ``--summary-json`` path that cannot be written, before the run."""
    path = args.summary_json
    if path:
        from bus_sim.outpath import check_output_path

        check_output_path(path, "--summary-json")


def with_network(document: dict, result) -> dict:
    """``document`` with the run's DC network figures (``network``: voltages in V, powers in W,
    energies in Wh, as the summary's network lines; a float that is not finite is null), when
    its scenario has a ``[network]``."""
    network = getattr(result, "network", None)
    soc_error = getattr(result, "soc_error", None)
    if soc_error:  # [sensors]: the nodes' own SoC estimates against the true SoC
        document = {**document, "soc_error": {**soc_error, "final": {
            str(k): v for k, v in (soc_error.get("final") or {}).items()}}}  # fmt: skip
    if not network:
        return document

    def finite(x):
        if isinstance(x, float):
            return x if math.isfinite(x) else None
        if isinstance(x, dict):
            return {str(k): finite(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [finite(v) for v in x]
        return x

    return {**document, "network": finite(network)}


def write_summary_json(args: argparse.Namespace, document: dict) -> None:
    """Write ``document`` to ``--summary-json`` (atomically), when given."""
    path = args.summary_json
    if not path:
        return
    from bus_sim.outpath import atomic_output

    with atomic_output(path, "--summary-json") as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(document, f, indent=2, sort_keys=False, allow_nan=False)
        f.write("\n")
