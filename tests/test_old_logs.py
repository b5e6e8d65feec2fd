"""Old logs still work, and the log format's version follows the format.

Compatibility (the issue "The folders are the layers"): logs written by an earlier bess-hil,
stored under ``tests/data/logs_v<N>/`` (N = the format version they carry; the README there
says which commit and command wrote each), load and work in ``report``, ``rerun``, ``replay``
and ``export``. Every expectation is read from the log itself with the ``mcap`` library (frames,
``/signals`` records, ``/sim/truth`` ticks, metadata) or from the summary JSON the same run
wrote beside it, never from bess-hil's own reader.

The format-version rule: ``LOG_FORMAT_VERSION`` (bus_sim/logs/logformat.py) goes up whenever a
topic or field is added. :func:`format_description` lists what the format defines (topics,
message and schema encodings, the JSON schemas, the fields the records really carry, the
metadata records and their keys, the attachments), from tiny fresh runs' logs and from the
writer's declared schemas; its fingerprint must be the one :data:`FORMAT_FINGERPRINTS` holds for
``LOG_FORMAT_VERSION``, and what fresh runs write must be what the stored logs of that version
hold.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import hashlib
import io
import itertools
import json
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest
from mcap.reader import make_reader

from bus_sim.cli import main
from bus_sim.logs import logformat, runlog
from bus_sim.logs.logformat import LOG_FORMAT_VERSION
from bus_sim.mcaplog import schema as can_schema

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"

#: The fingerprint (:func:`fingerprint`) of each log format version. Raise LOG_FORMAT_VERSION
#: when the format changes and add the new version's fingerprint here; never change an entry.
FORMAT_FINGERPRINTS: dict[int, str] = {
    2: "71dd0c8979c53668",
    3: "5375e499a79d0c1c",  # the sensor frames' signals (Sense, Soc), /sim/truth's variants
}


def stored_logs() -> list[Path]:
    return sorted(DATA.glob("logs_v*/*.mcap"))


STORED = stored_logs()


def log_id(path: Path) -> str:
    return f"{path.parent.name}/{path.stem}"


# -- the log, read with the mcap library alone ------------------------------------------------


@dataclass
class Frame:
    timestamp: float
    arbitration_id: int
    dlc: int
    data: bytes
    flags: int


@dataclass
class LogContents:
    frames: list[Frame] = field(default_factory=list)
    #: /signals records per (kind, node or None), in log order
    signals: dict[tuple[str, int | None], list[dict]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truth_ticks: list[int] = field(default_factory=list)


def _batch_frames(record: dict, log_time_ns: int) -> list[Frame]:
    """The frames of one ``bess_hil.CanFrameBatch`` record, decoded by its schema's text."""
    payload = base64.b64decode(record["data"])
    sizes = record.get("size", record["dlc"])
    exact = record.get("timestamp")
    frames, offset, ns = [], 0, log_time_ns
    for i, (dt, arb, flags, dlc, size) in enumerate(
        zip(record["dt_ns"], record["arbitration_id"], record["flags"], record["dlc"], sizes)
    ):
        ns += dt
        t = exact[i] if exact is not None else ns / 1e9  # int / int: correctly rounded
        frames.append(Frame(t, arb, dlc, payload[offset : offset + size], flags))
        offset += size
    assert offset == len(payload), "batch payload length disagrees with its sizes"
    return frames


def _one_frame(record: dict) -> Frame:
    flags = sum(bit for name, bit in can_schema.FLAG_BITS.items() if record[name])
    data = base64.b64decode(record["data"])
    return Frame(record["timestamp"], record["arbitration_id"], record["dlc"], data, flags)


def read_log(path: Path) -> LogContents:
    out = LogContents()
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for meta in reader.iter_metadata():
            out.metadata[meta.name] = dict(meta.metadata)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            record = json.loads(message.data)
            topic = channel.topic
            if topic.startswith(can_schema.CAN_TOPIC_PREFIX):
                if schema.name == can_schema.CAN_FRAME_BATCH_SCHEMA_NAME:
                    out.frames += _batch_frames(record, message.log_time)
                else:
                    assert schema.name == can_schema.CAN_FRAME_SCHEMA_NAME, schema.name
                    out.frames.append(_one_frame(record))
            elif topic.startswith(runlog.SIGNALS_PREFIX):
                kind, _, node = topic[len(runlog.SIGNALS_PREFIX) :].partition("/")
                key = (kind, int(node) if node else None)
                out.signals.setdefault(key, []).append(record)
            elif topic == runlog.TRUTH_TOPIC:
                out.truth_ticks.append(record["tick"])
    return out


_CONTENTS: dict[Path, LogContents] = {}


def contents(path: Path) -> LogContents:
    if path not in _CONTENTS:
        _CONTENTS[path] = read_log(path)
    return _CONTENTS[path]


def summary_of(path: Path) -> dict:
    """The summary JSON the run that wrote ``path`` wrote beside it (``--summary-json``)."""
    return json.loads(path.with_suffix(".summary.json").read_text())


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# -- the stored logs -----------------------------------------------------------------------------


def test_there_are_stored_logs_of_the_current_format():
    current = DATA / f"logs_v{LOG_FORMAT_VERSION}"
    assert sorted(current.glob("*.mcap")), (
        f"no stored log of format {LOG_FORMAT_VERSION} under {current.relative_to(ROOT)}: store"
        " small logs of this bess-hil there (see tests/data/logs_v2/README.md for how) and keep"
        " the older logs_v* directories, which must still load"
    )


@pytest.mark.parametrize("path", STORED, ids=log_id)
def test_stored_log_is_small_says_its_format_and_is_described(path):
    assert path.stat().st_size < 200_000
    version = int(path.parent.name.removeprefix("logs_v"))
    record = contents(path).metadata[logformat.LOG_RECORD]
    assert record["format_version"] == str(version)
    assert f"`{path.name}`" in (path.parent / "README.md").read_text()
    assert summary_of(path)["exit_code"] == 0


# -- report, rerun, replay, export of each stored log ------------------------------------------


def _metrics_block(index_md: str) -> list[str]:
    block = index_md.split("## Metrics", 1)[1].split("```text", 1)[1].split("```", 1)[0]
    return block.strip().splitlines()


def _row(lines: list[str], label: str) -> str:
    rows = [line for line in lines if line.startswith(label)]
    assert len(rows) == 1, f"{label!r} in {lines}"
    return rows[0][len(label) :].strip()


@pytest.mark.parametrize("path", STORED, ids=log_id)
def test_report(path, tmp_path, capsys):
    log, summary = contents(path), summary_of(path)
    out = tmp_path / "report"
    code, stdout, err = run_cli(capsys, "report", str(path), "-o", str(out))
    assert code == 0, err
    for name in ("soc", "power", "consensus", "supply_demand"):
        figure = out / f"{name}.png"
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", figure
        assert figure.stat().st_size > 10_000
    index = (out / "index.md").read_text()
    assert (out / "index.html").stat().st_size > 0
    # the run the log holds: its ticks (from /sim/truth) and its horizon (run.duration_h)
    ticks = len(log.truth_ticks)
    assert ticks == summary["ticks"]["reached"] == summary["ticks"]["planned"]
    horizon = float(log.metadata["run"]["duration_h"])
    assert f"{len(summary['nodes'])} nodes, {ticks} ticks, t = 0 .. {horizon:g} h" in index
    assert f"ticks: {ticks} of {ticks} planned" in stdout
    # the figures and the verdict the run itself gave (its summary JSON): the log's own
    # column is the first of the table
    metrics = summary["metrics"]
    lines = _metrics_block(index)
    xi = f"{metrics['max_xi_power']:.3f} / {metrics['max_xi_soc']:.3f}"
    assert _row(lines, "max |xi| power / soc").startswith(xi)
    held = "yes" if metrics["funnel_held"] else "no"
    assert _row(lines, "funnel held (violations)").startswith(f"{held} ({metrics['violations']})")
    assert _row(lines, "verdict").startswith(summary["verdict"])
    assert summary["coverage"]["text"] in index


@pytest.mark.parametrize("path", STORED, ids=log_id)
def test_rerun_is_identical(path, capsys):
    log = contents(path)
    code, stdout, err = run_cli(capsys, "rerun", "-q", str(path))
    assert code == 0, stdout + err
    match = re.search(
        r": identical; (\d+) nodes \((\w+)\), (\d+) ticks, (\d+) frames compared equal \((.*)\)",
        stdout,
    )
    assert match, stdout
    nodes, kind, ticks, total, per_kind = match.groups()
    assert int(nodes) == len(summary_of(path)["nodes"])
    assert kind == log.metadata["run"]["estimator"]
    assert int(ticks) == len(log.truth_ticks)
    # the nodes' frames of the log, counted from its /signals records
    compared = dict(item.split(" ") for item in per_kind.split(", "))
    nodes_frames = {"Est", "Cmd", "Diag", "Heartbeat"}
    assert nodes_frames <= set(compared) <= nodes_frames | {"Soc"}  # Soc: [sensors]
    for name, count in compared.items():
        recorded = sum(len(v) for (k, _), v in log.signals.items() if k == name)
        assert int(count) == recorded, name
    assert int(total) == sum(int(c) for c in compared.values())


_channels = itertools.count()


@pytest.mark.parametrize("path", STORED, ids=log_id)
def test_replay_sends_every_frame(path, capsys):
    frames = contents(path).frames
    channel = f"old-log-replay-{next(_channels)}"
    with can.Bus(interface="virtual", channel=channel) as rx:
        code, _, err = run_cli(capsys, "replay", str(path), "-i", "virtual", "-c", channel, "--max")
        got = []
        while (msg := rx.recv(timeout=0)) is not None:
            got.append(msg)
    assert code == 0, err
    assert f"{len(frames)} frames sent" in err
    assert [(m.arbitration_id, m.dlc, bytes(m.data)) for m in got] == [
        (f.arbitration_id, f.dlc, f.data) for f in frames
    ]


@pytest.mark.parametrize("path", STORED, ids=log_id)
def test_export_csv_holds_every_frame(path, tmp_path, capsys):
    frames = contents(path).frames
    out = tmp_path / "frames.csv"
    code, _, err = run_cli(capsys, "export", str(path), str(out))
    assert code == 0, err
    assert f"{len(frames)} frames written" in err
    with open(out, newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == len(frames) > 0
    for row, frame in zip(rows, frames):
        assert float(row["timestamp"]) == frame.timestamp
        assert int(row["arbitration_id"], 16) == frame.arbitration_id
        assert int(row["dlc"]) == frame.dlc
        assert base64.b64decode(row["data"]) == frame.data
        assert int(row["extended"]) == bool(frame.flags & can_schema.FLAG_BITS["is_extended_id"])
        assert int(row["error"]) == bool(frame.flags & can_schema.FLAG_BITS["is_error_frame"])


def _number(text: str) -> float | None:
    return None if text == "" else float(text)


@pytest.mark.parametrize("path", STORED, ids=log_id)
def test_export_decoded_matches_the_logged_signals(path, tmp_path, capsys):
    log = contents(path)
    out = tmp_path / "decoded.csv"
    code, _, err = run_cli(capsys, "export", "--decoded", str(path), str(out))
    assert code == 0, err
    with open(out, newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == sum(len(v) for v in log.signals.values()) > 0
    exported: dict[tuple[str, int | None], list[dict]] = defaultdict(list)
    for row in rows:
        node = int(row["node"]) if row["node"] else None
        exported[(row["message"], node)].append(row)
    assert sorted(exported, key=str) == sorted(log.signals, key=str)
    # today's codec decodes every frame to the values the writing run logged
    for key, records in log.signals.items():
        for row, record in zip(exported[key], records, strict=True):
            signals = {k: v for k, v in record.items() if k not in ("tick", "counter")}
            assert {k: _number(row[k]) for k in signals} == signals, (key, record)
            assert _number(row["counter"]) == record["counter"], (key, record)


# -- the format-version rule ---------------------------------------------------------------------


def _strip_descriptions(value: Any) -> Any:
    """A JSON schema without its ``description`` texts: prose is not format."""
    if isinstance(value, dict):
        return {
            k: _strip_descriptions(v)
            for k, v in value.items()
            if not (k == "description" and isinstance(v, str))  # not a field named so
        }
    if isinstance(value, list):
        return [_strip_descriptions(v) for v in value]
    return value


def _topic_pattern(topic: str) -> str:
    """``/can/<channel>`` and ``/signals/<Kind>/<node>``: one entry per kind of topic."""
    if topic.startswith(can_schema.CAN_TOPIC_PREFIX):
        return can_schema.CAN_TOPIC_PREFIX + "<channel>"
    if topic.startswith(runlog.SIGNALS_PREFIX):
        kind, sep, _ = topic[len(runlog.SIGNALS_PREFIX) :].partition("/")
        return runlog.SIGNALS_PREFIX + kind + (sep and "/<node>")
    return topic


def _json_keys(text: str) -> list[str] | None:
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return sorted(value) if isinstance(value, dict) else None


def written_format(paths: list[Path]) -> dict[str, Any]:
    """What the logs at ``paths`` hold of the format, together: per kind of topic and schema
    name its message encoding, schema encoding and text (JSON, without descriptions), channel
    metadata keys and the fields its records carry; per metadata record its keys (and the keys of a value that
    is a JSON object); the attachments' name prefixes and media types; the MCAP profile."""
    topics: dict[str, dict[str, Any]] = {}
    metadata: dict[str, set[str]] = defaultdict(set)
    attachments: set[tuple[str, str]] = set()
    profiles: set[str] = set()
    for path in paths:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            profiles.add(reader.get_header().profile)
            summary = reader.get_summary()
            assert summary is not None, path
            for channel in summary.channels.values():
                schema = summary.schemas[channel.schema_id]
                # a /can topic carries bess_hil.CanFrame or bess_hil.CanFrameBatch
                entry = topics.setdefault(
                    f"{_topic_pattern(channel.topic)} {schema.name}",
                    {"fields": set(), "channel": set()},
                )
                described = {
                    "message_encoding": channel.message_encoding,
                    "schema_encoding": schema.encoding,
                    "schema": _strip_descriptions(json.loads(schema.data)),
                }
                for key, value in described.items():
                    if key == "schema":  # /sim/truth's grows with the plant and the network:
                        text = json.dumps(value, sort_keys=True)  # every variant, each once
                        entry.setdefault("schemas", set()).add(text)
                        continue
                    assert entry.setdefault(key, value) == value, (path, channel.topic, key)
                entry["channel"].update(channel.metadata)
            for meta in reader.iter_metadata():
                metadata[meta.name].update(meta.metadata)
                for key, value in meta.metadata.items():
                    for sub in _json_keys(value) or ():
                        metadata[meta.name].add(f"{key}.{sub}")
            for attachment in reader.iter_attachments():
                prefix = attachment.name.split("/", 1)[0] + "/" if "/" in attachment.name else ""
                attachments.add((prefix, attachment.media_type))
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                record = json.loads(message.data)
                topics[f"{_topic_pattern(channel.topic)} {schema.name}"]["fields"].update(record)
    return {
        "topics": {
            pattern: {
                **entry,
                "fields": sorted(entry["fields"]),
                "channel": sorted(entry["channel"]),
                "schemas": sorted(entry["schemas"]),
            }
            for pattern, entry in sorted(topics.items())
        },
        "metadata": {name: sorted(keys) for name, keys in sorted(metadata.items())},
        "attachments": sorted(attachments),
        "profiles": sorted(profiles),
    }


def declared_format() -> dict[str, Any]:
    """The topics, schemas and names the writer declares (bus_sim/logs/runlog.py,
    bus_sim/mcaplog/schema.py, bus_sim/logs/logformat.py), a topic written or not."""
    schemas = [
        runlog.TRUTH_SCHEMA,
        runlog.EVENT_SCHEMA,
        runlog.BUS_SCHEMA,
        runlog.STATE_SCHEMA,
        can_schema.CAN_FRAME_SCHEMA,
        can_schema.CAN_FRAME_BATCH_SCHEMA,
        *(runlog.signal_schema(kind) for kind in runlog.SIGNALS),
    ]
    return {
        "schemas": {s["title"]: _strip_descriptions(s) for s in schemas},
        "topics": [
            runlog.TRUTH_TOPIC,
            runlog.EVENTS_TOPIC,
            runlog.BUS_TOPIC,
            runlog.STATE_TOPIC,
            runlog.SIGNALS_PREFIX,
            can_schema.CAN_TOPIC_PREFIX,
            can_schema.DEFAULT_CHANNEL,
        ],
        "flag_bits": can_schema.FLAG_BITS,
        "names": [logformat.LOG_RECORD, logformat.SCENARIO_PREFIX, logformat.DBC_PREFIX],
        "versions": list(runlog.versions()),
    }


def format_description(fresh_logs: list[Path]) -> dict[str, Any]:
    return {"declared": declared_format(), "written": written_format(fresh_logs)}


def fingerprint(description: dict[str, Any]) -> str:
    text = json.dumps(description, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Tiny fresh runs that between them write every topic, schema and metadata key: the simulated
#: bus (compact frames, /sim/bus), python-can's virtual bus (one frame per message), event-
#: triggered Est (/node/state), SecOC with attacks (run.security, /sim/events records), sensors
#: on a physical plant (Sense, Soc, /sim/truth's battery fields) and the DC network.
FRESH_RUNS = {
    "case1": ["hil_scenarios/case1.toml"],
    "case1_virtual": ["hil_scenarios/case1.toml", "-i", "virtual"],
    "case1_event": ["hil_scenarios/case1_event.toml"],
    "case1_attack": ["hil_scenarios/case1_attack.toml"],
    "case1_battery": ["hil_scenarios/case1_battery.toml"],  # sensors: Sense, Soc
    "case4_network": ["hil_scenarios/case4_network.toml"],  # the DC network's truth fields
}


@pytest.fixture(scope="module")
def fresh_logs(tmp_path_factory) -> list[Path]:
    out = tmp_path_factory.mktemp("fresh_logs")
    paths = []
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(ROOT)
        mp.setenv("BESS_HIL_STATE_DIR", str(out / "state"))  # SecOC epochs (conftest.py)
        for name, args in FRESH_RUNS.items():
            path = out / f"{name}.mcap"
            # 0.05 h = 19 ticks: past the first Diag and Heartbeat (every 10 ticks)
            argv = ["run", *args, "--duration-h", "0.05", "-q", "-o", str(path)]
            with contextlib.redirect_stdout(io.StringIO()) as printed:
                code = main(argv)
            assert code == 0, printed.getvalue()
            paths.append(path)
    return paths


def _differences(old: Any, new: Any, where: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = [f"{where}/{k}: added" for k in new.keys() - old.keys()]
        out += [f"{where}/{k}: removed" for k in old.keys() - new.keys()]
        for k in old.keys() & new.keys():
            out += _differences(old[k], new[k], f"{where}/{k}")
        return sorted(out)
    if isinstance(old, list) and isinstance(new, list) and old != new:
        if all(isinstance(x, (str, int)) for x in old + new):
            added = [x for x in new if x not in old]
            removed = [x for x in old if x not in new]
            changes = [f"added {added}"] if added else []
            changes += [f"removed {removed}"] if removed else []
            return [f"{where}: {', '.join(changes) or 'reordered'}"]
    return [] if old == new else [f"{where}: {old!r} -> {new!r}"]


def _raise_version_message(what: str, fp: str) -> str:
    new = LOG_FORMAT_VERSION + 1
    return (
        f"{what}, but LOG_FORMAT_VERSION is still {LOG_FORMAT_VERSION}: when a topic or field is"
        f" added (or changed), raise LOG_FORMAT_VERSION in bus_sim/logs/logformat.py to {new},"
        f' add  {new}: "{fp}",  to FORMAT_FINGERPRINTS in tests/test_old_logs.py, and store'
        f" logs of the new format under tests/data/logs_v{new}/ (as tests/data/logs_v2/README.md"
        f" says; keep the old ones: they must still load)"
    )


def test_fresh_logs_have_the_format_of_the_stored_logs_of_their_version(fresh_logs):
    stored = sorted((DATA / f"logs_v{LOG_FORMAT_VERSION}").glob("*.mcap"))
    if not stored:
        pytest.fail(f"no stored logs of format {LOG_FORMAT_VERSION}", pytrace=False)
    old, new = written_format(stored), written_format(fresh_logs)
    if old != new:
        diff = "; ".join(_differences(old, new))
        pytest.fail(
            _raise_version_message(
                f"today's logs differ from the stored logs of format {LOG_FORMAT_VERSION} ({diff})",
                fingerprint(format_description(fresh_logs)),
            ),
            pytrace=False,
        )


def test_format_fingerprint_is_the_one_of_its_version(fresh_logs):
    fp = fingerprint(format_description(fresh_logs))
    known = FORMAT_FINGERPRINTS.get(LOG_FORMAT_VERSION)
    if known is None:
        pytest.fail(
            f"LOG_FORMAT_VERSION = {LOG_FORMAT_VERSION} has no fingerprint: add"
            f'  {LOG_FORMAT_VERSION}: "{fp}",  to FORMAT_FINGERPRINTS in tests/test_old_logs.py',
            pytrace=False,
        )
    if fp != known:
        pytest.fail(
            _raise_version_message(
                f"the log format's fingerprint is {fp}, not {known} (format"
                f" {LOG_FORMAT_VERSION}'s): a topic, schema, record field or metadata key changed",
                fp,
            ),
            pytrace=False,
        )


def test_each_format_version_has_its_own_fingerprint():
    assert max(FORMAT_FINGERPRINTS) == LOG_FORMAT_VERSION
    counts = Counter(FORMAT_FINGERPRINTS.values())
    assert all(n == 1 for n in counts.values()), "two versions with one format"
