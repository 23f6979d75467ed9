"""Shared fixtures: paths of the shipped scenarios."""
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def config_dir() -> Path:
    return CONFIG


@pytest.fixture
def network(tmp_path):
    """A private copy of config/ whose path marks every process a test starts;
    whatever still carries it at the end is killed, and the test fails."""
    from rosutil import reap
    work = tmp_path / "cfg"
    shutil.copytree(CONFIG, work)
    yield work
    left = reap(str(work))
    assert not left, f"processes left running: {left}"
