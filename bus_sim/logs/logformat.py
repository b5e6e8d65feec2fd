"""A run log stands alone: the files it ran with are in it, and it says its format version.

Written by :class:`bus_sim.logs.runlog.RunLog` (:func:`embed_run_files`), read by
:func:`bus_sim.logs.log_trace.load_run` (:func:`scenario_from_log`):

- **MCAP attachments** hold the files themselves, byte for byte: the scenario
  (``scenario/<file name>``, ``application/toml``), every file the scenario uses, named as it is
  written in the scenario (``scenario/<name>``, e.g. the load CSVs, ``text/csv``), and the DBC
  of the run (``dbc/<file name>``, ``text/plain``): with the generated DBC, the layout written
  for the scenario's node IDs only (``dbc/bess_hil_<scenario>.dbc``: it decodes every frame of
  the run in any DBC tool); with another DBC (``BESS_HIL_DBC``), that file. Attachments are the
  MCAP record for files: ``mcap get attachment`` extracts them, Foxglove lists them, and each is
  written (and flushed) at the start, outside chunks, so a killed run keeps them.
- **The metadata record** ``bess_hil.log`` says how to read them: ``format_version`` (an
  integer; :data:`LOG_FORMAT_VERSION`), ``scenario`` (the scenario's attachment name),
  ``files`` (JSON object: name in the scenario -> attachment name) and ``dbc`` (attachment name).

A log without the record is format 1 (before files were embedded): its scenario is rebuilt from
the ``scenario`` metadata text, with CSV files looked up beside its recorded source path. A log of
a newer format is refused in one line (:class:`~dbc.errors.LogFileError`, exit 2).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dbc.errors import BessHilError, LogFileError

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

#: The format of the run logs this bess-hil writes, and the newest it reads.
LOG_FORMAT_VERSION = 3

#: Name of the metadata record that describes the log's format and embedded files.
LOG_RECORD = "bess_hil.log"

SCENARIO_PREFIX = "scenario/"
DBC_PREFIX = "dbc/"


def _safe(name: str) -> str:
    """``name`` as a file-name stem: letters, digits, ``-`` and ``_`` only."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "run"


def embed_run_files(log: Any, scenario: Scenario, dbc_path: str | Path | None = None) -> None:
    """Attach the scenario, its files and the DBC to ``log`` (a :class:`McapLog`) and write the
    ``bess_hil.log`` record. ``dbc_path``: the DBC the run used (default: the codec's)."""
    dbc_text: bytes | None = None
    if dbc_path is None:
        from dbc.codec import get_codec

        codec = get_codec()
        dbc_path = codec.path
        if codec.generated:
            # the generated layout: embed the scenario's own DBC (its node IDs only, about
            # 1/30 of the full 1..127 file for 4 nodes), which decodes every frame of the run
            from dbc.generate import render
            from dbc.layout import SENSOR_KINDS

            # the sensor frames only when the run sends them (hil_scenarios/sensors.py)
            skip = () if getattr(scenario, "sensors", None) is not None else SENSOR_KINDS
            dbc_text = render(scenario.node_ids, skip=skip).encode("utf-8")
            dbc_path = Path(f"bess_hil_{_safe(scenario.name)}.dbc")
    dbc_path = Path(dbc_path)
    scenario_name = SCENARIO_PREFIX + (Path(str(scenario.source)).name or f"{scenario.name}.toml")
    if not scenario_name.endswith(".toml"):
        scenario_name = f"{SCENARIO_PREFIX}{scenario.name}.toml"
    log.add_attachment(scenario_name, scenario.text.encode("utf-8"), "application/toml")
    files: dict[str, str] = {}
    for name, text in scenario.files:
        files[name] = SCENARIO_PREFIX + name
        media = "text/csv" if name.lower().endswith(".csv") else "text/plain"
        log.add_attachment(files[name], text.encode("utf-8"), media)
    dbc_name = DBC_PREFIX + dbc_path.name
    try:
        if dbc_text is None:
            dbc_text = dbc_path.read_bytes()
        log.add_attachment(dbc_name, dbc_text, "text/plain")
    except OSError as exc:
        raise LogFileError(f"{dbc_path}: cannot read the DBC to embed: {exc}") from exc
    log.add_metadata(
        LOG_RECORD,
        {
            "format_version": str(LOG_FORMAT_VERSION),
            "scenario": scenario_name,
            "files": json.dumps(files, sort_keys=True),
            "dbc": dbc_name,
        },
    )


def format_version(path: str, metadata: Mapping[str, Mapping[str, str]]) -> int:
    """The log's format version (1 without a ``bess_hil.log`` record); a newer one than this
    bess-hil reads, or a malformed one, raises :class:`LogFileError` (one line)."""
    record = metadata.get(LOG_RECORD)
    if record is None:
        return 1
    raw = record.get("format_version", "")
    try:
        version = int(raw)
    except ValueError:
        raise LogFileError(
            f"{path}: {LOG_RECORD}.format_version {raw!r} is not an integer"
        ) from None
    if version > LOG_FORMAT_VERSION:
        raise LogFileError(
            f"{path}: log format version {version} is newer than this bess-hil reads"
            f" (up to {LOG_FORMAT_VERSION}): update bess-hil to read it"
        )
    return version


def scenario_from_log(
    path: str,
    metadata: Mapping[str, Mapping[str, str]],
    attachments: Mapping[str, Any],
) -> Scenario:
    """The scenario of a run log, rebuilt from the embedded texts alone (format 2) or, for a
    format 1 log, from its ``scenario`` metadata text and the files beside its source."""
    from hil_scenarios.loader import loads_scenario

    scen_meta = metadata["scenario"]
    source = scen_meta.get("source", path)
    if format_version(path, metadata) < 2:
        return _cut_as_run(path, metadata, loads_scenario(scen_meta["text"], source=source))
    record = metadata[LOG_RECORD]
    try:
        names: dict[str, str] = json.loads(record.get("files", "{}"))
        if not isinstance(names, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        raise LogFileError(f"{path}: {LOG_RECORD}.files is not a JSON object: {exc}") from None
    files: dict[str, str] = {}
    for name, attachment in names.items():
        found = attachments.get(attachment)
        if found is None:
            raise LogFileError(f"{path}: attachment {attachment!r} (file {name!r}) is missing")
        try:
            files[name] = bytes(found.data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise LogFileError(f"{path}: attachment {attachment!r} is not UTF-8 text") from exc
    text = scen_meta["text"]
    embedded = attachments.get(record.get("scenario", ""))
    if embedded is not None:
        text = bytes(embedded.data).decode("utf-8", errors="replace")
    stem = Path(str(source)).stem or None
    scenario = loads_scenario(text, source=source, name=stem, files=files)
    return _cut_as_run(path, metadata, scenario)


def _cut_as_run(
    path: str, metadata: Mapping[str, Mapping[str, str]], scenario: Scenario
) -> Scenario:
    """The scenario at the horizon the run used (``--duration-h``, in the ``run`` record)."""
    from hil_scenarios.variants import cut_duration

    cut = metadata.get("run", {}).get("duration_h")
    if cut is None:
        return scenario
    try:
        return cut_duration(scenario, float(cut), option="run.duration_h")
    except (ValueError, BessHilError) as exc:
        raise LogFileError(f"{path}: metadata run.duration_h = {cut!r}: {exc}") from exc
