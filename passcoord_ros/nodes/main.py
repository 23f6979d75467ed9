"""The one ``main`` of the monitor, plant, recorder and Foxglove nodes: help, init, run, exit code, stop.

Each of those executables answers ``--help`` before rclpy starts (rcl refuses the flag),
sets up Fast DDS (:func:`~passcoord_ros.wire.middleware.configure`: localhost over UDP
alone; its readers' memory bounded unless it must hold what it has not written yet),
initialises rclpy, runs its loop, and maps what ended it onto its exit code: 0 when done
or stopped (Ctrl-C, SIGTERM, the context shut down under a call: a stop, not a crash), 2
for a bad parameter or scenario
(one ``error:`` line), 3 for a failure of its own (one ``error:`` line), and whatever its
loop returns otherwise. Its ``close`` runs whatever ended the run, before rclpy shuts
down, and may change the code (the recorder's incomplete bag).

The agent process (:mod:`.agent_node`) has a stop model of its own (SIGTERM is a failure
of the run, Ctrl-C a kept record, a teardown bounded in time) and its own ``main``.
"""
from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException

from ..core.errors import EXIT_FAILED, EXIT_INVALID, EXIT_OK, PasscoordError
from ..wire.middleware import configure
from .ros_params import answer_help


def node_main(executable: str, args: list[str] | None, run: Callable[[], int],
              close: Callable[[int], int] | None = None, *,
              usage_errors: tuple[type[BaseException], ...] = (PasscoordError,),
              failures: tuple[type[BaseException], ...] = (), bound_memory: bool = True,
              **init_options) -> int:
    """Run one node's executable: ``run()`` between ``rclpy.init`` and its shutdown; the exit code.

    Parameters
    ----------
    executable : str
        The executable's name (its ``--help`` answers for it, before rclpy starts).
    args : list of str or None
        The command line (None: ``sys.argv``), given to ``rclpy.init``.
    run : callable
        The node's life after ``rclpy.init``: builds it, spins it, returns the exit code.
    close : callable, optional
        Called with the code so far whatever ended ``run`` (an exception included), before
        rclpy shuts down; returns the code (it may change it).
    usage_errors : tuple of exception types
        What ``run`` raises for a bad parameter or scenario: one ``error:`` line, exit 2.
    failures : tuple of exception types
        The node's own failures, checked first: one ``error:`` line, exit 3.
    bound_memory : bool
        Bound the readers' memory before ``rclpy.init`` (the recorder must not).
    **init_options
        More arguments of ``rclpy.init`` (the recorder's ``signal_handler_options``).

    Returns
    -------
    int
        The exit code.
    """
    answer_help(executable, args)   # --help, -h, --ros-args --help: before rclpy, which refuses them
    configure(bound_readers=bound_memory)
    rclpy.init(args=args, **init_options)
    code = EXIT_OK
    try:
        code = run()
    except failures as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = EXIT_FAILED
    except usage_errors as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = EXIT_INVALID
    except (KeyboardInterrupt, ExternalShutdownException):
        code = EXIT_OK
    except Exception:  # noqa: BLE001 - SIGTERM/SIGINT shut the context under a call: a stop, not a crash
        if rclpy.ok():
            raise
    finally:
        if close is not None:
            code = close(code)
        rclpy.try_shutdown()
    return code
