"""``scripts/test.sh``'s retry, on throwaway projects: what a rerun may prove and what it may not.

Each case copies ``test.sh`` and ``failed_tests.py`` into a temporary project with a tiny test
tree of its own (its ``bootstrap.sh`` only puts this interpreter first on PATH) and runs
``bash scripts/test.sh`` there, as CI runs it here.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rosutil import ROOT

PYTEST_INI = """[pytest]
testpaths = test
addopts = -q -p no:cacheprovider -p xdist.plugin
markers =
    serial: one at a time
"""

PASSING = """
import pytest


def test_one_passes():
    pass


@pytest.mark.parametrize("n", [1, 2])
def test_two_pass(n):
    pass


@pytest.mark.serial
def test_a_serial_one_passes():
    pass
"""

#: fails the first time it runs in the project, passes ever after (the flag file is the project's)
FAILS_ONCE = """
from pathlib import Path

import pytest


def first_time(name: str) -> bool:
    flag = Path(__file__).with_name(name)
    if flag.exists():
        return False
    flag.write_text("failed once")
    return True


def test_fails_once_then_passes():
    assert not first_time("once.flag"), "the first run fails"


@pytest.mark.serial
def test_serial_fails_once_then_passes():
    assert not first_time("serial-once.flag"), "the first run fails"
"""

ALWAYS_FAILS = """
import os


def test_always_fails():
    assert False, "always"


def test_fails_two_at_a_time_passes_alone():
    assert os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") == "1", "another test runs beside it"
"""

#: pytest exits 1 although no test failed (as a crashed run or a hook's error would)
EXIT_1_HOOK = """
def pytest_sessionfinish(session, exitstatus):
    session.exitstatus = 1
"""


def project(tmp_path: Path, tests: dict[str, str], conftest: str = "") -> Path:
    root = tmp_path / "project"
    (root / "scripts").mkdir(parents=True)
    for name in ("test.sh", "failed_tests.py"):
        shutil.copy(ROOT / "scripts" / name, root / "scripts" / name)
    (root / "scripts" / "bootstrap.sh").write_text(f'export PATH="{Path(sys.executable).parent}:$PATH"\n')
    (root / "pytest.ini").write_text(PYTEST_INI)
    (root / "test").mkdir()
    (root / "test" / "conftest.py").write_text(conftest)
    for name, text in tests.items():
        (root / "test" / name).write_text(text)
    return root


def run_suite(root: Path) -> tuple[int, list[str]]:
    """Run the project's ``scripts/test.sh`` as CI does; its exit status and its stdout's lines."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}   # not this run's xdist worker
    env["PASSCOORD_TEST_WORKERS"] = "2"
    # the plugins the venv's ROS wheels register are found through every distribution's metadata at each
    # start (0.8 s of CPU per pytest process, and a suite run here starts up to ten): xdist alone is loaded
    env["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"
    env.pop("MAX_AGAIN", None)
    done = subprocess.run(["bash", "scripts/test.sh"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)
    return done.returncode, done.stdout.splitlines()


def test_a_test_that_always_fails_or_fails_two_at_a_time_fails_the_suite(tmp_path):
    root = project(tmp_path, {"test_passing.py": PASSING, "test_failing.py": ALWAYS_FAILS})
    code, lines = run_suite(root)
    assert code != 0, lines
    # rerun two at a time, never alone: passing alone would have made the second one green
    rerun = [line for line in lines if line.startswith("test.sh: ") and "once more" in line]
    assert len(rerun) == 1 and "on each of the 2 workers at once" in rerun[0], lines
    assert "FAILED: test/test_failing.py::test_always_fails" in lines
    assert "FAILED: test/test_failing.py::test_fails_two_at_a_time_passes_alone" in lines
    assert not [line for line in lines if line.startswith("FLAKY")], lines
    assert lines[-1].startswith("test.sh: suite FAILED: 4 passed, 0 flaky (failed, then passed on the rerun), "
                                "2 failed, 0 skipped, 0 pytest error(s)"), lines[-1]
    assert (root / "test-results" / "flaky.txt").read_text() == ""
    assert {p.name for p in (root / "test-results").glob("*.xml")} == {"parallel.xml", "serial.xml",
                                                                       "rerun-parallel.xml"}


def test_a_test_that_fails_once_then_passes_is_reported_flaky_and_kept_in_the_results(tmp_path):
    root = project(tmp_path, {"test_passing.py": PASSING, "test_once.py": FAILS_ONCE})
    code, lines = run_suite(root)
    assert code == 0, lines
    flaky = ["test/test_once.py::test_fails_once_then_passes", "test/test_once.py::test_serial_fails_once_then_passes"]
    assert [line for line in lines if line.startswith("FLAKY: ")] == [f"FLAKY: {t}" for t in flaky], lines
    assert (root / "test-results" / "flaky.txt").read_text().splitlines() == flaky
    # the serial phase runs two at a time: its failure is rerun the same way, never alone
    rerun = [line for line in lines if line.startswith("test.sh: ") and "serial test(s) failed" in line]
    assert len(rerun) == 1 and "on each of the 2 serial workers at once" in rerun[0], lines
    assert {p.name for p in (root / "test-results").glob("*.xml")} == {"parallel.xml", "serial.xml",
                                                                       "rerun-parallel.xml", "rerun-serial.xml"}
    assert lines[-1].startswith("test.sh: suite passed: 4 passed, 2 flaky (failed, then passed on the rerun), "
                                "0 failed, 0 skipped, 0 pytest error(s)"), lines[-1]


@pytest.mark.parametrize("case", ["exit-1-without-a-failed-test", "collection-error"])
def test_pytests_own_errors_fail_the_suite_and_rerun_nothing(tmp_path, case):
    if case == "collection-error":
        root = project(tmp_path, {"test_passing.py": PASSING, "test_broken.py": "def test_x(:\n"})
        why = "the parallel run: exit 1, collection error in test/test_broken.py"   # pytest-xdist's exit status
    else:
        root = project(tmp_path, {"test_passing.py": PASSING}, conftest=EXIT_1_HOOK)
        why = "the parallel run: exit 1 with no failed test in its report"
    code, lines = run_suite(root)
    assert code != 0, lines
    assert f"ERROR: {why}" in lines, lines
    assert not [line for line in lines if "once more" in line], lines      # `pytest ""` would rerun the tree
    assert not (root / "test-results" / "rerun-parallel.xml").exists()
    assert lines[-1].startswith("test.sh: suite FAILED: ") and " 0 failed, " in lines[-1], lines[-1]


def test_the_results_directory_is_ignored_by_git():
    done = subprocess.run(["git", "check-ignore", "-q", "test-results/flaky.txt"], cwd=ROOT)
    assert done.returncode == 0
