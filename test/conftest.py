"""Shared fixtures: paths of the shipped scenarios."""
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def config_dir() -> Path:
    return CONFIG
