"""Read pytest's JUnit XML reports for ``scripts/test.sh``: failed test ids, and outcome counts.

``failed_tests.py REPORT...`` prints the node id (``test/test_x.py::test_y[p]``) of every test
case the reports list as failed or in error, once each, in report order, and nothing at all
when there is none. ``failed_tests.py --count REPORT...`` prints ``PASSED SKIPPED``: how many
test ids passed (every case of the id, in every report given) and how many were skipped.
``failed_tests.py --collection-errors REPORT...`` prints the test files that failed to be
collected (pytest-xdist reports them as a case in error, and exits 1): those are no test's
failure, and nothing to rerun.
"""
from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def node_id(classname: str, name: str, root: Path = Path(".")) -> str:
    """The pytest node id of a JUnit test case: ``test.test_x.TestC`` + ``t`` -> ``test/test_x.py::TestC::t``.

    The module is the longest leading part of ``classname`` that names a file under ``root``.
    """
    parts = classname.split(".") if classname else []
    for n in range(len(parts), 0, -1):
        module = "/".join(parts[:n]) + ".py"
        if (root / module).is_file():
            return "::".join([module, *parts[n:], name])
    return f"{'/'.join(parts)}.py::{name}"


def _collection_error(case: ET.Element) -> bool:
    error = case.find("error")
    return not case.get("classname") and error is not None and error.get("message") == "collection failure"


def collection_errors(paths: list[str]) -> list[str]:
    """The test files of ``paths`` whose collection failed (``test/test_x.py``), once each."""
    found = [case.get("name", "").replace(".", "/") + ".py" for path in paths
             for case in ET.parse(path).getroot().iter("testcase") if _collection_error(case)]
    return list(dict.fromkeys(found))


def outcomes(paths: list[str]) -> dict[str, str]:
    """Every test id of ``paths`` and its outcome: ``failed`` if any case of it failed, else ``skipped`` or ``passed``.

    A file that failed to be collected is no test (see :func:`collection_errors`).
    """
    out: dict[str, str] = {}
    for path in paths:
        for case in ET.parse(path).getroot().iter("testcase"):
            if _collection_error(case):
                continue
            tid = node_id(case.get("classname", ""), case.get("name", ""))
            if case.find("failure") is not None or case.find("error") is not None:
                out[tid] = "failed"
            elif out.get(tid) != "failed":
                out[tid] = "skipped" if case.find("skipped") is not None else "passed"
    return out


def failed_ids(paths: list[str]) -> list[str]:
    """Node ids of the failed and errored test cases of ``paths``, once each."""
    return [tid for tid, outcome in outcomes(paths).items() if outcome == "failed"]


def main(argv: list[str]) -> int:
    """Print what ``argv`` asks (see the module's docstring); 2 without a report."""
    option = argv[0] if argv[:1] in (["--count"], ["--collection-errors"]) else None
    paths = argv[1:] if option else argv
    if not paths:
        print("usage: failed_tests.py [--count | --collection-errors] REPORT...", file=sys.stderr)
        return 2
    if option == "--count":
        found = list(outcomes(paths).values())
        print(found.count("passed"), found.count("skipped"))
    else:
        for tid in collection_errors(paths) if option else failed_ids(paths):
            print(tid)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
