"""A run log stands alone: the scenario, its load CSVs and the DBC are embedded (attachments),
with a log format version; rerun and report work from any directory; a newer format is refused.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cantools
import pytest

from bus_sim.cli import main
from bus_sim.logs.logformat import LOG_FORMAT_VERSION, LOG_RECORD
from bus_sim.mcaplog import McapLog, McapReader
from dbc.codec import get_codec
from dbc.generate import render
from dbc.layout import SENSOR_KINDS
from hil_scenarios import shipped

CSV_LOADS = {
    1: "time_h,load\n0,0.06\n0.25,0.07\n0.5,0.05\n",
    2: "# node 2\n0,0.07\n0.5,0.065\n",
}


@pytest.fixture(scope="module")
def csv_run(tmp_path_factory) -> tuple[Path, Path]:
    """A 0.5 h Case 1 run whose nodes 1 and 2 take their loads from CSV files (one in a
    subdirectory), logged; returns (scenario directory, log)."""
    where = tmp_path_factory.mktemp("scenario")
    (where / "loads").mkdir()
    (where / "load1.csv").write_text(CSV_LOADS[1])
    (where / "loads" / "load2.csv").write_text(CSV_LOADS[2])
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 0.5", shipped("case1").read_text())
    lines = text.splitlines()
    loads = [i for i, line in enumerate(lines) if line.startswith("load = ")]
    lines[loads[0]] = 'load = { kind = "csv", file = "load1.csv" }'
    lines[loads[1]] = 'load = { kind = "csv", file = "loads/load2.csv" }'
    (where / "csvcase.toml").write_text("\n".join(lines) + "\n")
    log = where / "csvcase.mcap"
    assert main(["run", str(where / "csvcase.toml"), "-o", str(log), "-q"]) == 0
    return where, log


def test_the_log_embeds_the_scenario_its_csv_files_and_the_dbc(csv_run):
    where, log = csv_run
    reader = McapReader(log)
    attachments = reader.attachments
    assert attachments["scenario/csvcase.toml"].data == (where / "csvcase.toml").read_bytes()
    assert attachments["scenario/load1.csv"].data == CSV_LOADS[1].encode()
    assert attachments["scenario/loads/load2.csv"].data == CSV_LOADS[2].encode()
    assert attachments["scenario/load1.csv"].media_type == "text/csv"
    # the generated DBC is embedded for the scenario's node IDs: the same layout, 3 + 5 x 4 messages
    # (Nmt, Sync and RunEnd, then each kind per node)
    assert get_codec().generated
    dbc_name = reader.metadata[LOG_RECORD]["dbc"]
    assert dbc_name == "dbc/bess_hil_case1.dbc"  # named after the scenario
    embedded = attachments[dbc_name].data.decode()
    assert embedded == render([1, 2, 3, 4], skip=SENSOR_KINDS)  # (no sensors: no sensor frames)
    db = cantools.database.load_string(embedded, database_format="dbc")
    assert sorted(m.name for m in db.messages) == sorted(
        ["Nmt", "RunEnd", "Sync"]
        + [
            f"{kind}_{n}"
            for kind in ("Est", "Meas", "Cmd", "Diag", "Heartbeat")
            for n in (1, 2, 3, 4)
        ]
    )
    record = reader.metadata[LOG_RECORD]
    assert record["format_version"] == str(LOG_FORMAT_VERSION)
    assert json.loads(record["files"]) == {
        "load1.csv": "scenario/load1.csv",
        "loads/load2.csv": "scenario/loads/load2.csv",
    }


def test_rerun_and_report_from_an_empty_directory(csv_run, tmp_path, monkeypatch, capsys):
    where, log = csv_run
    elsewhere = tmp_path / "empty"
    elsewhere.mkdir()
    shutil.copy(log, elsewhere / "copy.mcap")
    hidden = where.with_name(where.name + "-moved")
    where.rename(hidden)  # the scenario and CSV paths recorded in the log no longer exist
    try:
        monkeypatch.chdir(elsewhere)
        assert main(["rerun", "copy.mcap", "-q"]) == 0
        assert "identical" in capsys.readouterr().out
        assert main(["report", "copy.mcap", "-o", "report"]) == 0
        assert any((elsewhere / "report").glob("*.png"))
    finally:
        hidden.rename(where)


def test_a_newer_log_format_is_refused_in_one_line(csv_run, tmp_path, capsys):
    _, log = csv_run
    reader = McapReader(log)
    frames = list(reader)
    newer = tmp_path / "newer.mcap"
    with McapLog(newer) as out:
        for name, attachment in reader.attachments.items():
            out.add_attachment(name, attachment.data, attachment.media_type)
        for name, record in reader.metadata.items():
            if name == LOG_RECORD:
                record = {**record, "format_version": str(LOG_FORMAT_VERSION + 1)}
            out.add_metadata(name, record)
        for msg in frames:
            out.write_frame(msg)
    for command in (["rerun", str(newer), "-q"], ["report", str(newer), "-o", str(tmp_path / "r")]):
        assert main(command) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert f"log format version {LOG_FORMAT_VERSION + 1} is newer" in err
        assert str(newer) in err
