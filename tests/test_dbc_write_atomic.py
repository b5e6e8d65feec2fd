"""``bess-hil dbc --write PATH`` writes partial-then-rename: a failed write (a full disk) leaves
the old file as it was, no partial file, and one line."""

from __future__ import annotations

import os

from bus_sim.cli import main


def test_a_failed_dbc_write_keeps_the_old_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / "mine.dbc"
    out.write_text("an earlier DBC\n")

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    assert main(["dbc", "--write", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0], err
    assert out.read_text() == "an earlier DBC\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.dbc"]
    monkeypatch.undo()
    assert main(["dbc", "--write", str(out)]) == 0
    assert out.read_text().startswith("VERSION")
