"""Hostile input files, an adversarial pass (docs/bad_input.md, "Files"): scenarios, load CSVs,
the DBC, campaign files and campaign tables that are empty, in odd encodings, with byte-order
marks, huge or negative numbers, deep nesting, devices, FIFOs, sockets, directories, symlink
loops, names with newlines, truncated or garbled. Each ends in one ``bess-hil: error:`` line
and exit code 2 (naming the file, and the needle given), or is accepted (exit 0) where it is
valid.

The small inputs are in tests/hostile_inputs/files/ (the ``table_*`` files are
``bess-hil sweep tests/hostile_inputs/files/camp_table.toml`` tables, damaged by hand); what
cannot be a file in git (FIFOs, sockets, device links, sparse files beyond a limit, names with
newlines, tables of this version's digest) is made in a temporary directory. Every case runs in
one child process with its memory limited (:func:`test_hostile_files_defects.run_guarded`).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
from test_hostile_files_defects import FILES, one_error_line, run_guarded

from bus_sim.cli import main
from dbc import DBC_PATH, textfile
from hil_scenarios import shipped

CASE1 = shipped("case1")
OK = None  # expectation: accepted (exit 0)
#: Expectations for the static files: id -> (file, kind of command, needle or OK).
STATIC: dict[str, tuple[str, str, str | None]] = {
    # scenarios (bess-hil dbc SCENARIO)
    "scen_empty": ("scen_empty.toml", "scenario", "timing: missing required key"),
    "scen_latin1": ("scen_latin1.toml", "scenario", "file: not UTF-8 text (byte 11)"),
    "scen_nul": ("scen_nul.toml", "scenario", "TOML syntax error"),
    "scen_huge_int": ("scen_huge_int.toml", "scenario", "timing.substeps"),
    "scen_negative_substeps": ("scen_negative_substeps.toml", "scenario", "timing.substeps"),
    "scen_inf_duration": ("scen_inf_duration.toml", "scenario", "timing.duration_h"),
    "scen_nan_soc": ("scen_nan_soc.toml", "scenario", "nodes[0].soc0"),
    "scen_deep_40": ("scen_deep_40.toml", "scenario", "nested more than 32 deep"),
    "scen_dotted_deep": ("scen_dotted_deep.toml", "scenario", "a.a.a.a.a.a.a.a.a"),
    "scen_int_key_overflow": ("scen_int_key_overflow.toml", "scenario", "nodes[0].id"),
    "scen_csv_bom": ("scen_csv_bom.toml", "scenario", OK),
    "scen_csv_utf16": ("scen_csv_utf16.toml", "scenario", "csv_utf16.csv': UTF-16 text"),
    "scen_csv_nan": ("scen_csv_nan.toml", "scenario", "csv_nan.csv row 2"),
    "scen_csv_empty": ("scen_csv_empty.toml", "scenario", "csv_empty.csv has no data rows"),
    "scen_csv_huge": ("scen_csv_huge.toml", "scenario", "csv_huge.csv row 2"),
    "scen_csv_backwards": ("scen_csv_backwards.toml", "scenario", "is not after"),
    "scen_csv_dir": ("scen_csv_dir.toml", "scenario", "not a regular file (a directory)"),
    "scen_csv_dev_zero": ("scen_csv_dev_zero.toml", "scenario", "(a character device)"),
    # DBC files (BESS_HIL_DBC=FILE bess-hil dbc)
    "dbc_empty": ("dbc_empty.dbc", "dbc", "dbc_empty.dbc: not a loadable DBC file"),
    "dbc_garbage": ("dbc_garbage.dbc", "dbc", "not a loadable DBC file"),
    # campaign files (bess-hil sweep SPEC -o TABLE)
    "camp_empty": ("camp_empty.toml", "campaign", "scenario: missing required key"),
    "camp_grid_1e9": ("camp_grid_1e9.toml", "campaign", "count 1,000,000,000 is more than"),
    "camp_grid_product": ("camp_grid_product.toml", "campaign", "250,000 points (500 x 500 x"),
    "camp_samples_1e9": ("camp_samples_1e9.toml", "campaign", "sample.count: the campaign would"),
    "camp_replicates_1e9": ("camp_replicates_1e9.toml", "campaign", "replicates: the campaign"),
    "camp_int64": ("camp_int64.toml", "campaign", "must be at most 9223372036854775807"),
    "camp_uniform_overflow": ("camp_uniform_overflow.toml", "campaign", "not a finite number"),
    "camp_seed_negative": ("camp_seed_negative.toml", "campaign", "seed: -1 must be at least 0"),
    "camp_seed_huge": ("camp_seed_huge.toml", "campaign", OK),
    "camp_linspace_zero": ("camp_linspace_zero.toml", "campaign", "0 must be at least 1"),
    "camp_name_newline": ("camp_name_newline.toml", "campaign", "name: 'two\\nlines'"),
    "camp_scenario_dev_zero": ("camp_scenario_dev_zero.toml", "campaign", "(a character device)"),
    "camp_scenario_dir": ("camp_scenario_dir.toml", "campaign", "(a directory)"),
    "camp_index_huge": ("camp_index_huge.toml", "campaign", "the scenario has 2 nodes"),
    "camp_bom": ("camp_bom.toml", "campaign", OK),
    "camp_utf16": ("camp_utf16.toml", "campaign", "file: UTF-16 text (byte-order mark)"),
    "camp_mixed_rho0": ("camp_mixed_rho0.toml", "campaign-parquet", OK),
    "camp_attacks": ("camp_attacks.toml", "campaign", OK),
    "camp_forge_count": ("camp_forge_count.toml", "campaign", "faults.f.count: 1000 is outside"),
    "camp_forge_unknown": ("camp_forge_unknown.toml", "campaign", "takes no 'cont'"),
    # campaign tables (bess-hil report TABLE)
    "table_ok": ("table_ok.csv", "report", OK),
    "table_bom": ("table_bom.csv", "report", OK),
    "table_trunc_row": ("table_trunc_row.csv", "report", "unexpected end of data"),
    "table_trunc_quoted": ("table_trunc_quoted.csv", "report", "unexpected end of data"),
    "table_point_text": ("table_point_text.csv", "report", "column 'point': 'x' is not an"),
    "table_dup_point": ("table_dup_point.csv", "report", "row 2: point 0 is also row 1"),
    "table_metric_text": ("table_metric_text.csv", "report", "column 'max_xi': 'abc' is not"),
    "table_header_only": ("table_header_only.csv", "report", "the campaign table has no rows"),
    "table_not_campaign": ("table_not_campaign.csv", "report", "not a campaign table"),
    "table_nul": ("table_nul.csv", "report", "row 1, column 'verdict': a NUL"),
    "table_empty": ("table_empty.csv", "report", "empty file, not a campaign table"),
    "table_list_column": ("table_list_column.parquet", "report", "is not a plain value"),
    "table_trunc_parquet": ("table_trunc.parquet", "report", "cannot read the campaign table"),
    "table_garbage_parquet": ("table_garbage.parquet", "report", "cannot read the campaign table"),
}


def _argv(kind: str, path: Path, out: Path) -> tuple[list[str], dict[str, str]]:
    if kind == "scenario":
        return ["dbc", str(path)], {}
    if kind == "dbc":
        return ["dbc"], {"BESS_HIL_DBC": str(path)}
    if kind.startswith("campaign"):
        suffix = ".parquet" if kind.endswith("parquet") else ".csv"
        return ["sweep", str(path), "-o", str(out.with_suffix(suffix)), "-q", "--workers", "1"], {}
    assert kind == "report"
    return ["report", str(path), "-o", str(out)], {}


def _generated(d: Path) -> dict[str, tuple[list[str], dict[str, str], str | None]]:
    """Cases made on the spot: id -> (argv, env, needle or OK)."""
    cases: dict[str, tuple[list[str], dict[str, str], str | None]] = {}
    text = CASE1.read_bytes()

    def scen(name: str, data: bytes | None = None) -> Path:
        p = d / name
        if data is not None:
            p.write_bytes(data)
        return p

    def add(cid, argv, needle, env=None):
        cases[cid] = (argv, env or {}, needle)

    # ---- scenarios
    add("scen_bom", ["dbc", str(scen("bom.toml", b"\xef\xbb\xbf" + text))], OK)
    add("scen_utf16", ["dbc", str(scen("u16.toml", text.decode().encode("utf-16")))], "UTF-16 text")
    add("scen_utf32", ["dbc", str(scen("u32.toml", text.decode().encode("utf-32")))], "UTF-32 text")
    add("scen_dev_zero", ["dbc", "/dev/zero"], "/dev/zero: file: not a regular file (a character")
    (d / "null.toml").symlink_to("/dev/null")
    add("scen_link_dev_null", ["dbc", str(d / "null.toml")], "null.toml: file: not a regular file")
    os.mkfifo(d / "fifo.toml")
    add("scen_fifo", ["dbc", str(d / "fifo.toml")], "fifo.toml: file: not a regular file (a FIFO)")
    (d / "dir.toml").mkdir()
    add(
        "scen_dir", ["dbc", str(d / "dir.toml")], "dir.toml: file: not a regular file (a directory)"
    )
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(d / "sock.toml"))
    sock.close()
    add("scen_socket", ["dbc", str(d / "sock.toml")], "not a regular file (a socket)")
    big = text + b"#" * (textfile.LIMITS["scenario"] + 10) + b"\n"
    add("scen_too_large", ["dbc", str(scen("big.toml", big))], "more than a scenario file may have")
    nl = scen("bad\nname.toml", text.replace(b"substeps = 20", b"substeps = -20"))
    add("scen_newline_name", ["dbc", str(nl)], "bad\\nname.toml: timing.substeps")
    (d / "loop_a.toml").symlink_to(d / "loop_b.toml")
    (d / "loop_b.toml").symlink_to(d / "loop_a.toml")
    add("scen_symlink_loop", ["dbc", str(d / "loop_a.toml")], "Too many levels of symbolic links")
    add("scen_missing", ["dbc", str(d / "missing.toml")], "missing.toml: file: no such file")
    locked = scen("locked.toml", text)
    locked.chmod(0)
    root = os.geteuid() == 0  # root reads a file of mode 000
    add("scen_unreadable", ["dbc", str(locked)], OK if root else "Permission denied")
    deep = b"a1 = " + b"[" * 100_000 + b"]" * 100_000 + b"\n"
    add("scen_deep_100k", ["dbc", str(scen("deep.toml", deep))], "toml: arrays and tables nested")
    # ---- DBC files
    dbc = DBC_PATH.read_bytes()

    def dbc_case(cid, path, needle):
        add(cid, ["dbc"], needle, {"BESS_HIL_DBC": str(path)})

    dbc_case("dbc_bom", scen("bom.dbc", b"\xef\xbb\xbf" + dbc), OK)
    dbc_case("dbc_utf16", scen("u16.dbc", dbc.decode("cp1252").encode("utf-16")), "UTF-16 text")
    dbc_case("dbc_dev_zero", "/dev/zero", "/dev/zero: cannot read DBC file: not a regular file")
    os.mkfifo(d / "fifo.dbc")
    dbc_case("dbc_fifo", d / "fifo.dbc", "not a regular file (a FIFO)")
    (d / "dir.dbc").mkdir()
    dbc_case("dbc_dir", d / "dir.dbc", "not a regular file (a directory)")
    with (d / "big.dbc").open("wb") as fh:
        fh.truncate(textfile.LIMITS["DBC"] + 1)  # sparse
    dbc_case("dbc_too_large", d / "big.dbc", "more than a DBC file may have")
    # the installed DBC's own text is the layout, whatever its name; an edited one is parsed
    # (by cantools, which takes the format from the suffix)
    dbc_case("dbc_copy_txt_suffix", scen("copy.txt", dbc), OK)
    dbc_case("dbc_edited_copy", scen("edited.dbc", dbc + b"\n"), OK)
    dbc_case("dbc_edited_txt_suffix", scen("edited.txt", dbc + b"\n"), "but got 'txt'")
    dbc_case("dbc_newline_name", scen("x\ny.dbc", b"garbage"), "x\\ny.dbc: not a loadable DBC")
    # ---- campaign files
    os.mkfifo(d / "fifo_c.toml")
    out = str(d / "t.csv")
    add(
        "camp_fifo",
        ["sweep", str(d / "fifo_c.toml"), "-o", out],
        "fifo_c.toml: file: not a regular",
    )
    spec = (
        (FILES / "camp_table.toml").read_text().replace('"base.toml"', f'"{FILES / "base.toml"}"')
    )
    deep_set = spec + '[set]\n"a1" = ' + "{ a = " * 100_000 + "1" + " }" * 100_000 + "\n"
    add("camp_deep_set", ["sweep", str(scen("deep_c.toml", deep_set.encode())), "-o", out],
        "deep_c.toml: toml: arrays and tables nested")  # fmt: skip
    good = scen("good_c.toml", spec.encode())
    (d / "afile").write_text("x")
    add("camp_out_parent_file", ["sweep", str(good), "-o", str(d / "afile" / "t.csv"), "-q"],
        "afile/t.csv")  # fmt: skip
    (d / "out_dir.csv").mkdir()
    add("camp_out_is_dir", ["sweep", str(good), "-o", str(d / "out_dir.csv"), "-q"], "out_dir.csv")
    add("camp_points_negative", ["sweep", str(good), "-o", out, "--points", "-3"], "--points")
    add("camp_workers_huge", ["sweep", str(good), "-o", out, "--workers", "100000"], "--workers")
    add("camp_out_txt", ["sweep", str(good), "-o", str(d / "t.txt")], "is .parquet or .csv")
    os.mkfifo(d / "fifo_t.csv")
    add("camp_out_fifo", ["sweep", str(good), "-o", str(d / "fifo_t.csv"), "-q"],
        "fifo_t.csv: not a regular file (a FIFO)")  # fmt: skip
    # ---- tables given to report
    os.mkfifo(d / "fifo_r.csv")
    add("table_fifo", ["report", str(d / "fifo_r.csv"), "-o", str(d / "m")], "(a FIFO)")
    (d / "zero.csv").symlink_to("/dev/zero")
    add("table_dev_zero", ["report", str(d / "zero.csv"), "-o", str(d / "m")], "character device")
    # ---- tables of this campaign given to a resumed sweep
    table = d / "done.csv"
    assert main(["sweep", str(good), "-o", str(table), "-q", "--workers", "1"]) == 0
    lines = table.read_bytes().split(b"\r\n")

    def resume(cid, data, needle, suffix=".csv"):
        p = scen(f"{cid}{suffix}", data)
        add(cid, ["sweep", str(good), "-o", str(p), "-q", "--workers", "1"], needle)

    resume("resume_ok", table.read_bytes(), OK)
    cut = lines[3].split(b",")[0]  # the row of point 2 cut after its first cell
    resume("resume_trunc_row", b"\r\n".join([*lines[:3], cut]), "row 3 (line 4): 1 cells")
    resume("resume_point_text", b"\r\n".join([lines[0], b"y" + lines[1], *lines[2:]]), "'point'")
    key = b"\r\n".join([lines[0], lines[1].replace(b"0.001", b"0.002", 1), *lines[2:]])
    resume("resume_key_garbled", key, "row 1 (point 0): its key")
    resume("resume_trunc_end", table.read_bytes()[:-30], "unexpected end of data")
    resume(
        "resume_trunc_parquet",
        (FILES / "table_trunc.parquet").read_bytes(),
        "cannot read",
        ".parquet",
    )
    resume(
        "resume_other_campaign",
        (FILES / "table_ok.csv").read_bytes(),
        "written by another campaign",
    )
    return cases


def all_cases(d: Path) -> dict[str, tuple[list[str], dict[str, str], str | None]]:
    """Every case, static and generated: id -> (argv, env, needle or OK)."""
    cases = {}
    for cid, (name, kind, needle) in STATIC.items():
        argv, env = _argv(kind, FILES / name, d / f"out_{cid}")
        cases[cid] = (argv, env, needle)
    cases.update(_generated(d))
    return cases


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    cases = all_cases(d)
    assert sorted(cases) == sorted([*STATIC, *GENERATED])
    got = run_guarded(
        [{"id": c, "argv": a, "env": e, "timeout": 60} for c, (a, e, _) in cases.items()]
    )
    yield {c: (got[c], cases[c][2]) for c in cases}
    for p in d.rglob("*"):  # the mode-000 file: let the clean-up remove it
        if p.is_file() and not p.is_symlink():
            p.chmod(0o644)


#: The cases :func:`_generated` makes (checked against it by the fixture).
GENERATED = (
    "scen_bom", "scen_utf16", "scen_utf32", "scen_dev_zero", "scen_link_dev_null", "scen_fifo",
    "scen_dir", "scen_socket", "scen_too_large", "scen_newline_name", "scen_symlink_loop",
    "scen_missing", "scen_unreadable", "scen_deep_100k",
    "dbc_bom", "dbc_utf16", "dbc_dev_zero", "dbc_fifo", "dbc_dir", "dbc_too_large",
    "dbc_copy_txt_suffix", "dbc_edited_copy", "dbc_edited_txt_suffix",
    "dbc_newline_name",
    "camp_fifo", "camp_deep_set", "camp_out_parent_file", "camp_out_is_dir",
    "camp_points_negative", "camp_workers_huge", "camp_out_txt", "camp_out_fifo",
    "table_fifo", "table_dev_zero",
    "resume_ok", "resume_trunc_row", "resume_point_text", "resume_key_garbled",
    "resume_trunc_end", "resume_trunc_parquet", "resume_other_campaign",
)  # fmt: skip


@pytest.mark.parametrize("case", [*STATIC, *GENERATED])
def test_a_hostile_file_is_one_line_or_accepted(results, case):
    result, needle = results[case]
    if needle is OK:
        assert result["exc"] is None, result["exc"]
        assert result["rc"] == 0, result
        assert "error" not in result["stderr"], result["stderr"]
    else:
        one_error_line(result, needle)


def test_a_bom_csv_keeps_its_first_row():
    """A UTF-8 byte-order mark before the first row made it look like a header: it was dropped."""
    from hil_scenarios.loader import load_scenario

    points = load_scenario(FILES / "scen_csv_bom.toml").nodes[0].load.points
    assert points[0] == (0.0, 0.05) and len(points) == 3
