"""Lockstep's hot path: the agents of one process take their coupling data themselves.

An executor rebuilds its wait set from every entity of every node (with QoS
event handlers, 150 and more for 16 agents) and turns each sample into a
Python message object. :class:`CouplingLoop` waits on the coupling
subscriptions only and takes the serialized bytes (``WaitSet`` and
``take_message`` are what ``rclpy.wait_for_message`` uses); the executor
serves the rest (timers, status, liveliness events) between waits.

:class:`LocalBus` hands a coupling sample to neighbours in the same process
directly, as rclcpp's intra-process communication does: the sample is still
published on the agent's topic for everyone else, and it is the same bytes,
so a run is the same to the bit with or without it.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Protocol

import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ShutdownException, TimeoutException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription
from std_msgs.msg import Float64MultiArray

#: The executor gets a turn this often while the agents step (diagnostics, status,
#: liveliness: none needs more), and more often before they start (the barrier).
SERVICE_PERIOD_S = 0.5
START_SERVICE_PERIOD_S = 0.01
#: Lost neighbours and stalls are looked for this often (their timeouts are seconds).
HOUSEKEEPING_PERIOD_S = 0.01


class CouplingReceiver(Protocol):
    """What the loop needs of an agent node."""

    subs: dict[int, Subscription]
    started: bool
    done: bool
    failure: str | None
    entities_version: int

    def _on_coupling(self, j: int, msg: bytes) -> None: ...
    def housekeeping(self) -> None: ...


class SelfServed(CallbackGroup):
    """Subscriptions in this group are taken by :class:`CouplingLoop`, not by an executor.

    Their QoS event handlers (liveliness) share the group and stay with the executor.
    """

    def can_execute(self, entity) -> bool:
        return not isinstance(entity, Subscription)

    def beginning_execution(self, entity) -> bool:
        return self.can_execute(entity)

    def ending_execution(self, entity) -> None:
        pass


class LocalBus:
    """Coupling samples between agents of one process, queued so delivery never recurses."""

    def __init__(self, local_ids) -> None:
        self.local = frozenset(local_ids)
        self._readers: dict[int, list[CouplingReceiver]] = {}
        self._queue: deque[tuple[CouplingReceiver, int, bytes]] = deque()

    def subscribe(self, source: int, node: CouplingReceiver) -> None:
        self._readers.setdefault(source, []).append(node)

    def publish(self, source: int, data: bytes) -> None:
        for node in self._readers.get(source, ()):
            self._queue.append((node, source, data))

    def drain(self) -> int:
        n = 0
        while self._queue:
            node, source, data = self._queue.popleft()
            if not (node.done or node.failure):
                node._on_coupling(source, data)
            n += 1
        return n


class CouplingLoop:
    """One wait set over every coupling subscription of the process."""

    def __init__(self, nodes: list[CouplingReceiver], context, bus: LocalBus | None = None) -> None:
        self.nodes = nodes
        self.context = context
        self.bus = bus
        self._sigint = SignalHandlerGuardCondition(context)
        self._ws = None
        self._key = None
        self._subs: list = []
        self._routes: dict[int, tuple[Subscription, CouplingReceiver, int]] = {}

    def _refresh(self) -> None:
        key = tuple((n.entities_version, bool(n.done or n.failure)) for n in self.nodes)
        if key == self._key:
            return
        self._key = key
        entries = [(sub, n, j) for n in self.nodes if not (n.done or n.failure) for j, sub in n.subs.items()]
        self._ws = _rclpy.WaitSet(len(entries), 1, 0, 0, 0, 0, self.context.handle)
        self._subs = [sub.handle for sub, _, _ in entries]
        self._routes = {sub.handle.pointer: (sub, n, j) for sub, n, j in entries}

    def run_once(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for coupling data and hand all of it over; samples taken."""
        taken = self.bus.drain() if self.bus else 0
        self._refresh()
        ws = self._ws
        ws.clear_entities()
        for handle in self._subs:
            ws.add_subscription(handle)
        ws.add_guard_condition(self._sigint.handle)
        ws.wait(0 if taken else int(timeout_s * 1e9))
        for ptr in ws.get_ready_entities("subscription"):
            sub, node, j = self._routes[ptr]
            while True:
                got = sub.handle.take_message(Float64MultiArray, True)
                if got is None:
                    break
                taken += 1
                node._on_coupling(j, got[0])
                if self.bus:
                    self.bus.drain()
        return taken

    def close(self) -> None:
        self._sigint.destroy()


def serve_ready(executor) -> None:
    """Run the executor's callbacks that are ready now, from one wait set, without waiting.

    ``spin_once`` would build the wait set (every entity of every node) once more
    only to find nothing; the executor's own generator yields what one build found.
    """
    try:
        for handler, _, _ in executor._wait_for_ready_callbacks(timeout_sec=0.0):
            handler()
            exc = handler.exception()
            if exc is not None:
                raise exc
    except (TimeoutException, ShutdownException):
        return


def spin(nodes: list[CouplingReceiver], executor, loop: CouplingLoop | None, group=None) -> None:
    """Run until every agent is done or failed; housekeeping between rounds.

    ``group`` (a :class:`~passcoord_ros.group.GroupStepper`) steps in slices: while it has
    more to do without waiting for anyone, the loop only polls.
    """
    next_service = next_housekeeping = 0.0
    running = False
    while rclpy.ok() and not all(n.done or n.failure for n in nodes):
        if loop is None:
            executor.spin_once(timeout_sec=0.05)
        else:
            running = running or all(n.started for n in nodes)   # once started, always
            period = SERVICE_PERIOD_S if running else START_SERVICE_PERIOD_S
            loop.run_once(0.0 if group is not None and group.more else period)
            if group is not None and group.more:
                group.advance()
            now = time.monotonic()
            if now >= next_service:
                next_service = now + period
                serve_ready(executor)
                if loop.bus:
                    loop.bus.drain()
            if now < next_housekeeping:
                continue
            next_housekeeping = now + HOUSEKEEPING_PERIOD_S
        for n in nodes:
            n.housekeeping()
