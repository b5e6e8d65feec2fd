"""Fuzz (issue 13): random frames into a node and into the simulator, random byte flips and cuts
of a log through the readers. Every case ends in a result or a one-line error within a time
bound: never a traceback (any other exception fails the test), never a hang (hypothesis'
deadline per example), never a non-finite estimate or a set-point beyond the rating.

In CI the examples come from a fixed seed (``derandomize``): the same inputs every run. A longer,
random run is one variable away::

    BESS_HIL_FUZZ_EXAMPLES=5000 python -m pytest -q tests/test_fuzz_frames.py

(``BESS_HIL_FUZZ_EXAMPLES`` > the CI count also turns ``derandomize`` off, so every long run
tries new inputs; hypothesis prints the seed of a failure to reproduce it.)
"""

from __future__ import annotations

import os
import re
from collections import Counter
from datetime import timedelta

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from bms_node.node import BmsNode, NodeConfig
from bus_sim.core.engine import TickEngine
from bus_sim.faults.hostile import random_values
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog.reader import McapFile
from bus_sim.runners import run_in_loop
from dbc.codec import FUNCTION_CODES, SYNC_ID, get_codec
from dbc.errors import LogFileError
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

CI_EXAMPLES = 150
EXAMPLES = int(os.environ.get("BESS_HIL_FUZZ_EXAMPLES", CI_EXAMPLES))
FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=EXAMPLES <= CI_EXAMPLES,
    deadline=timedelta(seconds=5),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    database=None,
)

#: Shares of the examples that must get past the checks and run: about half of what the CI
#: seed's 150 examples give (measured in brackets), so a strategy or a check that stops letting
#: inputs through fails instead of passing idle. Node: it answered a real Sync (149/150), it
#: took in a random frame that passed its checks (19/150). Simulator: a random frame counted by
#: kind (83/150), a random set-point applied to the plant (30/150). Log: the damaged file still
#: gives messages (126/150), load_run still gives a trace (91/150).
NODE_ANSWERED_SHARE = 0.9
NODE_TOOK_SHARE = 0.06
SIM_ACCEPTED_SHARE = 0.25
SIM_SETPOINT_SHARE = 0.1
LOG_MESSAGES_SHARE = 0.4
LOG_TRACE_SHARE = 0.3

CODEC = get_codec()
OUR_IDS = [0, SYNC_ID] + [code + n for code in FUNCTION_CODES.values() for n in range(0, 16)]


def _scenario(duration_h: float = 0.05):
    text = re.sub(
        r"duration_h = [0-9.]+", f"duration_h = {duration_h}", shipped("case1").read_text()
    )
    return loads_scenario(text, source=str(shipped("case1")), name="case1_fuzz")


SCENARIO = _scenario()

# --------------------------------------------------------------------------- frame strategies
ids = st.one_of(st.sampled_from(OUR_IDS), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF))


@st.composite
def raw_frames(draw) -> can.Message:
    """Any frame: an id around ours (or any 11/29-bit one), 0..8 bytes (64 for FD), flags."""
    fid = draw(ids)
    fd = draw(st.booleans()) and draw(st.booleans())
    data = draw(st.binary(min_size=0, max_size=64 if fd else 8))
    return can.Message(
        arbitration_id=fid,
        data=data,
        is_extended_id=fid > 0x7FF or draw(st.booleans()) and draw(st.booleans()),
        is_fd=fd,
        is_remote_frame=draw(st.integers(0, 15)) == 0,
        is_error_frame=draw(st.integers(0, 15)) == 0,
        check=False,
    )


@st.composite
def valid_frames(draw) -> can.Message:
    """A frame with a valid CRC and random in-range values (SNA too), random counter."""
    kind = draw(st.sampled_from(["Est", "Meas", "Cmd", "Diag", "Heartbeat", "Sync"]))
    # half of them from the scenario's nodes (what a node and the simulator listen to)
    node = None if kind == "Sync" else draw(st.sampled_from(SCENARIO.node_ids) | st.integers(1, 20))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    values = random_values(CODEC, kind, rng)
    return CODEC.encode(kind, node, values, counter=draw(st.integers(0, 15)))


frames = st.lists(st.one_of(raw_frames(), valid_frames()), min_size=1, max_size=60)


def _node(nid: int = 1) -> BmsNode:
    return BmsNode(NodeConfig.from_scenario(SCENARIO, nid))


def _sync(k: int) -> can.Message:
    return CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10_000})


def _meas(nid: int, k: int) -> can.Message:
    return CODEC.encode("Meas", nid, {"SoC": 0.8, "Load": 0.06}, counter=k)


def test_random_frames_into_a_node():
    """A node fed random frames between its real Meas/Sync: it never raises, answers each
    real Sync at most once, and its estimates and set-point stay finite and in range. The
    inputs exercise it: most examples have it answer its real Syncs, and random frames it
    takes in (they pass its checks) occur in a stated share of them."""
    tally: Counter[str] = Counter()

    @FUZZ
    @given(frames)
    def case(batch):
        node = _node()
        check = node.checker.check
        taken = [0]

        def counting(msg):
            decoded = check(msg)  # raises DecodeError for a frame it drops
            taken[0] += 1
            return decoded

        answers = 0
        for k, msg in enumerate(batch):
            node.checker.check = counting
            node.on_frame(msg)
            node.checker.check = check
            if k % 5 == 0:
                node.on_frame(_meas(1, k // 5))
                out = node.on_frame(_sync(k // 5))
                answers += sum(m.arbitration_id == CODEC.frame_id("Cmd", 1) for m in out)
        assert answers <= len(batch) // 5 + 1
        event(f"node: {'some' if sum(node.drops.values()) else 'no'} frames dropped")
        for value in (node.phat, node.ehat, node.power, node.z_power, node.z_soc):
            assert np.isfinite(value)
        assert abs(node.power) <= node.config.rating
        tally["examples"] += 1
        tally["answered a real Sync"] += answers > 0
        tally["took a random frame"] += taken[0] > 0

    case()
    print(f"node fuzz: {dict(tally)}")
    n = tally["examples"]
    assert n >= EXAMPLES // 2, tally
    assert tally["answered a real Sync"] >= NODE_ANSWERED_SHARE * n, tally
    assert tally["took a random frame"] >= NODE_TOOK_SHARE * n, tally


class _NoBus(can.BusABC):
    """A bus that carries nothing (the engine's checks are called directly)."""

    def __init__(self) -> None:
        super().__init__(channel="fuzz")

    def send(self, msg, timeout=None) -> None:
        pass

    def _recv_internal(self, timeout):
        return None, False


def test_random_frames_into_the_simulator():
    """The tick engine checks, counts and takes every frame: no exception, every frame is
    either counted by kind or dropped by reason (or a foreign Sync), and the plant keeps its
    limits. A stated share of the examples has frames accepted (counted by kind) and a
    set-point taken (the plant's power moved)."""
    tally: Counter[str] = Counter()

    @FUZZ
    @given(frames)
    def case(batch):
        engine = TickEngine(SCENARIO, _NoBus())
        alive = engine.alive(0)
        load = engine.loads(0.0)
        engine.send_tick(0, load, alive)
        before = np.array(engine.power, dtype=float)
        for i, msg in enumerate(batch):
            decoded = engine.account(msg, 0, i * 1e-3, True)
            engine.command(decoded)
        engine.hold_lost(alive)
        moved = bool((np.array(engine.power, dtype=float) != before).any())
        engine.advance(engine.dt_h)
        r = engine.result
        assert r.frames == len(batch)
        event(f"simulator: {'some frames accepted' if r.frame_counts else 'every frame dropped'}")
        assert sum(r.frame_counts.values()) + sum(r.drops.values()) + r.foreign_syncs == len(batch)
        rating = np.array([n.rating for n in SCENARIO.nodes])
        assert (np.abs(engine.power) <= rating).all()
        assert ((engine.soc >= 0) & (engine.soc <= 1)).all() and np.isfinite(engine.soc).all()
        engine.finish()
        tally["examples"] += 1
        tally["frames accepted"] += sum(r.frame_counts.values()) > 0
        tally["set-point taken"] += moved

    case()
    print(f"simulator fuzz: {dict(tally)}")
    n = tally["examples"]
    assert n >= EXAMPLES // 2, tally
    assert tally["frames accepted"] >= SIM_ACCEPTED_SHARE * n, tally
    assert tally["set-point taken"] >= SIM_SETPOINT_SHARE * n, tally


# ------------------------------------------------------------------------------- log fuzzing
@pytest.fixture(scope="module")
def small_log(tmp_path_factory) -> _Log:
    """A short run log (19 ticks) written with small chunks (4 kB of records): many chunks."""
    import functools

    from bus_sim.logs import runlog

    path = tmp_path_factory.mktemp("fuzzlog") / "small.mcap"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runlog, "McapLog", functools.partial(runlog.McapLog, chunk_size=4096))
        run_in_loop(SCENARIO, str(path), reply_timeout_s=2.0)
    mf = McapFile(str(path))
    assert len(mf._summary.chunk_indexes) >= 5
    messages = sum(1 for _ in mf.messages(lambda c, s: True))
    mf.close()
    log = _Log(path.read_bytes())
    log.messages = messages
    log.ticks = load_run(str(path)).trace.t.size
    assert log.ticks == SCENARIO.timing.n_ticks + 1 and messages > 20 * log.ticks
    return log


class _Log(bytes):
    """The log's bytes (and its message and tick counts), shown short in hypothesis' reports."""

    messages: int
    ticks: int

    def __repr__(self) -> str:
        return f"<run log, {len(self)} bytes>"


damage = st.tuples(
    st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=5),
    st.one_of(st.none(), st.floats(0, 1)),
)


def test_flipped_and_cut_logs_read_to_a_result_or_one_line(tmp_path, small_log):
    """Random byte flips and a random cut of a run log: the reader returns messages (those of
    the intact parts: never more than the log holds, all of them when nothing was damaged) or
    raises LogFileError with one line; load_run (every command's reader) returns a trace (no
    longer than the log's) or one LogFileError line. Nothing else. A stated share of the
    damaged logs still reads to a trace."""
    whole = small_log.messages
    ticks = small_log.ticks
    tally: Counter[str] = Counter()

    @FUZZ
    @given(damage)
    def case(case):
        flips, cut = case
        data = bytearray(small_log)
        for where, mask in flips:
            data[8 + int(where * (len(data) - 8))] ^= mask  # past the magic (tested apart)
        if cut is not None:
            data = data[: int(cut * len(data))]
        intact = data == small_log
        path = tmp_path / "fuzzed.mcap"
        path.write_bytes(bytes(data))
        tally["examples"] += 1
        tally["intact"] += intact
        try:
            mf = McapFile(str(path))
            n = sum(1 for _ in mf.messages(lambda c, s: True))
            mf.close()
            assert n <= whole, (n, whole)
            if intact:
                assert n == whole and not mf.damaged
            tally["reader: messages"] += n > 0
            event(f"reader: messages{', parts skipped' if mf.damaged else ''}")
        except LogFileError as exc:
            assert not intact, exc
            assert "\n" not in str(exc)
            event("reader: LogFileError")
        try:
            run = load_run(str(path))
            assert 0 < run.trace.t.size <= ticks
            if intact:
                assert run.trace.t.size == ticks and not run.damaged
            tally["load_run: a trace"] += 1
            event("load_run: a trace" + (" (damage skipped)" if run.damaged else ""))
        except LogFileError as exc:
            assert not intact, exc
            assert "\n" not in str(exc) and str(exc).startswith(str(path))
            event("load_run: LogFileError: " + str(exc)[len(str(path)) + 2 :].split("(")[0][:40])

    case()
    print(f"log fuzz: {dict(tally)}")
    n = tally["examples"]
    assert n >= EXAMPLES // 2, tally
    assert tally["intact"] >= 1, tally  # the undamaged log is among them: all of it read
    assert tally["reader: messages"] >= LOG_MESSAGES_SHARE * n, tally
    assert tally["load_run: a trace"] >= LOG_TRACE_SHARE * n, tally
