"""Hostile frames as ``inject`` hooks of the tick engine: what an adversary on the bus could send.

Each kind is a function ``make(scenario, seed) -> inject`` where ``inject(tick)`` returns the
frames to put on the bus at the start of ``tick``, before the simulator's own frames
(:meth:`bus_sim.core.engine.TickEngine.send_tick`). They are what ``bench/hostile_frames.py``
measures and ``tests/test_hostile_frames.py`` checks. Ticks: the attack window is
``[start, start + length)`` (default: the whole run after tick 10).

================ ===========================================================================
unknown_cmd      a valid-CRC Cmd of node 14 (id 0x28E, not in Case 1) every tick
sync_ahead       one forged Sync 16 ticks ahead of the tick (the first tick of the window)
sync_ahead_each  a forged Sync 16 ticks ahead in every tick of the window
sync_repeated    19 copies of the previous tick's Sync every tick (with the real one: 20)
sync_behind      a Sync 5 ticks behind every tick
sync_period      a Sync of the tick with another period every tick
forged_cmd       a valid Cmd of 5.0/h (discharge) for node 1 every tick, with its real counter
random_frames    8 frames per tick: random ids around ours (0x000..0x7FF, half on our function
                 codes), random lengths 0..8 and bytes
valid_random     4 frames per tick with valid CRC and random in-range values on the ids the
                 nodes listen to (neighbours' Est, Meas) with a random alive counter
================ ===========================================================================
"""

from __future__ import annotations

from collections.abc import Callable

import can
import numpy as np

from dbc.codec import FUNCTION_CODES, Codec, get_codec

Inject = Callable[[int], list[can.Message]]

#: Node-ID of the unknown-id Cmd (0x280 + 14 = 0x28E): not a node of Case 1.
UNKNOWN_NODE = 14
FORGED_SETPOINT = 5.0  # 1/h, the DBC's largest PowerSetpoint


def _frame(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def _sync(codec: Codec, tick: int, period_ms: int) -> can.Message:
    return codec.encode("Sync", None, {"Tick": tick % 2**32, "PeriodMs": period_ms})


def _window(start: int, length: int | None) -> Callable[[int], bool]:
    return lambda k: k >= start and (length is None or k < start + length)


def make(kind: str, scenario, seed: int = 0, start: int = 10, length: int | None = None) -> Inject:
    """The ``inject`` hook of hostile ``kind`` (see the module docstring)."""
    try:
        build = KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown hostile kind {kind!r} (one of {', '.join(KINDS)})") from None
    return build(scenario, np.random.default_rng(seed), _window(start, length), start)


def _unknown_cmd(sc, rng, on, start) -> Inject:
    codec = get_codec()
    sp = {"PowerSetpoint": 0.5, "Mode": 1}
    return lambda k: [codec.encode("Cmd", UNKNOWN_NODE, sp, counter=k)] if on(k) else []


def _period(sc) -> int:
    return round(sc.timing.period_s * 1000)


def _sync_ahead(sc, rng, on, start) -> Inject:
    codec, period = get_codec(), _period(sc)
    return lambda k: [_sync(codec, k + 16, period)] if k == start else []


def _sync_ahead_each(sc, rng, on, start) -> Inject:
    codec, period = get_codec(), _period(sc)
    return lambda k: [_sync(codec, k + 16, period)] if on(k) else []


def _sync_repeated(sc, rng, on, start) -> Inject:
    codec, period = get_codec(), _period(sc)
    return lambda k: [_sync(codec, k - 1, period) for _ in range(19)] if on(k) and k else []


def _sync_behind(sc, rng, on, start) -> Inject:
    codec, period = get_codec(), _period(sc)
    return lambda k: [_sync(codec, k - 5, period)] if on(k) and k >= 5 else []


def _sync_period(sc, rng, on, start) -> Inject:
    codec, period = get_codec(), _period(sc)
    return lambda k: [_sync(codec, k, period // 2)] if on(k) else []


def _forged_cmd(sc, rng, on, start) -> Inject:
    codec = get_codec()
    node = sc.node_ids[0]
    sp = {"PowerSetpoint": FORGED_SETPOINT, "Mode": 1}
    return lambda k: [codec.encode("Cmd", node, sp, counter=k)] if on(k) else []


def _random_frames(sc, rng, on, start) -> Inject:
    codes = list(FUNCTION_CODES.values())

    def inject(k: int) -> list[can.Message]:
        if not on(k):
            return []
        out = []
        for _ in range(8):
            if rng.random() < 0.5:
                fid = int(rng.choice(codes)) + int(rng.integers(0, 16))
            else:
                fid = int(rng.integers(0, 0x800))
            n = int(rng.integers(0, 9))
            out.append(_frame(fid, rng.integers(0, 256, n, dtype=np.uint8).tobytes()))
        return out

    return inject


def random_values(codec: Codec, kind: str, rng: np.random.Generator) -> dict:
    """Random in-range physical values for every signal of ``kind`` (SNA sometimes)."""
    out: dict[str, float | None] = {}
    for sig in codec.messages[kind].signals:
        if sig.sna is not None and rng.random() < 0.1:
            out[sig.name] = None
        elif sig.choices:
            out[sig.name] = int(rng.choice(list(sig.choices)))
        else:
            raw = int(rng.integers(sig.raw_min, sig.raw_max + 1))
            value = raw * sig.scale + sig.offset
            out[sig.name] = min(max(value, sig.minimum), sig.maximum)
    return out


def _valid_random(sc, rng, on, start) -> Inject:
    codec = get_codec()
    ids = list(sc.node_ids)

    def inject(k: int) -> list[can.Message]:
        if not on(k):
            return []
        out = []
        for _ in range(4):
            kind = "Est" if rng.random() < 0.5 else "Meas"
            node = int(rng.choice(ids))
            values = random_values(codec, kind, rng)
            out.append(codec.encode(kind, node, values, counter=int(rng.integers(0, 16))))
        return out

    return inject


KINDS: dict[str, Callable[..., Inject]] = {
    "unknown_cmd": _unknown_cmd,
    "sync_ahead": _sync_ahead,
    "sync_ahead_each": _sync_ahead_each,
    "sync_repeated": _sync_repeated,
    "sync_behind": _sync_behind,
    "sync_period": _sync_period,
    "forged_cmd": _forged_cmd,
    "random_frames": _random_frames,
    "valid_random": _valid_random,
}
