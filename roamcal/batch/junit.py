"""JUnit XML of a batch: one test suite per log, one test case for its run and one per gate.

The layout is the one GitHub Actions reporters, GitLab (``artifacts:reports:junit``) and Jenkins
read: ``<testsuites>`` → ``<testsuite>`` → ``<testcase classname name time>`` with ``<error>``
(the log could not be calibrated), ``<failure>`` (a gate failed, or a built-in quality check:
type ``QualityCheckFailed``, case ``check <check> <sensor.parameter>``) or ``<skipped>`` (a gate
not checked because the run failed). A gate's message names the value and the limit.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

from roamcal.batch.outcome import BatchOutcome, LogRecord
from roamcal.fsutil import atomic_write_bytes

SUITE_PREFIX = "roamcal.batch"
_XML_BAD = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f\ud800-\udfff\ufffe\uffff]")


def _text(value: str) -> str:
    """Escape characters XML 1.0 cannot hold (control bytes, undecodable file-name bytes).

    They are shown as ``\\x01`` / ``\\udcff``, so the name stays recognisable.
    """
    return _XML_BAD.sub(lambda m: m.group().encode("unicode_escape", "backslashreplace")
                        .decode("ascii"), value)


def _seconds(value: float) -> str:
    """Format a duration the way JUnit readers expect (seconds, 3 decimals)."""
    return f"{max(value, 0.0):.3f}"


def _case(suite: ET.Element, classname: str, name: str, seconds: float) -> ET.Element:
    """Append a test case to a suite."""
    return ET.SubElement(suite, "testcase", {"classname": classname, "name": _text(name),
                                             "time": _seconds(seconds)})


def _suite(record: LogRecord, timestamp: str, gate_names: list[str],
           mode: str = "calibrate") -> ET.Element:
    """Return one log's test suite: the run, then each gate."""
    r = record.result
    classname = _text(f"{SUITE_PREFIX}.{r.stem}")
    suite = ET.Element("testsuite", {"name": classname, "timestamp": timestamp,
                                     "hostname": _text(r.host or "localhost")})
    props = ET.SubElement(suite, "properties")
    ET.SubElement(props, "property", {"name": "log", "value": _text(r.log)})
    if r.messages is not None:
        ET.SubElement(props, "property", {"name": "messages", "value": str(r.messages)})
    run = _case(suite, classname, mode, r.duration_s)
    errors = failures = skipped = 0
    if not r.ok:
        errors = 1
        err = ET.SubElement(run, "error", {"message": _text(r.error),
                                           "type": r.error_type or "error"})
        err.text = _text(r.detail or r.error)
    verdicts = [(f"gate {g.gate}", "GateFailed", g) for g in record.gates]
    verdicts += [(g.gate, "QualityCheckFailed", g) for g in record.check_verdicts]
    for name, kind, gate in verdicts:
        case = _case(suite, classname, name, 0.0)
        if not gate.passed:
            failures += 1
            fail = ET.SubElement(case, "failure", {"message": _text(gate.message),
                                                   "type": kind})
            fail.text = _text(gate.message)
        else:
            ET.SubElement(case, "system-out").text = _text(gate.message)
    if not r.ok:
        for name in gate_names:
            case = _case(suite, classname, f"gate {name}", 0.0)
            skipped += 1
            ET.SubElement(case, "skipped", {"message": "not checked: the run failed"})
    tests = 1 + len(verdicts) + skipped
    suite.attrib.update({"tests": str(tests), "failures": str(failures), "errors": str(errors),
                         "skipped": str(skipped), "time": _seconds(r.duration_s)})
    return suite


def junit_tree(outcome: BatchOutcome) -> ET.ElementTree:
    """Return the JUnit document of a batch."""
    stamp = outcome.started.replace(microsecond=0, tzinfo=None).isoformat()
    root = ET.Element("testsuites", {"name": "roamcal batch"})
    totals = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
    for record in outcome.records:
        suite = _suite(record, stamp, outcome.gate_names, outcome.mode)
        for key in totals:
            totals[key] += int(suite.attrib[key])
        root.append(suite)
    root.attrib.update({k: str(v) for k, v in totals.items()})
    root.attrib["time"] = _seconds(outcome.duration_s)
    ET.indent(root)
    return ET.ElementTree(root)


def junit_bytes(outcome: BatchOutcome) -> bytes:
    """Return the JUnit XML of a batch as UTF-8 bytes with an XML declaration."""
    return ET.tostring(junit_tree(outcome).getroot(), encoding="utf-8", xml_declaration=True)


def write_junit(path: str | Path, outcome: BatchOutcome) -> Path:
    """Write the batch's JUnit XML atomically."""
    target = Path(path)
    atomic_write_bytes(target, junit_bytes(outcome) + b"\n")
    return target
