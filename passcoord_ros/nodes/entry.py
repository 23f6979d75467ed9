"""The executables as ``ros2 run`` and ``ros2 launch`` start them (the package's console scripts).

Each entry answers ``--help``, ``-h`` and ``--ros-args --help`` with the node's usage
before rclpy starts (rcl refuses an unknown ROS argument), and takes a stop asked for
while the process still starts quietly: SIGINT or SIGTERM during the imports (numpy,
rclpy: seconds on a loaded host) ends it with one line and exit 0, and a Ctrl-C that
reaches the node's ``main`` before or after its own handling is exit 0 too, never a
``KeyboardInterrupt`` traceback. ``ros2 launch`` reports a node that stopped as asked
as "finished cleanly" only if it exits 0.

Only the standard library is imported here, and ``import passcoord_ros`` is lazy, so
the stop signals are taken from the first line on. ``python -m passcoord_ros.nodes.NODE``
runs the node module itself, without this.
"""
from __future__ import annotations

import importlib
import signal
import sys

#: The signals a starting process takes as a stop (the launch's stop signals).
START_STOPS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def _take_blocked() -> None:
    """Unblock the stop signals, and take one that is pending.

    ``network.launch.py`` starts its nodes with them blocked, so that one sent while the
    interpreter itself starts waits, pending, for the handlers here instead of a traceback.
    """
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, START_STOPS)


def run(executable: str, argv: list[str] | None = None) -> int:
    """Start ``passcoord_ros.nodes.<executable>``'s ``main``: its help, a quiet stop while it starts, its exit code."""
    asked: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: asked.append(signum)) for s in START_STOPS}
    _take_blocked()
    try:
        from ..node_params import answer_help
        answer_help(executable, argv)                # usage, exit 0; nothing of ROS loaded
        main = None if asked else importlib.import_module(f"{__package__}.{executable}").main
    finally:
        for s, handler in previous.items():
            if handler is not None:       # None: set outside Python; leave it as the import left it
                signal.signal(s, handler)
    if asked:
        print(f"stopped by {signal.Signals(asked[0]).name} while starting", file=sys.stderr)
        return 0
    try:
        try:
            return main()
        finally:    # done: a stop now (a launch ending) has nothing left to stop, and the interpreter's own
            for s in START_STOPS:   # teardown resets handlers (not SIG_IGN) to the default, death by signal
                signal.signal(s, signal.SIG_IGN)
    except KeyboardInterrupt:    # a Ctrl-C outside the node's own try (rclpy starting, its teardown)
        return 0


def agent_node() -> int:
    """``agent_node``: one process of agents (:func:`passcoord_ros.nodes.agent_node.main`)."""
    return run("agent_node")


def monitor_node() -> int:
    """``monitor_node``: the run's monitor (:func:`passcoord_ros.nodes.monitor_node.main`)."""
    return run("monitor_node")


def plant_node() -> int:
    """``plant_node``: a simulated ``type: topic`` plant (:func:`passcoord_ros.nodes.plant_node.main`)."""
    return run("plant_node")


def bag_node() -> int:
    """``bag_node``: the recorder (:func:`passcoord_ros.nodes.bag_node.main`)."""
    return run("bag_node")


def foxglove_node() -> int:
    """``foxglove_node``: the Foxglove bridge (:func:`passcoord_ros.nodes.foxglove_node.main`)."""
    return run("foxglove_node")
