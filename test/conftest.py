"""Shared fixtures: paths of the shipped scenarios."""
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
QUICK = Path(__file__).resolve().parent / "scenarios"   # test variants made to converge in seconds


@pytest.fixture(scope="session")
def config_dir() -> Path:
    return CONFIG


@pytest.fixture(scope="session", autouse=True)
def _run_dirs_in_the_tests_tmp(tmp_path_factory):
    """The run directories a failed run keeps (spawn's, under $TMPDIR) land in pytest's temp tree, not /tmp."""
    import os
    runs = tmp_path_factory.mktemp("runs")
    old = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = str(runs)
    yield
    if old is None:
        os.environ.pop("TMPDIR", None)
    else:
        os.environ["TMPDIR"] = old


@pytest.fixture
def network(tmp_path):
    """Give a private copy of config/ (and of test/scenarios/) whose path marks every process a test starts.

    Whatever still carries it at the end is killed, and the test fails.
    """
    from rosutil import reap
    work = tmp_path / "cfg"
    shutil.copytree(CONFIG, work)
    for quick in QUICK.glob("*.yaml"):
        shutil.copy(quick, work / quick.name)
    yield work
    left = reap(str(work))
    assert not left, f"processes left running: {left}"


@pytest.fixture
def ros_node():
    """An rclpy node of the test itself, in a domain of its own; cleaned up always."""
    import rclpy
    from rclpy.node import Node
    from rosutil import fresh_domain
    domain = fresh_domain()
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node("test_injector", context=ctx)
    yield node, domain, ctx
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With PASSCOORD_TEST_CPU_LOG set: each test's CPU seconds (its own and its waited-for processes') appended there.

    The suite is CPU-bound on small machines: this is where its time goes, whatever else the machine runs.
    """
    import os
    log = os.environ.get("PASSCOORD_TEST_CPU_LOG")
    if not log:
        yield
        return
    import resource
    import time

    def cpu() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime
    c0, t0 = cpu(), time.monotonic()
    yield
    with open(log, "a") as f:
        f.write(f"{cpu() - c0:.2f} {time.monotonic() - t0:.2f} {item.nodeid}\n")
