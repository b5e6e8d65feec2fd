"""The fast /signals record text (bus_sim/logs/signals_json.py) is byte for byte the generic encoder's
(bus_sim/mcaplog/codec.py ``dumps``) for the same dict, whatever the values."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from bus_sim.logs.signals_json import signals_json
from bus_sim.mcaplog.codec import dumps

VALUES = [
    0.0, -0.0, 5e-324, 1e-300, 1.7976931348623157e308, 0.1, -3.25, 1e16, 2**70, -5, 0, None,
    True, False, math.inf, -math.inf, math.nan, np.float64(0.5), np.int64(3), "text",
]  # fmt: skip


def _generic(tick, counter, signals) -> bytes:
    record = {"tick": tick, "counter": counter}
    record.update(signals)
    return dumps(record)


def test_random_records_equal_the_generic_encoder():
    rng = random.Random(7)
    for _ in range(5000):
        signals = {
            f"Sig{i}": rng.choice([*VALUES, rng.uniform(-1e6, 1e6), rng.random()])
            for i in range(rng.randint(0, 5))
        }
        tick = rng.choice([0, 7, 2**40, -1, True, None])
        counter = rng.choice([None, 0, 15, 3.0])
        assert signals_json(tick, counter, signals) == _generic(tick, counter, signals)


@pytest.mark.parametrize(
    "signals",
    [{"tick": 1.0, "a": 2}, {"counter": None}, {"b%s": 1, "c%%": 2.5, "é": 1}, {}],
)
def test_odd_signal_names_equal_the_generic_encoder(signals):
    assert signals_json(4, 2, signals) == _generic(4, 2, signals)


def test_a_logged_est_record():
    signals = {"PowerEstimate": 0.0625, "SocEstimate": None}
    assert signals_json(12, 3, signals) == (
        b'{"tick":12,"counter":3,"PowerEstimate":0.0625,"SocEstimate":null}'
    )
