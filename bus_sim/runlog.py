"""The MCAP log of a CAN-in-the-loop run: raw frames, decoded signals, ground truth, events.

Topics (JSON message encoding, JSON schemas; see README "MCAP log"):

``/can/<channel>``           every frame on the bus, schema ``bess_hil.CanFrame``
                             (:mod:`bus_sim.mcap_can`); log time = simulated time.
``/signals/<Kind>/<node>``   decoded signals per message kind and node (``/signals/Sync`` for
                             SYNC): ``{"tick", "counter", <signal>: number or null (SNA)}``,
                             schema ``bess_hil.signals.<Kind>``; plottable in Foxglove.
``/sim/truth``               the plant's ground truth per tick, schema ``bess_hil.SimTruth``:
                             ``{"tick", "t_h", "node_ids", "soc", "power", "load", "alive"}``.
``/sim/events``              faults and run events, schema ``bess_hil.SimEvent``:
                             ``{"t_h", "kind", "node", "detail"}``.
``/sim/bus``                 simulated bus only: one record per tick and channel, schema
                             ``bess_hil.SimBus``: ``{"tick", "t_h", "channel", "load",
                             "offered", "frames", "late", "backlog", "error_frames", "retransmissions",
                             "collisions"}`` (load: wire busy time / slot, at most 1;
                             offered: wire time of the frames offered for the tick / slot,
                             above 1 when they cannot fit; the last three running totals).

Metadata records, written first so that even a killed run's log names its scenario:
``scenario`` (name, source, text), ``versions`` (bess-hil, python-can, cantools, numpy, scipy,
python), ``run`` (interface, channel, mode, estimator, period_s), ``bess_hil.log`` (format
version and the embedded files). Attachments, also written first: the scenario file, every file
it uses (load CSVs) and the DBC (:mod:`bus_sim.logformat`).
"""

from __future__ import annotations

import json
import platform
from collections.abc import Sequence
from importlib import metadata as importlib_metadata
from typing import Any

import can

from bms_node.codec import SIGNALS, Decoded
from bus_sim.logformat import embed_run_files
from bus_sim.mcap_can import McapLog
from bus_sim.mcaplog.writer import DEFAULT_CHUNK_SECONDS
from bus_sim.signals_json import signals_json

TRUTH_TOPIC = "/sim/truth"
EVENTS_TOPIC = "/sim/events"
BUS_TOPIC = "/sim/bus"
SIGNALS_PREFIX = "/signals/"

_NUMBER_OR_NULL = {"type": ["number", "null"]}

TRUTH_SCHEMA = {
    "title": "bess_hil.SimTruth",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t_h": {"type": "number", "description": "simulated time, h"},
        "node_ids": {"type": "array", "items": {"type": "integer"}},
        "soc": {"type": "array", "items": {"type": "number"}, "description": "E_i, fraction"},
        "power": {"type": "array", "items": {"type": "number"}, "description": "P_i applied, 1/h"},
        "load": {"type": "array", "items": {"type": "number"}, "description": "D_i, 1/h"},
        "alive": {"type": "array", "items": {"type": "boolean"}},
    },
}

EVENT_SCHEMA = {
    "title": "bess_hil.SimEvent",
    "type": "object",
    "properties": {
        "t_h": {"type": "number"},
        "kind": {"type": "string"},
        "node": {"type": ["integer", "null"]},
        "detail": {"type": "object"},
    },
}


BUS_SCHEMA = {
    "title": "bess_hil.SimBus",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t_h": {"type": "number"},
        "channel": {"type": "string"},
        "load": {"type": "number", "description": "wire busy time / slot length"},
        "offered": {"type": "number", "description": "offered wire time / slot length"},
        "frames": {"type": "integer", "description": "frames that left the wire in the slot"},
        "late": {"type": "integer", "description": "of which late (offered in an earlier slot)"},
        "backlog": {"type": "integer", "description": "frames still pending at the slot end"},
        "error_frames": {"type": "integer", "description": "running total"},
        "retransmissions": {"type": "integer", "description": "running total"},
        "collisions": {"type": "integer", "description": "running total"},
    },
}


def signal_schema(kind: str) -> dict[str, Any]:
    props: dict[str, Any] = {"tick": {"type": "integer"}, "counter": {"type": ["integer", "null"]}}
    props.update({name: _NUMBER_OR_NULL for name in SIGNALS[kind]})
    return {"title": f"bess_hil.signals.{kind}", "type": "object", "properties": props}


def signal_topic(kind: str, node_id: int | None) -> str:
    return f"{SIGNALS_PREFIX}{kind}" if node_id is None else f"{SIGNALS_PREFIX}{kind}/{node_id}"


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("bess-hil", "python-can", "cantools", "numpy", "scipy", "mcap"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


class RunLog:
    """Writes one run's MCAP file; always finished by :meth:`close` (use as a context manager).

    A lockstep run's chunks close by size only, so that two runs of a scenario give
    byte-identical files (a chunk closed by its wall-clock age would depend on the machine's
    speed); a real-time run's chunks also close after a second of wall time, so a killed
    real-time run loses at most that second.
    """

    def __init__(
        self,
        path: str,
        scenario,
        run_info: dict[str, str],
        *,
        frames_per_message: int = 1,
        signals: bool = True,
    ) -> None:
        self.path = path
        lockstep = str(run_info.get("mode", "lockstep")) == "lockstep"
        self.log = McapLog(
            path,
            chunk_seconds=None if lockstep else DEFAULT_CHUNK_SECONDS,
            frames_per_message=frames_per_message,
        )
        self.signals = signals
        self.log.add_metadata(
            "scenario",
            {"name": scenario.name, "source": str(scenario.source), "text": scenario.text},
        )
        self.log.add_metadata("versions", versions())
        self.log.add_metadata("run", {k: str(v) for k, v in run_info.items()})
        embed_run_files(self.log, scenario)
        self._truth = self.log.add_channel(TRUTH_TOPIC, "bess_hil.SimTruth", TRUTH_SCHEMA)
        self._events = self.log.add_channel(EVENTS_TOPIC, "bess_hil.SimEvent", EVENT_SCHEMA)
        self._signal_channels: dict[tuple[str, int | None], int] = {}
        self._bus: int | None = None
        self.frames = 0

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def frame(self, msg: can.Message, decoded: Decoded | None, tick: int) -> None:
        """Log a raw frame and, if it decoded, its signals (log time = ``msg.timestamp``, s)."""
        self.log.write_frame(msg)
        self.frames += 1
        if decoded is None or not self.signals:
            return
        key = (decoded.kind, decoded.node_id)
        channel = self._signal_channels.get(key)
        if channel is None:
            channel = self.log.add_channel(
                signal_topic(*key), f"bess_hil.signals.{decoded.kind}", signal_schema(decoded.kind)
            )
            self._signal_channels[key] = channel
        payload = signals_json(tick, decoded.counter, decoded.signals)
        self.log.write_json(channel, payload, round(msg.timestamp * 1e9))

    def truth(
        self,
        tick: int,
        t_h: float,
        node_ids: Sequence[int],
        soc: Sequence[float],
        power: Sequence[float],
        load: Sequence[float],
        alive: Sequence[bool],
    ) -> None:
        record = {
            "tick": tick,
            "t_h": t_h,
            "node_ids": list(node_ids),
            "soc": [float(x) for x in soc],
            "power": [float(x) for x in power],
            "load": [float(x) for x in load],
            "alive": [bool(x) for x in alive],
        }
        self.log.write_json(self._truth, json.dumps(record).encode(), round(t_h * 3.6e12))

    def event(self, t_h: float, kind: str, node: int | None = None, **detail: Any) -> None:
        record = {"t_h": t_h, "kind": kind, "node": node, "detail": detail}
        self.log.write_json(self._events, record, round(t_h * 3.6e12))

    def bus(self, tick: int, t_h: float, record: dict[str, Any]) -> None:
        """One slot of a simulated channel on ``/sim/bus`` (see the module docstring)."""
        if self._bus is None:
            self._bus = self.log.add_channel(BUS_TOPIC, "bess_hil.SimBus", BUS_SCHEMA)
        self.log.write_json(self._bus, {"tick": tick, "t_h": t_h, **record}, round(t_h * 3.6e12))

    def close(self) -> None:
        self.log.close()
