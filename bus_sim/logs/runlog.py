"""The MCAP log of a CAN-in-the-loop run: raw frames, decoded signals, ground truth, events.

Topics (JSON message encoding, JSON schemas; see README "MCAP log"):

``/can/<channel>``           every frame on the bus, schema ``bess_hil.CanFrame``
                             (:mod:`bus_sim.mcaplog`); log time = simulated time.
``/signals/<Kind>/<node>``   decoded signals per message kind and node (``/signals/Sync`` for
                             SYNC): ``{"tick", "counter", <signal>: number or null (SNA)}``,
                             schema ``bess_hil.signals.<Kind>``; plottable in Foxglove.
``/sim/truth``               the plant's ground truth per tick, schema ``bess_hil.SimTruth``:
                             ``{"tick", "t_h", "node_ids", "soc", "power", "load", "alive"}``;
                             with a physical plant (``[plant] model = "thevenin"``) also,
                             per node, ``voltage``, ``ocv`` (V), ``current`` (A, positive
                             on discharge), ``delivered`` and ``tracking_error`` (1/h);
                             on a DC network (``[network]``) also ``v_bus`` (V),
                             ``p_ref_w``, ``p_out_w``, ``p_load_w`` per bus, ``p_loss_w``
                             per line and, physical plant, ``p_loss_batt_w`` (W);
                             with ``[sensors]`` also ``soc_measured`` (the node's own
                             estimate, its Soc frame) beside ``soc``.
``/sim/events``              faults and run events, schema ``bess_hil.SimEvent``:
                             ``{"t_h", "kind", "node", "detail"}``.
``/sim/bus``                 simulated bus only: one record per tick and channel, schema
                             ``bess_hil.SimBus``: ``{"tick", "t_h", "channel", "load",
                             "offered", "frames", "late", "backlog", "error_frames", "retransmissions",
                             "collisions"}`` (load: wire busy time / slot, at most 1;
                             offered: wire time of the frames offered for the tick / slot,
                             above 1 when they cannot fit; the last three running totals).
``/sim/bus/wall``            simulated bus on the wall clock (``-i simbus --realtime``): one
                             record per second of wall time and channel, schema
                             ``bess_hil.SimBusWall``: ``{"window", "t_h", "wall_s",
                             "channel", "load", "frames", "late", "backlog", "error_frames",
                             "retransmissions", "collisions"}`` (window: its index from the
                             first tick; t_h, wall_s: its end in simulated hours and wall
                             seconds from the first tick; load: wire busy time / window;
                             backlog: frames waiting longer than a tick at its end; the
                             last three running totals).
``/node/state``              event-triggered Est only: every node's internal estimates per
                             tick, schema ``bess_hil.NodeState``: ``{"tick", "t_h",
                             "node_ids", "phat", "ehat", "est_sent", "xi_power", "xi_soc"}``
                             (null for a node that did not answer the tick's Sync; est_sent:
                             the node sent its Est; xi: its largest coupled |xi| of the step).

Metadata records, written first so that even a killed run's log names its scenario:
``scenario`` (name, source, text), ``versions`` (bess-hil, python-can, cantools, numpy, scipy,
python), ``run`` (interface, channel, mode, estimator, period_s), ``bess_hil.log`` (format
version and the embedded files). Attachments, also written first: the scenario file, every file
it uses (load CSVs) and the DBC (:mod:`bus_sim.logs.logformat`).

A live view (``--live``, :mod:`bus_sim.live`) taps the log: it is handed every channel and
message as written (:mod:`bus_sim.mcaplog.tap`); the file is the same with or without one.
"""

from __future__ import annotations

import contextlib
import json
import platform
import sys
from collections.abc import Mapping, Sequence
from importlib import metadata as importlib_metadata
from typing import TYPE_CHECKING, Any

import can

from bus_sim.logs.logformat import embed_run_files
from bus_sim.logs.signals_json import signals_json
from bus_sim.mcaplog import McapLog
from bus_sim.mcaplog.tap import take as live_tap
from bus_sim.mcaplog.writer import DEFAULT_CHUNK_SECONDS
from dbc.codec import SIGNALS, Decoded

if TYPE_CHECKING:
    import numpy as np

    from hil_scenarios.model import Scenario

TRUTH_TOPIC = "/sim/truth"
EVENTS_TOPIC = "/sim/events"
BUS_TOPIC = "/sim/bus"
BUS_WALL_TOPIC = "/sim/bus/wall"
STATE_TOPIC = "/node/state"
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

#: ``/sim/truth`` of a physical plant: the ideal plant's record and, per node, what the plant
#: does over its first sub-step from the tick (bus_sim/plant/models/thevenin.py).
PHYSICAL_TRUTH_SCHEMA = {
    **TRUTH_SCHEMA,
    "properties": {
        **TRUTH_SCHEMA["properties"],  # type: ignore[dict-item]
        "voltage": {"type": "array", "items": {"type": "number"},
                    "description": "pack terminal voltage, V"},
        "ocv": {"type": "array", "items": {"type": "number"},
                "description": "pack open-circuit voltage OCV(E_i), V"},
        "current": {"type": "array", "items": {"type": "number"},
                    "description": "pack current, A, positive on discharge"},
        "delivered": {"type": "array", "items": {"type": "number"},
                      "description": "power at the pack terminals, 1/h (P~ / (Q V_nom))"},
        "tracking_error": {"type": "array", "items": {"type": "number"},
                           "description": "converter set-point - delivered, 1/h"},
    },
}  # fmt: skip

#: ``/sim/truth`` of a run on a DC network (``[network]``, bus_sim/plant/network/): also these
#: fields, what the network does over the plant's first sub-step from the tick.
NETWORK_TRUTH_FIELDS = {
    "v_bus": {"type": "array", "items": {"type": "number"}, "description": "bus voltage, V"},
    "p_ref_w": {"type": "array", "items": {"type": "number"},
                "description": "converter reference P*_i (its lagged set-point), W"},
    "p_out_w": {"type": "array", "items": {"type": "number"},
                "description": "converter output into its bus, W"},
    "p_load_w": {"type": "array", "items": {"type": "number"},
                 "description": "local load of the bus, W"},
    "p_loss_w": {"type": "array", "items": {"type": "number"},
                 "description": "loss in each line (the scenario's order), W"},
    "p_loss_batt_w": {"type": "array", "items": {"type": "number"},
                      "description": "loss in each pack (R0, RC; physical plant only), W"},
}  # fmt: skip

#: ``/sim/truth`` with ``[sensors]`` (hil_scenarios/sensors.py): also the nodes' own estimates.
SENSOR_TRUTH_FIELDS = {
    "soc_measured": {"type": "array", "items": {"type": ["number", "null"]},
                     "description": "the node's own SoC estimate (its Soc frame; null: none "
                     "yet), beside the true soc"},
}  # fmt: skip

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


BUS_WALL_SCHEMA = {
    "title": "bess_hil.SimBusWall",
    "type": "object",
    "properties": {
        "window": {"type": "integer", "description": "index of the wall-time window"},
        "t_h": {"type": "number", "description": "its end, simulated hours"},
        "wall_s": {"type": "number", "description": "its end, wall s from the first tick"},
        "channel": {"type": "string"},
        "load": {"type": "number", "description": "wire busy time / window length"},
        "frames": {"type": "integer", "description": "frames that left the wire in it"},
        "late": {"type": "integer", "description": "of which late (waited over a tick)"},
        "backlog": {"type": "integer", "description": "frames waiting over a tick"},
        "error_frames": {"type": "integer", "description": "running total"},
        "retransmissions": {"type": "integer", "description": "running total"},
        "collisions": {"type": "integer", "description": "running total"},
    },
}

_NUMBERS = {"type": "array", "items": _NUMBER_OR_NULL}
STATE_SCHEMA = {
    "title": "bess_hil.NodeState",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t_h": {"type": "number"},
        "node_ids": {"type": "array", "items": {"type": "integer"}},
        "phat": {**_NUMBERS, "description": "the node's Phat_i at the tick, 1/h"},
        "ehat": {**_NUMBERS, "description": "the node's Ehat_i at the tick, SoC fraction"},
        "est_sent": {"type": "array", "items": {"type": ["boolean", "null"]}},
        "xi_power": {**_NUMBERS, "description": "largest coupled |xi| of the step"},
        "xi_soc": _NUMBERS,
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
        scenario: Scenario,
        run_info: dict[str, Any],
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
            atomic=True,
            tap=live_tap(),  # bess-hil run/sim --live (bus_sim/mcaplog/tap.py); None: none
        )
        self.signals = signals
        try:
            self.log.add_metadata(
                "scenario",
                {"name": scenario.name, "source": str(scenario.source), "text": scenario.text},
            )
            self.log.add_metadata("versions", versions())
            if scenario.cut_h is not None:  # --duration-h
                run_info = {**run_info, "duration_h": scenario.cut_h}
            self.log.add_metadata("run", {k: str(v) for k, v in run_info.items()})
            embed_run_files(self.log, scenario)
        except BaseException:
            self.log.close(failed=True)
            raise
        plant = getattr(scenario, "plant", None)
        physical = plant is not None and plant.physical
        truth_schema = PHYSICAL_TRUTH_SCHEMA if physical else TRUTH_SCHEMA
        if getattr(scenario, "network", None) is not None:
            props = {**truth_schema["properties"], **NETWORK_TRUTH_FIELDS}  # type: ignore[dict-item]
            truth_schema = {**truth_schema, "properties": props}
        if getattr(scenario, "sensors", None) is not None:
            props = {**truth_schema["properties"], **SENSOR_TRUTH_FIELDS}  # type: ignore[dict-item]
            truth_schema = {**truth_schema, "properties": props}
        self._truth = self.log.add_channel(TRUTH_TOPIC, "bess_hil.SimTruth", truth_schema)
        self._events = self.log.add_channel(EVENTS_TOPIC, "bess_hil.SimEvent", EVENT_SCHEMA)
        self._signal_channels: dict[tuple[str, int | None], int] = {}
        self._bus: int | None = None
        self._bus_wall: int | None = None
        self._state: int | None = None
        self.frames = 0

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(failed=exc[0] is not None)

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
        soc: Sequence[float] | np.ndarray,
        power: Sequence[float] | np.ndarray,
        load: Sequence[float] | np.ndarray,
        alive: Sequence[bool] | np.ndarray,
        physical: Mapping[str, Any] | None = None,
    ) -> None:
        """One tick's ground truth; ``physical``: a physical plant's arrays by field
        (``voltage``, ``ocv``, ``current``, ``delivered``, ``tracking_error``), after the
        ideal plant's fields (whose record stays as it was)."""
        record: dict[str, Any] = {
            "tick": tick,
            "t_h": t_h,
            "node_ids": list(node_ids),
            "soc": [float(x) for x in soc],
            "power": [float(x) for x in power],
            "load": [float(x) for x in load],
            "alive": [bool(x) for x in alive],
        }
        if physical:
            for key, values in physical.items():
                record[key] = [float(x) for x in values]
            if "soc_measured" in record:  # (no Soc frame yet: null)
                record["soc_measured"] = [None if x != x else x for x in record["soc_measured"]]
        self.log.write_json(self._truth, json.dumps(record).encode(), round(t_h * 3.6e12))

    def event(self, t_h: float, kind: str, node: int | None = None, **detail: Any) -> None:
        record = {"t_h": t_h, "kind": kind, "node": node, "detail": detail}
        self.log.write_json(self._events, record, round(t_h * 3.6e12))

    def bus(self, tick: int, t_h: float, record: dict[str, Any]) -> None:
        """One slot of a simulated channel on ``/sim/bus`` (see the module docstring)."""
        if self._bus is None:
            self._bus = self.log.add_channel(BUS_TOPIC, "bess_hil.SimBus", BUS_SCHEMA)
        self.log.write_json(self._bus, {"tick": tick, "t_h": t_h, **record}, round(t_h * 3.6e12))

    def bus_window(self, t_h: float, record: dict[str, Any]) -> None:
        """One wall-time window of a simulated channel on ``/sim/bus/wall`` (see the module
        docstring), logged at simulated time ``t_h`` (hours)."""
        if self._bus_wall is None:
            self._bus_wall = self.log.add_channel(
                BUS_WALL_TOPIC, "bess_hil.SimBusWall", BUS_WALL_SCHEMA
            )
        self.log.write_json(self._bus_wall, record, round(t_h * 3.6e12))

    def node_state(self, tick: int, t_h: float, record: dict[str, Any]) -> None:
        """Every node's internal state at a tick on ``/node/state`` (see the module docstring)."""
        if self._state is None:
            self._state = self.log.add_channel(STATE_TOPIC, "bess_hil.NodeState", STATE_SCHEMA)
        self.log.write_json(self._state, {"tick": tick, "t_h": t_h, **record}, round(t_h * 3.6e12))

    def close(self, failed: bool | None = None) -> None:
        """Finish the log. It is written as :func:`partial_path` of ``path`` and renamed to
        ``path`` only when the run ends well, so a run that fails never truncates an
        earlier log at ``path``. A failed run (``failed``, or by default: an exception is being
        raised) keeps what it logged under the partial name, which the exception carries
        (``partial_log``) for the command line's error line; one that logged no message
        leaves nothing behind."""
        in_flight = sys.exc_info()[1]
        if failed is None:
            failed = in_flight is not None
        try:
            self.log.close(failed=failed)
        except BaseException as exc:  # a full disk at the last chunk: the log is kept
            self._note_kept(exc)
            raise
        if in_flight is not None:
            self._note_kept(in_flight)

    def _note_kept(self, exc: BaseException) -> None:
        if self.log.kept is not None:
            with contextlib.suppress(AttributeError, TypeError):
                exc.partial_log = self.log.kept  # type: ignore[attr-defined]

    @property
    def kept(self) -> str | None:
        """Where a failed run's partial log is (None: none kept, or the run ended well)."""
        return self.log.kept
