"""The example DUT (examples/dut_node.py) with one fault of its own, for tests of ``sim --dut``.

Usage::

    python tests/external_nodes/faulty_dut.py [--est-offset X] [--ignore-start] [--cmd-first]
        CONFIG --interface zmq --channel CHANNEL

Everything after its own options is the example's command line (its ``--print-config`` JSON
and python-can's bus options). The faults, each on top of the example's node:

``--est-offset X``  every Est it sends carries PowerEstimate + X (its own state, its Cmd and
                    what it computes are the example's: only the frame is off);
``--ignore-start``  it never obeys NMT Start (it stays pre-operational, sending its
                    pre-operational heartbeat every 0.5 s, as the example does while waiting);
``--cmd-first``     it sends its Cmd first in every tick, then Est (and Diag, Heartbeat).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "dut_node.py"


def _example():
    spec = importlib.util.spec_from_file_location("dut_node", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--est-offset", type=float, default=0.0)
    parser.add_argument("--ignore-start", action="store_true")
    parser.add_argument("--cmd-first", action="store_true")
    ours, rest = parser.parse_known_args(argv)
    dut = _example()

    class FaultyNode(dut.Node):
        def on_nmt(self, data: bytes):
            if ours.ignore_start and len(data) == 2 and data[0] == dut.START:
                return []
            return super().on_nmt(data)

        def answer(self, tick: int):
            out = super().answer(tick)
            est_id = self.send["Est"]
            if ours.est_offset:
                for i, frame in enumerate(out):
                    if frame.arbitration_id == est_id:
                        values = self.f.decode(frame, e2e=True)
                        power = values["PowerEstimate"] + ours.est_offset
                        out[i] = self.f.encode(
                            est_id, tick, PowerEstimate=power, SocEstimate=values["SocEstimate"]
                        )
            if ours.cmd_first and out:
                out = out[-1:] + out[:-1]  # the Cmd (always last) first
            return out

    dut.Node = FaultyNode  # the example's main() makes its node of this class
    return dut.main(rest)


if __name__ == "__main__":
    sys.exit(main())
