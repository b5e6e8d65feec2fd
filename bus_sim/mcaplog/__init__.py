"""MCAP logs of bess-hil on the ``mcap`` package: CAN frames as JSON, a python-can plugin.

One job per module:

- :mod:`~bus_sim.mcaplog.schema`: the ``bess_hil.CanFrame`` and ``bess_hil.CanFrameBatch`` JSON
  schemas and the ``/can/<channel>`` topic names;
- :mod:`~bus_sim.mcaplog.codec`: frames to and from their JSON text in either schema;
- :mod:`~bus_sim.mcaplog.writer`: :class:`McapLog`, an MCAP file being written (the library's
  :class:`mcap.writer.Writer`: zstd chunks, CRCs, message and chunk indexes, statistics, summary);
- :mod:`~bus_sim.mcaplog.reader`: :class:`McapFile`, an MCAP file being read (the library's
  seeking reader through the summary; a stream pass for a cut file);
- :mod:`~bus_sim.mcaplog.frames`: decoded frames and JSON messages of a file (:func:`iter_json`);
- :mod:`~bus_sim.mcaplog.plugin`: python-can's :class:`McapWriter` and :class:`McapReader`.

The layout of the topics is in the README section "MCAP log".
"""

from bus_sim.mcaplog.frames import iter_json
from bus_sim.mcaplog.plugin import McapReader, McapWriter
from bus_sim.mcaplog.reader import McapFile
from bus_sim.mcaplog.schema import (
    CAN_FRAME_BATCH_SCHEMA,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_SCHEMA,
    CAN_FRAME_SCHEMA_NAME,
    CAN_TOPIC_PREFIX,
    DEFAULT_CHANNEL,
    FLAG_BITS,
    frame_topic,
)
from bus_sim.mcaplog.writer import DEFAULT_CHUNK_SECONDS, DEFAULT_CHUNK_SIZE, McapLog

__all__ = [
    "CAN_FRAME_BATCH_SCHEMA",
    "CAN_FRAME_BATCH_SCHEMA_NAME",
    "CAN_FRAME_SCHEMA",
    "CAN_FRAME_SCHEMA_NAME",
    "CAN_TOPIC_PREFIX",
    "DEFAULT_CHANNEL",
    "DEFAULT_CHUNK_SECONDS",
    "DEFAULT_CHUNK_SIZE",
    "FLAG_BITS",
    "McapFile",
    "McapLog",
    "McapReader",
    "McapWriter",
    "frame_topic",
    "iter_json",
]
