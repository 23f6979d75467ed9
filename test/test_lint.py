"""The ROS linters on the whole package, as ROS Python packages run them (ament_flake8, ament_pep257).

Configuration: ament's own, with a 120-column line (``flake8.ini``) and, for docstrings,
three checks left out that fight this project's numpydoc style: D213 (the summary starts
on the first line), D401 (summaries may describe, "The shared key ..."), D413 (numpydoc
sections end at the closing quotes).
"""
from __future__ import annotations

import pytest

from rosutil import ROOT

PATHS = [str(ROOT / p) for p in ("passcoord_ros", "test", "launch", "scripts", "setup.py")]


@pytest.mark.linter
def test_flake8():
    from ament_flake8.main import main_with_errors
    rc, errors = main_with_errors(argv=["--config", str(ROOT / "flake8.ini"), *PATHS])
    assert rc == 0, f"{len(errors)} flake8 errors:\n" + "\n".join(errors[:20])


@pytest.mark.linter
def test_pep257():
    from ament_pep257.main import main
    rc = main(argv=[*PATHS, "--add-ignore", "D213", "D401", "D413"])
    assert rc == 0, "pep257 errors (see the output above)"
