"""The hot path: the agents of one process take their coupling data themselves.

An executor rebuilds its wait set from every entity of every node (with QoS
event handlers, 150 and more for 16 agents) and turns each sample into a
Python message object. :class:`CouplingLoop` waits on the coupling
subscriptions and their liveliness events only and takes the serialized bytes
(``WaitSet`` and ``take_message`` are what ``rclpy.wait_for_message`` uses);
the executor serves the rest (timers, status, parameters) between waits.
Lockstep wakes when a sample arrives; realtime (:func:`spin` with paced agents)
sleeps to the next step of the run's grid and takes what arrived meanwhile:
one wake-up per step.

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
from rclpy.event_handler import EventHandler, QoSSubscriptionEventType
from rclpy.executors import ShutdownException, TimeoutException
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription
from std_msgs.msg import Float64MultiArray

from ..compat import event_handle, ready_callbacks, wait_set

#: The subscription events the loop takes in its own wait set (with the samples they concern).
LIVELINESS_CHANGED = QoSSubscriptionEventType.RCL_SUBSCRIPTION_LIVELINESS_CHANGED
MESSAGE_LOST = QoSSubscriptionEventType.RCL_SUBSCRIPTION_MESSAGE_LOST
LOOP_EVENTS = (LIVELINESS_CHANGED, MESSAGE_LOST)
#: The executor gets a turn this often while the agents step (diagnostics, status,
#: liveliness: none needs more), and more often before they start (the barrier).
SERVICE_PERIOD_S = 0.5
START_SERVICE_PERIOD_S = 0.01
#: Realtime: a late agent takes at most this many missed steps in a row before it looks at its inputs.
MAX_BURST = 8
#: A wait may end this much before its deadline (timer rounding): the step is taken then, not after
#: one more wake-up.
EARLY_S = 5e-5
#: Realtime: the subscriptions' liveliness and message-lost events are taken this often (leases are 1 s).
EVENT_POLL_S = 0.01
#: Lost neighbours and stalls are looked for this often (their timeouts are seconds).
HOUSEKEEPING_PERIOD_S = 0.01


class CouplingReceiver(Protocol):
    """What the loop needs of a node whose subscriptions it serves (an agent node, the recorder)."""

    subs: dict[int, Subscription]
    done: bool
    failure: str | None
    entities_version: int

    def on_coupling(self, j: int, msg: bytes) -> None:
        """Take one serialized message of input j."""


def _is_loop_event(entity) -> bool:
    """A subscription's liveliness or message-lost handler (the rare QoS-mismatch events stay with the executor)."""
    return isinstance(entity, EventHandler) and entity.event_type in LOOP_EVENTS


class SelfServed(CallbackGroup):
    """Subscriptions in this group, and their QoS event handlers, are served by :class:`CouplingLoop`.

    Their liveliness events must be taken in the same wait set as their samples: with an
    event pending, Fast DDS wakes every wait on the subscription (measured: the raw floor
    with one untaken liveliness event per reader spins through millions of empty waits),
    so an executor that takes events now and then still leaves several empty wake-ups per step.
    """

    def can_execute(self, entity) -> bool:
        """Whether the executor may run ``entity``: not the loop's subscriptions or their events."""
        return not (isinstance(entity, Subscription) or _is_loop_event(entity))

    def beginning_execution(self, entity) -> bool:
        """The executor is about to run ``entity``: allowed as :meth:`can_execute` says."""
        return self.can_execute(entity)

    def ending_execution(self, entity) -> None:
        """Nothing to release."""


class LocalBus:
    """Coupling samples between agents of one process, queued so delivery never recurses."""

    def __init__(self, local_ids) -> None:
        self.local = frozenset(local_ids)
        self._readers: dict[int, list[CouplingReceiver]] = {}
        self._queue: deque[tuple[CouplingReceiver, int, bytes]] = deque()

    def subscribe(self, source: int, node: CouplingReceiver) -> None:
        """Hand ``source``'s samples to ``node`` too."""
        self._readers.setdefault(source, []).append(node)

    def publish(self, source: int, data: bytes) -> None:
        """Queue ``source``'s serialized sample for its readers in the process."""
        for node in self._readers.get(source, ()):
            self._queue.append((node, source, data))

    def drain(self) -> int:
        """Deliver everything queued (and what delivery queues meanwhile); the number delivered."""
        n = 0
        while self._queue:
            node, source, data = self._queue.popleft()
            if not (node.done or node.failure):
                node.on_coupling(source, data)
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
        self._events: list = []
        self._raw_events: list | None = None     # the events' rcl handles (None: through their handlers)
        self._entries: list = []
        self._clock_ws = self._events_ws = None
        self._next_events = 0.0
        self.wakeups = self.empty_wakeups = 0     # waits that returned, and those with no sample ready
        self._routes: dict[int, tuple[Subscription, CouplingReceiver, int]] = {}

    def _refresh(self) -> None:
        key = [(n.entities_version, n.done or n.failure) for n in self.nodes]
        if key == self._key:
            return
        self._key = key
        entries = [(sub, n, j) for n in self.nodes if not (n.done or n.failure) for j, sub in n.subs.items()]
        self._events = [h for sub, _, _ in entries for h in sub.event_handlers if _is_loop_event(h)]
        raw = [event_handle(h) for h in self._events]
        self._raw_events = None if None in raw else raw
        self._ws = wait_set(len(entries), 1, len(self._events), self.context)
        self._clock_ws = wait_set(0, 1, 0, self.context)
        self._events_ws = wait_set(0, 0, len(self._events), self.context)
        self._entries = entries
        self._subs = [sub.handle for sub, _, _ in entries]
        self._routes = {sub.handle.pointer: (sub, n, j) for sub, n, j in entries}

    def run_once(self, timeout_s: float, on_samples: bool = True) -> int:
        """Wait up to ``timeout_s`` for coupling data and hand all of it over; samples taken.

        ``on_samples=False`` (realtime): wait out ``timeout_s`` (the next step's time) without
        waking for samples, then take whatever arrived: one wake-up per step, not one per sample.
        """
        taken = self.bus.drain() if self.bus else 0
        self._refresh()
        if not on_samples:
            return self._run_on_clock(timeout_s)
        ws = self._ws
        ws.clear_entities()
        add = ws.add_subscription
        for handle in self._subs:
            add(handle)
        ws.add_guard_condition(self._sigint.handle)
        marks = self._add_events(ws)
        ws.wait(0 if taken else int(timeout_s * 1e9))
        self._take_events(ws, marks)
        ready = ws.get_ready_entities("subscription")
        self.wakeups += 1
        if not ready:
            self.empty_wakeups += 1
        bus = self.bus
        for ptr in ready:
            sub, node, j = self._routes[ptr]
            take, on_coupling = sub.handle.take_message, node.on_coupling
            while (got := take(Float64MultiArray, True)) is not None:
                taken += 1
                on_coupling(j, got[0])
                if bus:
                    bus.drain()
        return taken

    def _add_events(self, ws) -> list[int] | None:
        """Put the loop's event handlers in ``ws``: their rcl handles directly (their indices), else each one."""
        if self._raw_events is not None:
            add = ws.add_event
            return [add(r) for r in self._raw_events]
        for handler in self._events:
            handler.add_to_wait_set(ws)
        return None

    def _take_events(self, ws, marks: list[int] | None) -> None:
        """Take and hand over the ready events (``marks``: their indices from :meth:`_add_events`)."""
        if marks is None:
            for handler in self._events:
                if handler.is_ready(ws):
                    data = handler.take_data()
                    if data:
                        handler.callback(data)
            return
        is_ready = ws.is_ready
        for i, handler, raw in zip(marks, self._events, self._raw_events):
            if is_ready("event", i):
                with raw:
                    data = raw.take_event()
                if data:
                    handler.callback(data)

    def _run_on_clock(self, timeout_s: float) -> int:
        """Sleep to the step on the signal guard alone, then take the samples (and now and then the events).

        The subscriptions' events stay out of this wait: with them in it, rmw_fastrtps woke it
        at every sample's arrival with nothing ready (measured at 100 Hz: 2.4 wake-ups per step,
        each ~200 us of CPU on this VM, instead of 1); they are taken without waiting every
        :data:`EVENT_POLL_S` instead.
        """
        ws = self._clock_ws
        ws.clear_entities()
        ws.add_guard_condition(self._sigint.handle)
        ws.wait(int(timeout_s * 1e9))
        self.wakeups += 1
        now = time.monotonic()
        if self._events and now >= self._next_events:
            self._next_events = now + EVENT_POLL_S
            ws = self._events_ws
            ws.clear_entities()
            marks = self._add_events(ws)
            ws.wait(0)
            self._take_events(ws, marks)
        taken = 0
        for sub, node, j in self._entries:
            while (got := sub.handle.take_message(Float64MultiArray, True)) is not None:
                taken += 1
                node.on_coupling(j, got[0])
        if not taken:
            self.empty_wakeups += 1
        return taken

    def close(self) -> None:
        """Release the loop's guard condition."""
        self._sigint.destroy()


def serve_ready(executor) -> None:
    """Run the executor's callbacks that are ready now, from one wait set, without waiting.

    ``spin_once`` would build the wait set (every entity of every node) once more
    only to find nothing; the executor's own generator yields what one build found.
    """
    try:
        for handler, _, _ in ready_callbacks(executor, timeout_sec=0.0):
            handler()
            exc = handler.exception()
            if exc is not None:
                raise exc
    except (TimeoutException, ShutdownException):
        return


def tick_due(agents, now: float, bus: LocalBus | None = None) -> None:
    """Realtime: step every agent whose step is due (its ``tick_paced``), and catch up on late ones.

    The agents of a run share one grid (step k at start time + k period), so a late agent
    takes its missed steps back to back (at most :data:`MAX_BURST` per call, then the loop
    takes in new samples) instead of falling behind its neighbours for the rest of the run.
    Late agents of one process catch up a step each in turn, the in-process queue delivered
    between turns: one agent's eight steps in a row had its process neighbours use values up
    to 7 steps old (measured, 4 agents in one process at 1 kHz).
    """
    for _ in range(MAX_BURST):
        due = [n for n in agents if n.started and not (n.done or n.failure) and n.next_tick <= now + EARLY_S]
        if not due:
            return
        for n in due:
            n.tick_paced()
        if bus is not None:
            bus.drain()


def _wait_for(nodes, group, paced: bool, period: float) -> float:
    """How long the loop may wait now: not at all while the batch has more, at most to the next tick."""
    timeout = 0.0 if group is not None and group.more else period
    if paced:
        due = [n.next_tick for n in nodes if n.started and not (n.done or n.failure)]
        if due:
            timeout = min(timeout, max(0.0, min(due) - time.monotonic()))
    return timeout


def spin(nodes, executor, loop: CouplingLoop | None, group=None) -> None:
    """Run the agents ``nodes`` (runtimes) until every one is done or failed; housekeeping between rounds.

    ``group`` (a :class:`~passcoord_ros.agent.group.GroupStepper`) steps in slices: while it has
    more to do without waiting for anyone, the loop only polls.
    """
    next_service = next_housekeeping = 0.0
    running = False
    paced = loop is not None and not nodes[0].lockstep
    while rclpy.ok() and not all(n.done or n.failure for n in nodes):
        if loop is None:
            executor.spin_once(timeout_sec=0.05)
        else:
            running = running or all(n.started for n in nodes)   # once started, always
            period = SERVICE_PERIOD_S if running else START_SERVICE_PERIOD_S
            loop.run_once(_wait_for(nodes, group, paced, period), on_samples=not (paced and running))
            if group is not None and group.more:
                group.advance()
            now = time.monotonic()
            if paced:
                tick_due(nodes, now, loop.bus)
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
