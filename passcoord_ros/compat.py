"""The one place that uses rclpy's private API, checked against the installed rclpy at import.

The hot path builds its own wait sets (``_rclpy.WaitSet``, as ``rclpy.wait_for_message``
does) and puts its event handlers' rcl handles in them (``EventHandler.__event``, optional),
serves an executor's ready callbacks from one wait set build
(``Executor._wait_for_ready_callbacks``, whose node list :class:`SlicedExecutor` bounds), and
the parameter layer reads which overrides apply to a node (``Node._parameter_overrides``).
None of these is public, so they may change in any rclpy release: they were checked against
:data:`SUPPORTED` (ROS 2 Jazzy), and importing this module with any other rclpy raises
:class:`RclpyMismatch` with one line saying so. The bound is also in ``package.xml``
(``exec_depend rclpy``).
"""
from __future__ import annotations

import importlib.metadata
from typing import Any, Iterable

#: The rclpy releases this package was checked against: at least the first, below the second.
SUPPORTED = ((7, 1), (8, 0))
#: The private names used here, each ``(module or class, attribute)``.
PRIVATE = ("rclpy.impl.implementation_singleton.rclpy_implementation.WaitSet",
           "rclpy.executors.Executor._wait_for_ready_callbacks", "rclpy.node.Node._parameter_overrides",
           "rclpy.event_handler.EventHandler.__event")


class RclpyMismatch(ImportError):
    """The installed rclpy is outside :data:`SUPPORTED`, or lacks a private name used here."""


def _parse(version: str) -> tuple[int, ...]:
    parts = []
    for p in version.split("."):
        digits = "".join(c for c in p if c.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def _provides_rclpy(dist: importlib.metadata.Distribution) -> bool:
    """Whether ``dist`` installs the ``rclpy`` package (its top_level.txt, else its file list, says so)."""
    top = dist.read_text("top_level.txt")
    if top is not None:
        return "rclpy" in top.split()
    return any(f.parts[:1] == ("rclpy",) for f in dist.files or ())


def installed_versions() -> list[str]:
    """Versions of the installed distributions that provide the ``rclpy`` package (highest first).

    The distributions named like it (``rclpy``, ``ros-rclpy``, ``ros-jazzy-rclpy``) are read first:
    reading every distribution's file list (``packages_distributions``) cost each agent and monitor
    process 0.15 to 0.45 s of CPU at start-up. Only when none of them provides it is every one read.
    """
    named = {d.metadata["Name"]: d for d in importlib.metadata.distributions()
             if (d.metadata["Name"] or "").lower().replace("_", "-").endswith("rclpy")}
    found = {importlib.metadata.version(n) for n, d in named.items() if _provides_rclpy(d)}
    if not found:
        names = importlib.metadata.packages_distributions().get("rclpy", [])
        found = {importlib.metadata.version(n) for n in names}
    return sorted(found, key=_parse, reverse=True)


def mismatch(version: str | None, missing: Iterable[str] = ()) -> str | None:
    """Why rclpy ``version`` (None: unknown) with ``missing`` private names cannot be used; None if it can."""
    low, high = SUPPORTED
    span = f">= {'.'.join(map(str, low))}, < {'.'.join(map(str, high))} (ROS 2 Jazzy)"
    if version is not None and not low <= _parse(version)[:2] < high:
        return (f"rclpy {version} is not supported: passcoord_ros needs rclpy {span}; it relies on private "
                f"rclpy API that changes between releases (install the versions in requirements.txt)")
    missing = sorted(missing)
    if missing:
        return (f"rclpy {version or '(unknown version)'} lacks {', '.join(missing)}, private API passcoord_ros "
                f"relies on; it needs rclpy {span}")
    return None


def _check() -> None:
    from rclpy.executors import Executor
    from rclpy.impl.implementation_singleton import rclpy_implementation
    missing = []
    if not hasattr(rclpy_implementation, "WaitSet"):
        missing.append(PRIVATE[0])
    if not hasattr(Executor, "_wait_for_ready_callbacks"):
        missing.append(PRIVATE[1])
    versions = installed_versions()
    why = mismatch(versions[0] if versions else None, missing)
    if why:
        raise RclpyMismatch(why)


_check()

from rclpy.executors import SingleThreadedExecutor  # noqa: E402 - after the check
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy  # noqa: E402

#: :class:`SlicedExecutor` looks at this many of the nodes that only publish per turn, in rotation.
EXECUTOR_SLICE = 64


def wait_set(subscriptions: int, guard_conditions: int, events: int, context) -> Any:
    """A bare rcl wait set with room for these entities (no timers, clients or services)."""
    return _rclpy.WaitSet(subscriptions, guard_conditions, 0, 0, 0, events, context.handle)


def ready_callbacks(executor, timeout_sec: float = 0.0):
    """Iterate the executor's ready callbacks (task, entity, node) found by one wait set build."""
    return executor._wait_for_ready_callbacks(timeout_sec=timeout_sec)


def parameter_overrides(node) -> dict:
    """The ``{name: rclpy.parameter.Parameter}`` overrides that apply to ``node`` (``-p``, params files).

    The dict is the node's own: entries changed in it are what ``declare_parameter`` takes.
    """
    try:
        return node._parameter_overrides
    except AttributeError:
        raise RclpyMismatch(mismatch(None, [PRIVATE[2]])) from None


def event_handle(handler) -> Any | None:
    """The rcl event handle of an rclpy ``EventHandler``, or None (the caller then uses the public methods).

    The hot path adds it to its wait set and takes its event directly: the public
    ``add_to_wait_set``/``is_ready``/``take_data`` cost a Python frame and a lock each, per wake-up.
    """
    return getattr(handler, "_EventHandler__event", None)


def serves_only_publishers(node) -> bool:
    """Whether ``node`` has nothing for an executor but its publishers' QoS event handlers."""
    return not any(True for kind in (node.timers, node.services, node.clients, node.subscriptions, node.guards)
                   for _ in kind)


class SlicedExecutor(SingleThreadedExecutor):
    """A ``SingleThreadedExecutor`` whose turn looks at a bounded number of nodes that only publish.

    Nodes with timers, services, clients or subscriptions are in every wait set; nodes with
    publishers only (their QoS event handlers: an incompatible reader's warning) take turns,
    :data:`EXECUTOR_SLICE` at a time, so a wait does not grow with the agents of the process.
    """

    def __init__(self, slice_size: int = EXECUTOR_SLICE) -> None:
        super().__init__()
        self.slice_size = slice_size
        self._turn = 0

    def pick(self) -> list:
        """The nodes of this turn: the busy ones and the next slice of the others."""
        nodes = self.get_nodes()
        if len(nodes) <= self.slice_size:
            return nodes
        busy, passive = [], []
        for n in nodes:
            (passive if serves_only_publishers(n) else busy).append(n)
        if len(passive) <= self.slice_size:
            return nodes
        start = self._turn % len(passive)
        chunk = (passive + passive)[start:start + self.slice_size]
        self._turn = start + self.slice_size
        return busy + chunk

    def _wait_for_ready_callbacks(self, timeout_sec=None, nodes=None, condition=lambda: False):
        return super()._wait_for_ready_callbacks(timeout_sec, self.pick() if nodes is None else nodes, condition)
