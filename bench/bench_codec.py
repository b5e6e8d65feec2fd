"""Encode/decode cost per frame: the bess-hil codec beside plain cantools, in one run.

    python bench/bench_codec.py [--number N] [--repeat R]

"ours" is the whole call: ``Codec.encode(kind, node, signals, counter)`` returns a
``can.Message`` with AliveCounter and CRC filled in; ``Codec.decode(msg)`` checks id,
length and CRC and returns a ``Decoded``; ``FrameChecker.check`` adds the alive-counter
check. "cantools" is ``Message.encode(dict)`` to bytes (the dict already holding
AliveCounter and Crc, nothing computed) and ``Message.decode(bytes)`` with its defaults
(scaling, choices). Best of R repeats of N calls, in microseconds per frame.
"""

from __future__ import annotations

import argparse
import timeit

import cantools

from dbc.codec import Mode, NodeState, get_codec

PAYLOADS = {
    "Est": {"PowerEstimate": 0.06, "SocEstimate": 0.65},
    "Meas": {"SoC": 0.8, "Load": 0.07},
    "Cmd": {"PowerSetpoint": -0.25, "Mode": Mode.Charge},
    "Diag": {
        "MaxXiPower": 0.45,
        "MaxXiSoc": 0.97,
        "FunnelViolations": 2,
        "DroppedFrames": 3,
        "Neighbours": 2,
    },
    "Heartbeat": {"NodeState": NodeState.Operational},
}


def best_us(func, number: int, repeat: int) -> float:
    return min(timeit.repeat(func, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--number", type=int, default=20_000)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    n, r = args.number, args.repeat

    codec = get_codec()
    db = cantools.database.load_file(str(codec.path))
    header = (
        f"{'message':<10} {'op':<7} {'ours us':>8} {'cantools us':>12} {'ratio':>6}"
        f"   {'checker us':>10}"
    )
    print(header)
    print("-" * len(header))
    node = 42
    ratios = {"encode": [], "decode": []}
    for kind, payload in PAYLOADS.items():
        dbc_msg = db.get_message_by_name(f"{kind}_{node}")
        msg = codec.encode(kind, node, payload, counter=1)
        plain = {k: int(v) if isinstance(v, (Mode, NodeState)) else v for k, v in payload.items()}
        if codec.messages[kind].e2e:
            plain.update(AliveCounter=1, Crc=msg.data[0])
        raw = bytes(msg.data)
        assert dbc_msg.encode(plain) == raw  # same bytes, so the same work is compared

        ours_enc = best_us(lambda k=kind, p=payload: codec.encode(k, node, p, 1), n, r)
        plain_enc = best_us(lambda m=dbc_msg, p=plain: m.encode(p), n, r)
        ours_dec = best_us(lambda m=msg: codec.decode(m), n, r)
        plain_dec = best_us(lambda m=dbc_msg, d=raw: m.decode(d), n, r)

        # the checker on a stream of valid frames: counters 0..15 cycling
        frames = [codec.encode(kind, node, payload, c) for c in range(16)]
        if not codec.messages[kind].e2e:
            frames = frames[:1] * 16  # no alive counter: the same frame, accepted each time
        rx = codec.checker()

        def check_stream(rx=rx, frames=frames):
            for f in frames:
                rx.check(f)

        check = best_us(check_stream, max(1, n // 16), r) / 16
        assert not rx.drops

        for op, ours, plain_us in (
            ("encode", ours_enc, plain_enc),
            ("decode", ours_dec, plain_dec),
        ):
            ratio = ours / plain_us
            ratios[op].append(ratio)
            extra = f"   {check:>10.2f}" if op == "decode" else ""
            print(f"{kind:<10} {op:<7} {ours:>8.2f} {plain_us:>12.2f} {ratio:>6.2f}{extra}")
    print("-" * len(header))
    for op, values in ratios.items():
        print(f"{op}: ours / cantools = {min(values):.2f} .. {max(values):.2f} (target <= 1.5)")


if __name__ == "__main__":
    main()
