"""``bess-hil sim --dut N --junit FILE``: the DUT verdicts as JUnit XML.

One ``<testsuite>`` per DUT (``bess-hil DUT node N``), one ``<testcase>`` per row of its
verdict table (``classname`` ``bess_hil.dut.nodeN``, ``name`` the check): a failed check
holds a ``<failure>`` (its first tick and detail), an n/a one ``<skipped>``. The file is
written under its partial name and renamed when complete (:func:`bus_sim.outpath.atomic_output`),
so a CI job never reads half a file.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

from bus_sim.conformance.verdict import FAIL, NA, DutVerdict
from bus_sim.outpath import atomic_output


def junit_tree(verdicts: list[DutVerdict], scenario: str) -> ET.ElementTree:
    """The XML document of ``verdicts`` (see the module docstring)."""
    checks = [c for v in verdicts for c in v.checks]
    root = ET.Element(
        "testsuites",
        name=f"bess-hil sim --dut: {scenario}",
        tests=str(len(checks)),
        failures=str(sum(c.result == FAIL for c in checks)),
        skipped=str(sum(c.result == NA for c in checks)),
    )
    for v in verdicts:
        suite = ET.SubElement(
            root,
            "testsuite",
            name=f"bess-hil DUT node {v.node}",
            tests=str(len(v.checks)),
            failures=str(sum(c.result == FAIL for c in v.checks)),
            skipped=str(sum(c.result == NA for c in v.checks)),
            errors="0",
        )
        props = ET.SubElement(suite, "properties")
        for key, value in (
            ("scenario", scenario),
            ("mode", v.mode),
            ("tolerance", f"{v.tolerance:g}"),
            ("bounds_only", str(v.bounds_only).lower()),
        ):
            ET.SubElement(props, "property", name=key, value=value)
        for c in v.checks:
            case = ET.SubElement(
                suite, "testcase", classname=f"bess_hil.dut.node{v.node}", name=c.name, time="0"
            )
            if c.result == FAIL:
                failure = ET.SubElement(
                    case, "failure", message=f"first tick {c.when}: {c.detail}", type="conformance"
                )
                failure.text = f"node {v.node}, {c.name}: first tick {c.when}: {c.detail}"
            elif c.result == NA:
                ET.SubElement(case, "skipped", message=f"n/a: {c.detail}")
    ET.indent(root)
    return ET.ElementTree(root)


def write_junit(path: str, verdicts: list[DutVerdict], scenario: str) -> None:
    """Write ``verdicts`` to ``path`` atomically."""
    tree = junit_tree(verdicts, scenario)
    with atomic_output(path, "--junit") as tmp:
        tree.write(tmp, encoding="utf-8", xml_declaration=True)
