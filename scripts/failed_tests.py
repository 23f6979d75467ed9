"""Print the pytest node id of every test a JUnit XML report lists as failed or in error.

``scripts/test.sh`` runs the tests that failed two at a time once more, alone.
"""
from __future__ import annotations

import sys
import xml.etree.ElementTree as ET


def failed_ids(path: str) -> list[str]:
    """Node ids (``test/test_x.py::test_y[p]``) of the failed and errored test cases in ``path``."""
    out = []
    for case in ET.parse(path).getroot().iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            module = case.get("classname", "").replace(".", "/")
            out.append(f"{module}.py::{case.get('name', '')}")
    return out


if __name__ == "__main__":
    print("\n".join(failed_ids(sys.argv[1])))
