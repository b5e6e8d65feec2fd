"""The python-can plugin for ``.mcap``: :class:`McapWriter` and :class:`McapReader`.

``pyproject.toml`` registers both for the suffix ``.mcap`` under the entry points
``can.io.message_writer`` and ``can.io.message_reader``, so ``can.Logger("x.mcap")``,
``can.LogReader("x.mcap")``, ``python -m can.logger -f x.mcap``, ``python -m can.player x.mcap``
and ``python -m can.logconvert x.mcap x.blf`` use them.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import can
from can.io.generic import MessageReader, SizedMessageWriter

from bus_sim.mcaplog.codec import Skips
from bus_sim.mcaplog.frames import iter_frames
from bus_sim.mcaplog.reader import McapFile
from bus_sim.mcaplog.writer import McapLog

#: Keyword arguments of :class:`McapWriter` handed to :class:`McapLog`.
_LOG_OPTIONS = ("chunk_size", "chunk_seconds", "compression_level", "frames_per_message")


class McapWriter(SizedMessageWriter):
    """python-can writer of ``.mcap`` files (our ``bess_hil.CanFrame`` JSON schema).

    ``McapWriter(file, **kwargs)`` like python-can's own writers; ``file`` is a path or a binary
    file object. Keyword arguments: ``frames_per_message`` (default 1; e.g. 256 for the compact
    ``bess_hil.CanFrameBatch`` form), ``chunk_size``, ``chunk_seconds``, ``compression_level``;
    python-can's generic ones are accepted and ignored, ``append=True`` is refused (an MCAP file
    cannot be appended to). The file always has message indexes.
    """

    def __init__(self, file: Any, **kwargs: Any) -> None:
        if kwargs.get("append"):
            raise ValueError("appending to an MCAP file is not supported")
        self.log = McapLog(file, **{key: kwargs[key] for key in _LOG_OPTIONS if key in kwargs})
        self.file = self.log  # python-can convention: writers have a ``file`` attribute

    def on_message_received(self, msg: can.Message) -> None:
        self.log.write_frame(msg)

    def file_size(self) -> int:
        return self.log.file_size()

    def stop(self) -> None:
        self.log.close()


class McapReader(MessageReader):
    """python-can reader of ``.mcap`` files: the frames of all ``/can/...`` topics.

    Yields :class:`can.Message` in log-time order with their channel restored. A file without
    summary or footer (writer killed) is read up to its last finished chunk; then ``truncated``
    is ``True`` and ``problem`` says why. A file that is not MCAP raises
    :class:`~dbc.errors.LogFileError`. ``metadata`` holds the metadata records and
    ``attachments`` the attachment records (name -> :class:`mcap.records.Attachment`).

    :param file: path or binary file object.
    :param channels: only these bus channels (names as in the topic), or all when ``None``.
    :param json_sink: topic -> list: the JSON messages of those topics are appended to their
        list during the same pass over the file (:func:`bus_sim.mcaplog.frames.iter_frames`).
    """

    def __init__(
        self, file: Any, channels: Any = None, json_sink: Any = None, **kwargs: Any
    ) -> None:
        self._mcap = McapFile(file)
        self.name = self._mcap.name
        self.file = self._mcap.stream
        if isinstance(channels, str):
            channels = [channels]
        self._wanted = None if channels is None else {str(c) for c in channels}
        self._json_sink = json_sink
        #: what the reading skipped, by (topic, "frame" or "message", reason): frames no CAN
        #: bus carries, damaged messages, /can topics not in JSON (each also a warning)
        self.skips = Skips(self.name)

    @property
    def truncated(self) -> bool:
        return self._mcap.truncated

    @property
    def problem(self) -> str | None:
        return self._mcap.problem

    @property
    def damaged(self) -> list:
        """The damaged parts skipped so far (:class:`bus_sim.mcaplog.salvage.Damage`)."""
        return self._mcap.damaged

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return self._mcap.metadata

    @property
    def attachments(self) -> dict[str, Any]:
        return self._mcap.attachments

    def __iter__(self) -> Iterator[can.Message]:
        try:
            yield from iter_frames(self._mcap, self._wanted, self._json_sink, self.skips)
        finally:
            self.stop()

    def stop(self) -> None:
        self._mcap.close()
