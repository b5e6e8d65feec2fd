"""``bess-hil export`` against hostile outputs: OUT a symlink or a hard link of LOG, LOG the
partial name of OUT, and a disk that fills up half-way (raw, ``--compact``, ``--decoded``).

Every refusal is one line on stderr, exit 2, the input and an older OUT untouched, no partial
file left behind."""

from __future__ import annotations

import errno
import os

import pytest
from scenario_files import shortened

from bus_sim.cli import export_cmd, main
from bus_sim.outpath import partial_path
from bus_sim.tools import decoded_csv


def _one_error_line(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("bess-hil: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    """A short run log of Case 1 (every message kind, decodable)."""
    d = tmp_path_factory.mktemp("export")
    scenario = shortened("case1", d, 0.02)
    out = d / "run.mcap"
    assert main(["run", str(scenario), "-q", "-o", str(out)]) == 0
    return out


@pytest.fixture
def log(run_log, tmp_path, capsys):
    copy = tmp_path / "run.mcap"
    copy.write_bytes(run_log.read_bytes())
    capsys.readouterr()
    return copy


# ---- OUT is LOG under another name ---------------------------------------------------------


def _symlink(log, tmp_path, name):
    link = tmp_path / name
    link.symlink_to(log.name)  # relative: another path string for the same file
    return link


def _hardlink(log, tmp_path, name):
    link = tmp_path / name
    os.link(log, link)
    return link


@pytest.mark.parametrize("make", [_symlink, _hardlink], ids=["symlink", "hardlink"])
@pytest.mark.parametrize(
    ("name", "extra"),
    [("out.mcap", []), ("out.mcap", ["--compact"]), ("out.blf", []), ("out.csv", ["--decoded"])],
    ids=["mcap", "compact", "blf", "decoded"],
)
def test_export_onto_a_link_of_the_input_is_refused(log, tmp_path, capsys, make, name, extra):
    before = log.read_bytes()
    out = make(log, tmp_path, name)
    assert main(["export", str(log), str(out), *extra]) == 2
    _one_error_line(capsys, str(out), "is the input")
    assert log.read_bytes() == before
    assert not os.path.exists(partial_path(str(out)))


def test_export_from_a_link_onto_its_target_is_refused(log, tmp_path, capsys):
    before = log.read_bytes()
    link = _symlink(log, tmp_path, "link.mcap")
    assert main(["export", str(link), str(log)]) == 2
    _one_error_line(capsys, "is the input")
    assert log.read_bytes() == before


def test_export_whose_partial_name_is_the_input_is_refused(log, tmp_path, capsys):
    """OUT x.mcap is written as x.partial.mcap first: that must not be LOG."""
    src = tmp_path / "x.partial.mcap"
    os.replace(log, src)
    before = src.read_bytes()
    assert main(["export", str(src), str(tmp_path / "x.mcap")]) == 2
    _one_error_line(capsys, "is the input")
    assert src.read_bytes() == before
    assert not (tmp_path / "x.mcap").exists()


def test_export_to_a_plain_copy_still_works(log, tmp_path, capsys):
    out = tmp_path / "copy.blf"
    assert main(["export", str(log), str(out)]) == 0
    assert out.stat().st_size > 0
    assert not os.path.exists(partial_path(str(out)))


# ---- a full disk half-way --------------------------------------------------------------------


class _FullDiskWriter:
    """Wraps a python-can writer; the disk fills up after ``after`` frames."""

    def __init__(self, inner, after: int) -> None:
        self.inner = inner
        self.after = after

    def on_message_received(self, msg) -> None:
        if self.after <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.after -= 1
        self.inner.on_message_received(msg)

    def stop(self) -> None:
        self.inner.stop()


@pytest.mark.parametrize(
    ("name", "extra"),
    [("out.blf", []), ("out.mcap", ["--compact"]), ("out.asc", [])],
    ids=["blf", "compact", "asc"],
)
def test_full_disk_leaves_the_old_output_untouched(log, tmp_path, capsys, monkeypatch, name, extra):
    real = export_cmd.open_writer
    monkeypatch.setattr(
        export_cmd, "open_writer", lambda *a, **kw: _FullDiskWriter(real(*a, **kw), 40)
    )
    out = tmp_path / name
    out.write_bytes(b"an earlier export")
    assert main(["export", str(log), str(out), *extra]) == 2
    _one_error_line(capsys, str(out), "No space left on device")
    assert out.read_bytes() == b"an earlier export"
    assert not os.path.exists(partial_path(str(out)))


def test_full_disk_without_an_old_output_leaves_nothing(log, tmp_path, capsys, monkeypatch):
    real = export_cmd.open_writer
    monkeypatch.setattr(
        export_cmd, "open_writer", lambda *a, **kw: _FullDiskWriter(real(*a, **kw), 40)
    )
    out = tmp_path / "new.blf"
    assert main(["export", str(log), str(out)]) == 2
    _one_error_line(capsys, str(out), "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]


class _FullDiskCsv:
    """Stands in for the ``csv`` module of bus_sim.tools.decoded_csv: rows fail after ``after``."""

    def __init__(self, after: int) -> None:
        import csv

        self._csv = csv
        self.after = after

    def writer(self, f):
        inner = self._csv.writer(f)
        outer = self

        class _W:
            def writerow(self, row):
                if outer.after <= 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                outer.after -= 1
                return inner.writerow(row)

        return _W()


def test_full_disk_decoded_leaves_the_old_output_untouched(log, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(decoded_csv, "csv", _FullDiskCsv(30))
    out = tmp_path / "out.csv"
    out.write_text("an earlier export\n")
    assert main(["export", str(log), str(out), "--decoded"]) == 2
    _one_error_line(capsys, str(out), "No space left on device")
    assert out.read_text() == "an earlier export\n"
    assert not os.path.exists(partial_path(str(out)))


def test_decoded_export_is_renamed_into_place(log, tmp_path, capsys):
    out = tmp_path / "out.csv"
    out.write_text("old\n")
    assert main(["export", str(log), str(out), "--decoded"]) == 0
    assert out.read_text().startswith("time_s,tick,message")
    assert not os.path.exists(partial_path(str(out)))
