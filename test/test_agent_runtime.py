"""The agent runtime without ROS: agents wired in memory through fake ports, against ``simulate``.

Every test here runs with rclpy (and the ROS message packages) unimportable: a fixture
blocks them for each test, and one test runs this whole file in a fresh interpreter where
they were never importable. Time is a fake clock, so losses and stalls are exact.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from passcoord_ros.agent import PLANT, AgentOptions, AgentRuntime, Matching
from passcoord_ros.agent.bundle import BundleRouter
from passcoord_ros.agent.constants import IDLE_PUBLISH_EVERY, LOST_WARN_AFTER_S
from passcoord_ros.agent.process import Wiring, plan_process
from passcoord_ros.agent.reload import ScenarioWatcher, Update, load_in_child
from passcoord_ros.agent.start import START, START_MARGIN_S, WAIT, StartGate, start_verdict
from passcoord_ros.wire.codec import encode_coupling_raw, encode_status
from passcoord_ros.core.errors import UsageError
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate
from passcoord_ros.agent.group import GroupStepper
from passcoord_ros.protocol import LOST_GRACE_S, Cause, Sample

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
ROS = ("rclpy", "std_msgs", "diagnostic_msgs", "rosidl_runtime_py", "rcl_interfaces")
RUN = 4242


@pytest.fixture(autouse=True)
def no_rclpy(monkeypatch):
    """Make every ROS package unimportable while a test runs (what is already loaded stays, unused)."""
    for name in ROS:
        monkeypatch.setitem(sys.modules, name, None)
    yield


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def monotonic(self) -> float:
        return self.t

    def wall(self) -> float:
        return 1.7e9 + self.t

    def wall_ns(self) -> int:
        return int(self.wall() * 1e9)

    def cpu(self) -> float:
        return self.t


class FakePort:
    """One agent's port: samples go into the network's queue, everything else is kept for the test."""

    def __init__(self, net: "Net", agent: int) -> None:
        self.net, self.agent = net, agent
        self.rows: list[list[float]] = []
        self.logs: list[tuple[str, str]] = []
        self.statuses: list[str] = []
        self.finals: list = []
        self.telemetry: list[tuple] = []
        self.failures: list = []
        self.published: list[int] = []
        self.followed: list[int] = []

    def publish(self, sample: Sample, network: bool) -> None:
        self.published.append(sample.step)
        if network:
            for j in self.net.readers[self.agent]:
                self.net.queue.append((j, self.agent, encode_coupling_raw(*sample)))

    def write_row(self, line: str) -> None:
        self.rows.append([float(v) for v in line.split(",")])

    def send_telemetry(self, values) -> None:
        self.telemetry.append(values)

    def send_status(self, text: str, final=None) -> None:
        self.statuses.append(text)
        self.finals.append(final)
        self.net.status(self.agent, text)

    def send_input(self, step, t, u) -> None:
        raise AssertionError("no external plant here")

    def report_failure(self, failure) -> None:
        self.failures.append(failure)

    def log(self, level: str, text: str) -> None:
        self.logs.append((level, text))

    def matching(self) -> Matching:
        rt = self.net.rts[self.agent]
        remote = [j for j in rt.nbrs if j not in rt.batched]
        return Matching({j: int(j in self.net.alive) for j in remote},
                        sum(1 for j in self.net.readers[self.agent] + list(rt.bundled) if j in self.net.alive))

    def reader_count(self) -> int:
        return 0

    def follow(self, j: int) -> None:
        self.followed.append(j)

    def unfollow(self, j: int) -> None:
        self.followed.append(-j)

    def ended(self) -> None:
        pass


class FakeBundle:
    """A process's bundle publisher: each step's rows go to every process that reads them."""

    def __init__(self, net: "Net", router: BundleRouter) -> None:
        self.net, self.router = net, router

    def send(self, k: int, t: float, lam, z) -> None:
        samples = self.router.samples(k, t, lam, z)
        for other in self.net.routers:
            if self.router.plan.first in other.plan.sources:
                self.net.queue.append((other, self.router.plan.first, samples))


class Net:
    """The scenario's agents, each a runtime with a fake port; ``groups`` are processes (the rest one each).

    Each process is wired as :func:`~passcoord_ros.agent.process.plan_process` says (a group of
    several steps as one batch); ``bundles``: the batches send each other one bundle per step
    (:mod:`passcoord_ros.agent.bundle`).
    """

    def __init__(self, scn, groups: tuple[tuple[int, ...], ...] = (), clock: FakeClock | None = None,
                 bundles: bool = False, **options) -> None:
        self.scn, self.clock = scn, clock or FakeClock()
        self.queue: deque = deque()
        self.alive = set(scn.ids)
        layout = tuple(g for g in groups if len(g) > 1) if bundles else ()    # as spawn lists them
        opts = AgentOptions(run_id=RUN, self_served=bool(groups), bundle_layout=layout if len(layout) > 1 else (),
                            **options)
        grouped = {i for g in groups for i in g}
        self.ports = {i: FakePort(self, i) for i in scn.ids}
        self.readers: dict[int, list[int]] = {}     # who reads i through the middleware
        self.rts: dict[int, AgentRuntime] = {}
        self.routers: list[BundleRouter] = []
        self.groups: list[GroupStepper] = []
        for ids in list(groups) + [(i,) for i in scn.ids if i not in grouped]:
            self._process(plan_process(scn, ids, opts), opts)
        self.rts = {i: self.rts[i] for i in scn.ids}

    def _process(self, plan, opts: AgentOptions) -> None:
        """The runtimes of one process, wired as its ``plan`` says, and its batch and bundles."""
        scn = self.scn
        for i in plan.ids:
            nbrs = [j for j, _ in scn.agent(i).neighbours]
            wiring = plan.wiring(i, nbrs)
            self.readers[i] = [j for j in nbrs if j not in wiring.local and j not in wiring.bundled]
            self.rts[i] = plan.runtime(scn, i, opts, self.ports[i], recording=True, clock=self.clock, epoch=1000 + i)
        if plan.batched:
            rts = [self.rts[i] for i in plan.ids]
            router = BundleRouter(plan.bundles, rts) if plan.bundles else None
            self.routers += [router] if router else []
            self.groups.append(GroupStepper(rts, FakeBundle(self, router) if router else None))

    def status(self, agent: int, text: str) -> None:
        for j in self.readers[agent]:
            if j in self.rts:
                self.rts[j].on_status(agent, text)

    def start(self) -> None:
        for rt in self.rts.values():
            rt.check_start()

    def drain(self, limit: int = 10 ** 7) -> None:
        while self.queue and limit:
            dest, src, data = self.queue.popleft()
            limit -= 1
            if isinstance(dest, BundleRouter):
                dest.deliver(src, data)
                continue
            rt = self.rts[dest]
            if dest in self.alive and not (rt.done or rt.failure):
                rt.on_coupling(src, data)

    def run(self) -> None:
        self.start()
        self.drain()
        while any(g.more for g in self.groups):     # a batch stopped for its time budget: on, as the loop does
            for g in self.groups:
                if g.more:
                    g.advance()
            self.drain()


def rows_of(port: FakePort) -> np.ndarray:
    """The record rows as an array: step, t, agent, y, lambda, z, u, d, d0_hat, disturbed, compensating."""
    return np.array(port.rows)


def inventory(t_final: float = 3.0):
    return load_scenario(CONFIG / "inventory.yaml").with_t_final(t_final)


def assert_equals_simulate(net: Net) -> None:
    ref = simulate(net.scn)
    for n, i in enumerate(net.scn.ids):
        rows = rows_of(net.ports[i])
        assert np.array_equal(rows[:, 0], np.arange(net.scn.steps + 1))
        assert np.array_equal(rows[:, 3], ref.y[:, n]), i       # y, to the bit
        assert np.array_equal(rows[:, 4], ref.lam[:, n]), i
        assert np.array_equal(rows[:, 5], ref.z[:, n]), i
        assert np.array_equal(net.rts[i].state, ref.states[i][-1]), i
    assert not np.array_equal(ref.states[1][-1], net.scn.initial[1])    # and it moved


# -- one process's wiring ----------------------------------------------------------------------

def test_a_process_plan_batches_lockstep_agents_else_shares_a_bus_and_bundles_only_batches(tmp_path):
    scn = inventory()
    plan = plan_process(scn, [1, 2, 3], AgentOptions(self_served=True))
    assert plan.batched and plan.batch == {1, 2, 3} and not plan.bus and plan.bundles is None and plan.gate is None
    assert plan.wiring(3, [1, 2, 4]) == Wiring(frozenset({1, 2, 3}), frozenset({1, 2, 3}), frozenset())
    for opts in (AgentOptions(self_served=True, batch=False), AgentOptions(self_served=True, delay_steps=2)):
        one_by_one = plan_process(scn, [1, 2], opts)
        assert not one_by_one.batched and one_by_one.bus == {1, 2}
        assert one_by_one.wiring(1, [2, 3]) == Wiring(frozenset({1, 2}), frozenset(), frozenset())
    for plan in (plan_process(scn, [1], AgentOptions(self_served=True)),      # alone
                 plan_process(scn, [1, 2], AgentOptions()),                    # an executor takes the samples
                 plan_process(scn, [1, 2], AgentOptions(self_served=True, intra_process=False, batch=False))):
        assert not plan.batched and not plan.bus and plan.wiring(1, [2, 3]).local == frozenset()
    layout = ((1, 2), (3, 4))
    bundled = plan_process(scn, [1, 2], AgentOptions(self_served=True, bundle_layout=layout))
    assert bundled.batched and bundled.bundles.first == 1 and bundled.wiring(1, [2, 3]).bundled == {3}
    with pytest.raises(UsageError, match=r"agents \[1, 2\]\), whose agents do not step as one batch .*events"):
        plan_process(scn, [1, 2], AgentOptions(bundle_layout=layout), "events")
    gated = plan_process(scn, [1, 2], AgentOptions(mode="realtime", start_together=True, record_dir=tmp_path))
    assert gated.gate.agents == set(scn.ids) and gated.gate.directory == tmp_path and not gated.batched
    assert plan_process(scn, [1], AgentOptions(start_together=True, record_dir=tmp_path)).gate is None  # lockstep


def test_a_process_s_options_name_its_agents_and_an_agent_s_own_values_keep_the_process_s_mode(tmp_path):
    from passcoord_ros.agent.options import agent_options, process_options
    from passcoord_ros.core.errors import PasscoordError
    from passcoord_ros.node_params import AGENT
    scn = inventory()
    given = {p.name: p.default for p in AGENT}
    ids, opts, executor = process_options({**given, "agent_ids": [2, 3], "executor": "events", "batch": False}, scn)
    assert ids == [2, 3] and executor == "events" and not opts.self_served and not opts.batch and opts.intra_process
    assert process_options({**given, "agent_id": 4}, scn)[0] == [4]
    for values, said in (({}, "agent_id (or agent_ids) is required"), ({"agent_ids": [1, 9]}, "9 is not in")):
        with pytest.raises(PasscoordError, match=re.escape(said)):
            process_options({**given, **values}, scn)
    own = agent_options({**given, "telemetry_every": 7}, scn, 3, opts)
    assert own.telemetry_every == 7 and (own.self_served, own.intra_process, own.batch) == (False, True, False)
    with pytest.raises(UsageError, match=r"agent_3 asks for realtime, its process runs lockstep"):
        agent_options({**given, "mode": "realtime"}, scn, 3, opts)


# -- lockstep equals the reference ---------------------------------------------------------------

@pytest.mark.parametrize("name", ["inventory", "chua_consensus"])
def test_a_lockstep_run_in_memory_equals_simulate_to_the_bit(name):
    net = Net(load_scenario(CONFIG / f"{name}.yaml").with_t_final(2.0))
    net.run()
    assert all(rt.done and not rt.failure for rt in net.rts.values())
    assert_equals_simulate(net)
    for i, port in net.ports.items():
        assert port.statuses == ["waiting for neighbours", "running", "done"]
        facts = net.rts[i].facts()
        assert facts.done and facts.steps == net.scn.steps and facts.rejected == {}
        assert port.telemetry[-1][1] == net.scn.steps        # the last step's telemetry is sent
        assert not [t for level, t in port.logs if level in ("warn", "error")]


def test_a_sigterm_inside_a_models_step_stops_the_run_and_is_not_taken_for_the_models_failure(monkeypatch):
    # the signal handler raises Stopped wherever the main thread is: here, in agent 2's step
    from passcoord_ros.core.agent import AgentModel
    from passcoord_ros.core.errors import Stopped
    step = AgentModel.step

    def interrupted(self, t, state, dt, coupling):
        if self.id == 2 and t >= 0.5:
            raise Stopped()
        return step(self, t, state, dt, coupling)

    monkeypatch.setattr(AgentModel, "step", interrupted)
    net = Net(inventory())
    with pytest.raises(Stopped):
        net.run()
    assert not any(rt.failure for rt in net.rts.values())
    assert not net.ports[2].failures and not [t for level, t in net.ports[2].logs if level == "error"]


def test_a_batch_of_runtimes_equals_simulate_and_publishes_only_for_outside_readers():
    scn = inventory()
    net = Net(scn, groups=((1, 2, 3),))     # agent 4 alone; 1-3 step as one batch
    net.run()
    assert all(rt.done for rt in net.rts.values())
    assert_equals_simulate(net)
    # agent 1 is read by nobody outside the batch (its neighbours are 2 and 3): idle publishing only
    assert 4 not in net.readers[1] and net.readers[3] == [4]
    idle = net.ports[1].published
    assert idle == [0] + [k for k in range(1, scn.steps + 1) if k % IDLE_PUBLISH_EVERY == 0 or k == scn.steps]
    assert net.ports[3].published == list(range(scn.steps + 1))


def test_a_large_batch_sends_each_agent_its_samples_rows_and_telemetry_on_exactly_its_own_steps(tmp_path):
    # 150 agents in one process: each step visits only the agents with something to send;
    # what each sends must be what it would send alone, by the closed form of its periods
    from passcoord_ros.bench.scenarios import scale_scenario
    scn = load_scenario(scale_scenario(150, seed=3, path=tmp_path / "n150.yaml", t_final=2.5))
    echoed = 77                                     # someone outside echoes agent 77's topic
    net = Net(scn, groups=(tuple(scn.ids),), record_every=3, telemetry_every=4)
    net.ports[echoed].reader_count = lambda: 1
    net.run()
    assert all(rt.done and not rt.failure for rt in net.rts.values())
    last = scn.steps
    for c, i in enumerate(scn.ids):
        port = net.ports[i]
        idle = [k for k in range(1, last + 1) if (k + c) % IDLE_PUBLISH_EVERY == 0 or k == last]
        if i == echoed:     # its reader is seen at step 0: every step
            assert port.published == list(range(last + 1))
        else:
            assert port.published == [0] + idle, i
        assert [int(r[0]) for r in port.rows] == [k for k in range(last + 1) if k % 3 == 0 or k == last], i
        sent = [int(v[1]) for v in port.telemetry]    # (and once more from the finish)
        assert sent == [k for k in range(last + 1) if k % 4 == 0 or k == last] + [last], i
    ref = simulate(scn)
    assert np.array_equal(np.array([net.rts[i].state for i in scn.ids]), np.array([ref.states[i][-1] for i in scn.ids]))


def test_a_large_batch_looks_only_at_the_agents_whose_rate_limited_telemetry_is_due(tmp_path):
    # 200 agents, telemetry every 2nd step but at most once per period (each agent its own):
    # each sends exactly on the steps the rule gives, and a telemetry step no longer visits all
    from passcoord_ros.bench.scenarios import scale_scenario
    scn = load_scenario(scale_scenario(200, seed=5, path=tmp_path / "n200.yaml", t_final=3.0))
    net = Net(scn, groups=(tuple(scn.ids),), record_every=10 ** 6, telemetry_every=2)
    group = net.groups[0]
    net.clock.monotonic = lambda: 100.0 + 0.01 * group.k          # wall time follows the steps
    periods = {i: 0.05 * (1 + c % 7) for c, i in enumerate(scn.ids)}
    checks = {i: 0 for i in scn.ids}
    for i, rt in net.rts.items():
        cadence = rt.telemetry_cadence
        cadence.period = periods[i]
        cadence.due = (lambda f, i: lambda k: (checks.__setitem__(i, checks[i] + 1), f(k))[1])(cadence.due, i)
    net.run()
    assert all(rt.done and not rt.failure for rt in net.rts.values())
    last = scn.steps
    sends = 0
    for i in scn.ids:
        expected, sent_at = [], 0.0
        for k in range(last + 1):
            now = 100.0 + 0.01 * k
            if k == last or (k % 2 == 0 and now - sent_at >= periods[i]):
                expected.append(k)
                sent_at = now
        assert [int(v[1]) for v in net.ports[i].telemetry] == expected + [last], i
        sends += len(expected)
    # visiting every agent at every 2nd step checks each 150 times (30,000 in all); now an agent is
    # checked when it is due (twice: found, then sent), on its idle turns, and once per telemetry
    # step as the first not yet due
    idle = sum(1 for c in range(len(scn.ids)) for k in range(1, last + 1) if (k + c) % IDLE_PUBLISH_EVERY == 0)
    assert sum(checks.values()) <= 2 * sends + idle + last // 2 + 2 * len(scn.ids)


@pytest.mark.parametrize("groups", [((1, 2), (3, 4)), ((1, 3), (2, 4)), ((1, 2, 3), (4,))])
def test_batches_that_send_each_other_bundles_equal_simulate_with_one_message_per_process_and_step(groups):
    scn = inventory()
    net = Net(scn, groups=groups, bundles=True)
    net.run()
    assert all(rt.done and not rt.failure for rt in net.rts.values())
    assert_equals_simulate(net)
    batched = [g for g in groups if len(g) > 1]
    assert [r.sent for r in net.routers] == [scn.steps + 1] * (len(batched) if len(batched) > 1 else 0)
    for g in groups:
        for c, i in enumerate(g):
            rt = net.rts[i]
            if rt.bundled and not net.readers[i]:   # every neighbour outside reads it in a bundle: idle turns only
                assert net.ports[i].published == [0] + [k for k in range(1, scn.steps + 1)
                                                        if (k + c) % IDLE_PUBLISH_EVERY == 0 or k == scn.steps]
            elif net.readers[i]:                    # a neighbour reads its own topic: every step
                assert net.ports[i].published == list(range(scn.steps + 1))


def test_hostile_samples_are_counted_once_per_reason_and_change_nothing():
    net = Net(inventory())
    net.start()
    hostile = [(2, 1, (1.0, RUN, 1001.0, 1.0, 0.01, math.nan, 0.0)),        # nonfinite
               (2, 1, (3.0, RUN, 1001.0, 1.0, 0.01, 0.5, 0.0)),             # another sender
               (2, 1, (1.0, RUN + 1, 1001.0, 1.0, 0.01, 0.5, 0.0)),         # another run
               (2, 1, (1.0, RUN + 1, 1001.0, 2.0, 0.01, 0.5, 0.0)),
               (2, 1, (1.0, RUN, 1001.0, 1.0, 0.01, 1e12, 0.0))]            # absurd magnitude
    for _ in range(3):
        net.queue.extendleft(reversed([(dest, src, encode_coupling_raw(*values)) for dest, src, values in hostile]))
        net.drain(limit=len(hostile) + 4)
    net.drain()
    assert all(rt.done for rt in net.rts.values())
    assert_equals_simulate(net)
    rejected = net.rts[2].facts().rejected
    assert rejected == {"nonfinite": 3, "sender": 3, "run": 6, "magnitude": 3}
    refused = [t for level, t in net.ports[2].logs if t.startswith("refused a sample")]
    assert len(refused) == 4                                     # one line per reason, not per sample
    assert [t for level, t in net.ports[2].logs if level == "warn"] == [
        f"another run (run id {RUN + 1}) of this run is active; its samples are refused (counted as run)"]
    assert net.rts[2].facts().other_runs == [RUN + 1]


# -- faults --------------------------------------------------------------------------------------

def test_a_lost_neighbour_is_warned_of_then_fails_the_run_naming_it():
    net = Net(inventory())
    net.start()
    net.drain(limit=200)                        # under way, not done
    rt2 = net.rts[2]
    assert rt2.started and not rt2.done
    net.alive.discard(3)                        # agent 3 is killed: its writer's liveliness lapses
    for j in (2, 4):
        net.rts[j].on_liveliness(3, 0, -1)
    net.queue.clear()
    net.clock.t += LOST_WARN_AFTER_S
    rt2.housekeeping()
    assert ("warn", "neighbour 3 lost (no liveliness within the lease)") in net.ports[2].logs
    assert rt2.failure is None
    net.clock.t += LOST_GRACE_S - LOST_WARN_AFTER_S
    rt2.housekeeping()
    assert rt2.fault.cause is Cause.LOST and rt2.fault.culprit == 3
    assert rt2.failure == f"agent 3 lost: liveliness lease expired at step {rt2.k}"
    assert net.ports[2].statuses[-1] == "failed: " + rt2.failure
    assert rt2.facts().cause == "lost" and rt2.facts().culprit == 3
    assert [t for level, t in net.ports[2].logs if "lost" in t and level == "warn"] == [
        "neighbour 3 lost (no liveliness within the lease)"]     # said once


def test_a_neighbour_that_ended_cleanly_is_never_called_lost():
    """A neighbour that said done, then went (its process exits): no warning, no failure."""
    net = Net(inventory())
    net.run()
    for rt in net.rts.values():
        rt.done = False                          # still running here: look at what the rule says
        for j in rt.nbrs:
            rt.on_liveliness(j, 0, -1)
    net.clock.t += 10 * LOST_GRACE_S
    for rt in net.rts.values():
        rt.notices.lost(net.clock.t, rt.ended_cleanly)
        assert all(rt.ended_cleanly(j) for j in rt.nbrs)
    assert not [t for p in net.ports.values() for _, t in p.logs if "lost" in t]


def test_a_diverging_agent_fails_naming_what_simulate_names(tmp_path):
    import yaml
    raw = yaml.safe_load((CONFIG / "nonminimum_phase.yaml").read_text())
    raw["agents"][2]["initial"] = {"x": [0.0, 1000.0, 0.0]}     # cubic zero dynamics far out
    path = tmp_path / "nonminimum_phase.yaml"
    graph = raw["graph"]
    if isinstance(graph, str):
        raw["graph"] = {"edges": yaml.safe_load((CONFIG / graph).read_text())["edges"]}
    path.write_text(yaml.safe_dump(raw))
    scn = load_scenario(path).with_t_final(1.0)
    ref = simulate(scn).diverged
    assert ref is not None
    net = Net(scn)
    net.run()
    culprit = net.rts[ref.agent]
    assert culprit.fault.cause is Cause.DIVERGED and culprit.fault.culprit == ref.agent
    assert culprit.failure == f"agent {ref.agent} diverged: at t = {ref.t:g} ({ref.quantity} = {ref.value:g})"
    assert culprit.k == ref.step


def test_a_neighbour_that_never_appears_fails_the_start_naming_it():
    net = Net(inventory(), start_timeout=5.0)
    net.alive.discard(4)
    rt = net.rts[3]
    assert not rt.check_start()
    net.clock.t += 5.1
    assert not rt.check_start()
    assert rt.fault.cause is Cause.MISSING and rt.fault.culprit == 4
    assert rt.failure == "agent 4 missing: neighbours [4] did not appear within 5 s"


def test_the_start_rule_waits_for_every_reader_and_names_the_plant():
    m = Matching({2: 1, 3: 1}, readers=2)
    assert start_verdict(m, 0, True, 0.0, 1.0, 1, [2, 3]) == START
    assert start_verdict(m, 1, True, 0.0, 1.0, 1, [2, 3]) == WAIT            # the recorder is not there yet
    assert start_verdict(m, 0, False, 0.0, 1.0, 1, [2, 3]) == WAIT           # a join without the steps
    plant = start_verdict(Matching({2: 1, PLANT: 0}, 1, 1), 0, True, 2.0, 1.0, 1, [2])
    assert plant.cause is Cause.MISSING and plant.part == "plant" and plant.culprit == 1
    several = start_verdict(Matching({2: 0, 3: 0}, 0), 0, True, 2.0, 1.0, 1, [2, 3])
    assert several.culprit is None and "neighbours [2, 3]" in several.detail


def test_the_start_waits_for_the_monitors_and_the_recorders_reader_of_the_telemetry():
    """A short run must not end before the verdict's reader hears it: two watchers, two readers."""
    one = Matching({2: 1}, readers=1, telemetry_readers=1)
    assert start_verdict(one, 0, True, 0.0, 1.0, 1, [2], telemetry_readers=2) == WAIT
    assert start_verdict(one._replace(telemetry_readers=2), 0, True, 0.0, 1.0, 1, [2], telemetry_readers=2) == START
    assert start_verdict(one._replace(telemetry_readers=None), 0, True, 0.0, 1.0, 1, [2], telemetry_readers=2) == START
    unread = start_verdict(Matching({2: 1, 3: 1}, readers=2, telemetry_readers=2), 1, True, 2.0, 1.0, 1, [2, 3],
                           telemetry_readers=2)   # a neighbour or the recorder never subscribed: said, not "[2, 3]"
    assert unread.headline() == ("missing: agent 1's coupling topic had 2 of 3 readers (its neighbours, a recorder) "
                                 "within 1 s")
    late = start_verdict(one, 0, True, 2.0, 1.0, 1, [2], telemetry_readers=2)
    assert late.cause is Cause.MISSING and late.culprit is None
    assert late.headline() == "missing: the monitor or the recorder: agent 1's telemetry had 1 of 2 readers within 1 s"


def test_realtime_neighbours_discovered_one_by_one_start_the_hub_after_the_first_has_ended():
    """A hub starts when each neighbour was matched or heard from, not all at one moment.

    Discovery as logged on a loaded CI runner: the hub sees its neighbours 0.3, 2.4 and 3.7 s
    after it starts; neighbour 1 saw the hub at once, ran its 3 s and ended before the hub saw 4
    (3 and 4 saw each other at 1.4 s). The hub used to wait and fail as `missing`.
    """
    net = Net(inventory(3.0), mode="realtime", speed=1.0, start_timeout=30.0)
    hub = net.rts[2]
    seen: set[int] = set()
    net.ports[2].matching = lambda: Matching({j: int(j in seen and j in net.alive) for j in hub.nbrs},
                                             sum(1 for j in hub.nbrs if j in seen and j in net.alive))
    receive = hub.on_coupling
    hub.on_coupling = lambda j, data, delayed=False: receive(j, data, delayed) if j in seen else None
    discovered, t0 = {0.3: 1, 2.4: 3, 3.7: 4}, net.clock.t
    for _ in range(1200):
        now = round(net.clock.t - t0, 2)
        if now in discovered:
            seen.add(discovered[now])
        for i, rt in net.rts.items():
            if i in net.alive and not rt.started and not rt.failure and (i < 3 or now >= 1.4):
                rt.check_start()
            if rt.started and not rt.done:
                rt.tick()
            if rt.done and i != 2:
                net.alive.discard(i)        # the neighbour ends and goes
        net.drain()
        net.clock.t += 0.01
    assert 1 not in net.alive and net.rts[1].done                 # 1 ended before the hub saw 4
    assert hub.failure is None and hub.started and hub.done and hub.k == hub.n_steps
    assert 3.7 <= hub.t_start - t0 < 4.0


def test_the_start_rule_counts_a_heard_realtime_neighbour_as_present():
    gone = Matching({2: 0, 3: 1, 4: 1}, readers=2)        # 2 ran, was heard, and went
    assert start_verdict(gone, 0, True, 1.0, 30.0, 1, [2, 3, 4], heard={2}) == START
    assert start_verdict(gone, 0, True, 1.0, 30.0, 1, [2, 3, 4]) == WAIT           # never heard: wait
    assert start_verdict(Matching({2: 1, 3: 1}, readers=1), 0, True, 1.0, 30.0, 1, [2, 3], heard={2}) == WAIT


def test_injected_loss_is_counted_and_a_lockstep_run_then_waits_and_stalls():
    # (never heard from: a neighbour may be at its start barrier as long as the start timeout, here as short)
    net = Net(inventory(), drop_probability=1.0, stall_timeout=3.0, start_timeout=3.0)
    net.run()
    assert all(rt.k == 0 for rt in net.rts.values())        # every sample dropped: nobody can step
    assert all(rt.injected.lost == len(rt.nbrs) for rt in net.rts.values())   # every step-0 sample, counted
    net.clock.t += 3.1
    net.rts[1].housekeeping()
    assert net.rts[1].fault.cause is Cause.STALLED


# -- realtime: ticks, leave, reloads off the stepping thread ----------------------------------

def realtime(t_final: float = 2.0, **options) -> Net:
    net = Net(inventory(t_final), mode="realtime", speed=1.0, **options)
    net.start()
    return net


def test_a_neighbours_status_is_taken_only_when_its_own_of_this_run_and_signed():
    """The runtime reads a status message's data itself (the codec is ROS-free); what it refuses is counted."""
    key = b"k" * 32
    net = Net(inventory(), key=key)
    rt = net.rts[2]
    for data in (encode_status("done", 1, RUN + 1, 5, key),     # another run
                 encode_status("done", 3, RUN, 5, key),         # another sender
                 encode_status("done", 1, RUN, 5),              # unsigned
                 "x" * 600):                                    # oversized
        rt.on_status_data(1, data)
    assert rt.nb.links[1].status != "done"
    assert rt.facts().rejected == {"status_run": 1, "status_sender": 1, "status_auth": 1, "status_oversized": 1}
    rt.on_status_data(1, encode_status("done", 1, RUN, 5, key))
    assert rt.nb.links[1].status == "done" and rt.ended_cleanly(1)


def test_realtime_agents_step_on_their_ticks_and_leave_when_told():
    net = realtime(leave_at=0.5)
    for _ in range(80):
        for rt in net.rts.values():
            if not rt.done:
                rt.tick()
        net.drain()
        net.clock.t += 0.01
    for i, rt in net.rts.items():
        assert rt.done and rt.left and rt.k == 50
        assert net.ports[i].statuses[-1] == "leaving"
        assert rt.facts().max_age_steps <= 1 and rt.facts().left
        facts = rt.facts()       # every realtime step's oldest value counted once, in its age's bin
        oldest = max(a for a, c in enumerate(facts.age_counts) if c)
        assert sum(facts.age_counts) == 50 and oldest == facts.max_age_steps


class BlockingLoad:
    """A scenario load that takes as long as the test says (a huge file), then gives ``update``."""

    def __init__(self, update: Update) -> None:
        self.update, self.release, self.calls = update, threading.Event(), 0

    def __call__(self, path, agent) -> Update:
        self.calls += 1
        assert self.release.wait(30)
        return self.update


def test_a_slow_reload_never_holds_the_steps_and_is_taken_at_a_step_boundary(tmp_path):
    path = tmp_path / "inventory.yaml"
    path.write_text((CONFIG / "inventory.yaml").read_text())
    net = realtime(t_final=10.0)
    rt = net.rts[1]
    load = BlockingLoad(Update(neighbours=((2, 1.0), (3, 1.0))))
    rt.watch(ScenarioWatcher(path, 1, load=load, poll_s=0.01))
    path.write_text(path.read_text() + "\n# edited\n")
    deadline = 200
    while not load.calls and deadline:
        threading.Event().wait(0.01)
        deadline -= 1
    assert load.calls == 1                       # the load is under way on the worker thread
    for _ in range(100):                         # meanwhile the agent steps on, every tick
        rt.tick()
        rt.housekeeping()
        net.clock.t += 0.01
    assert rt.k == 100 and rt.nbrs == [2]
    load.release.set()
    for _ in range(300):
        rt.housekeeping()
        if rt.nbrs != [2]:
            break
        threading.Event().wait(0.01)
    assert rt.nbrs == [2, 3] and net.ports[1].followed == [3] and 3 in rt.nb.links
    assert ("info", "scenario updated: neighbours [2] -> [2, 3]") in net.ports[1].logs
    rt.close()


def test_a_refused_reload_keeps_the_running_scenario_and_says_why_in_one_line(tmp_path):
    path = tmp_path / "inventory.yaml"
    path.write_text((CONFIG / "inventory.yaml").read_text().replace("dt: 0.01", "dt: -1"))
    update = load_in_child(path, 1)
    assert update.error and "\n" not in update.error and "dt" in update.error
    net = realtime()
    rt = net.rts[1]
    rt.apply_update(update)
    assert rt.nbrs == [2] and net.ports[1].followed == []
    assert net.ports[1].logs[-1] == ("error", "scenario update refused, the running scenario stays: "
                                              + update.error)
    for _ in range(20):                          # and the run goes on with it
        rt.tick()
    assert rt.k == 20 and not rt.failure and rt.model.neighbours == ((2, 1.0),)
    good = load_in_child(CONFIG / "inventory.yaml", 1)
    assert good.neighbours == tuple(load_scenario(CONFIG / "inventory.yaml").agent(1).neighbours)


def test_middleware_losses_are_counted_apart_from_refusals_and_said_once():
    net = realtime()
    net.rts[1].on_lost_messages(2, 7)
    net.rts[1].on_lost_messages(2, 3)
    facts = net.rts[1].facts()
    assert facts.middleware_lost == 10 and facts.rejected == {}
    said = [(level, t) for level, t in net.ports[1].logs if "middleware" in t]
    assert len(said) == 1 and said[0][0] == "debug"        # realtime: superseded samples mean nothing
    assert ("middleware_lost", "10") in net.rts[1].report().values


# -- without rclpy, for real --------------------------------------------------------------------

@pytest.mark.skipif(os.environ.get("PASSCOORD_NO_ROS") == "1", reason="this is that run")
def test_this_file_passes_where_rclpy_was_never_importable():
    blocker = ("import sys\n"
               f"for name in {ROS!r}:\n"
               "    sys.modules[name] = None\n"
               "import pytest\n"
               f"code = pytest.main(['-o', 'addopts=', '-p', 'no:cacheprovider', {str(Path(__file__))!r}])\n"
               "assert all(sys.modules[name] is None for name in %r)\n"
               "sys.exit(code)\n" % (ROS,))
    env = dict(os.environ, PASSCOORD_NO_ROS="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-c", blocker], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    collected = re.search(r"collected (\d+) items", done.stdout)
    assert collected and f" {int(collected[1]) - 1} passed, 1 skipped" in done.stdout, done.stdout[-2000:]


class SlowLogPort(FakePort):
    """A port whose log lines take ``delay`` seconds (the first /rosout line of a loaded process)."""

    delay = 0.3

    def log(self, level: str, text: str) -> None:
        super().log(level, text)
        self.net.clock.t += self.delay


def test_a_late_start_stays_on_the_run_grid_however_long_the_start_takes():
    # step k is due at start_time + k dt / speed for every agent; a start that spent 0.3 s in a
    # log line once put that agent 0.3 s behind the others for the whole run (ages of 60+ steps)
    net = Net(inventory(10.0), mode="realtime", speed=1.0, start_time=1.7e9 + 100.0 - 1.234)
    for i in net.ports:
        net.ports[i] = SlowLogPort(net, i)
        net.rts[i].port = net.ports[i]
    rt, period = net.rts[1], net.scn.dt
    step0 = net.clock.t - 1.234                          # the grid's step 0, in monotonic time
    assert rt.check_start()
    assert rt.k >= math.ceil(1.234 / period)
    assert any("after the run's start time" in text for _, text in net.ports[1].logs)
    assert net.clock.t - step0 > rt.k * period            # the start took longer than the step it joined at
    assert rt.next_tick == pytest.approx(step0 + (rt.k + 1) * period, abs=1e-6)   # wall floats: 0.2 us


# -- realtime: started together (spawn's default on one host) ---------------------------------

def gated(tmp_path, **options) -> Net:
    scn = inventory(10.0)
    return Net(scn, mode="realtime", speed=1.0, start_together=True, record_dir=tmp_path, **options)


def test_agents_started_together_take_step_0_at_one_time_set_by_the_slowest(tmp_path):
    net = gated(tmp_path)
    for _ in range(600):                   # 1, 2 and 3 at their barriers at once, 4 only after 5 s
        for i, rt in net.rts.items():
            if not rt.started and (i != 4 or net.clock.t >= 105.0):
                rt.check_start()
        net.clock.t += 0.01
    rts = list(net.rts.values())
    assert all(rt.started and rt.failure is None and rt.k == 0 for rt in rts)
    step0 = 105.0 + START_MARGIN_S         # 4's mark, plus the margin: the same for all, in monotonic time
    assert [rt.next_tick for rt in rts] == pytest.approx([step0 + net.scn.dt] * 4, abs=1e-5)
    assert all(rt.start_time == rts[0].start_time for rt in rts)
    assert not any("after the run's start time" in text for p in net.ports.values() for _, text in p.logs)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"ready_{i}.json" for i in (1, 2, 3, 4)]


def test_an_agent_that_never_reaches_its_barrier_is_named_by_the_others_after_the_start_timeout(tmp_path):
    net = gated(tmp_path, start_timeout=3.0)
    for _ in range(320):
        for i, rt in net.rts.items():
            if i != 4 and not (rt.started or rt.failure):
                rt.check_start()
        net.clock.t += 0.01
    for i in (1, 2, 3):
        rt = net.rts[i]
        assert not rt.started and rt.fault.cause is Cause.MISSING and rt.fault.culprit == 4
        assert "agents [4] did not reach their start barrier within 3 s" in rt.failure


@pytest.mark.parametrize("mark", [
    b'{"run": 1, "agent": 4, "wall": 1700000000.0}',          # another run's
    b'{"run": 4242, "agent": 3, "wall": 1700000000.0}',       # another agent's, under 4's name
    b'{"run": 4242, "agent": 4, "wall": NaN}',
    b'{"run": 4242, "agent": 4, "wall": true}',
    b'{"run": 4242, "agent": 4, "wall": "soon"}',
    b'[4242, 4]',
    b'{"run": 4242, "agent": 4, "wall": 1700000000.0, "pad": "' + b"x" * 300 + b'"}',   # too long
    b'\xff\xfe',
])
def test_a_gate_opens_on_the_run_s_own_marks_only(tmp_path, mark):
    gate = StartGate(tmp_path, RUN, [1, 4])
    gate.mark(1, 1.7e9)
    (tmp_path / "ready_4.json").write_bytes(mark)
    assert gate.start_time(0.0) is None and gate.missing() == [4]
    gate.mark(4, 1.7e9 + 2.0)                           # a mark is never written over
    assert gate.start_time(0.02) is None and gate.missing() == [4]
    (tmp_path / "ready_4.json").unlink()
    gate.mark(4, 1.7e9 + 2.0)
    assert gate.start_time(0.025) is None               # looked 5 ms ago: not again yet
    assert gate.start_time(0.04) == 1.7e9 + 2.0 + START_MARGIN_S
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ready_1.json", "ready_4.json"]   # no tmp left


def test_a_restarted_agent_keeps_the_run_s_step_0_and_joins_its_grid_late(tmp_path):
    net = gated(tmp_path)
    for _ in range(100):
        for rt in net.rts.values():
            if not rt.started:
                rt.check_start()
        net.clock.t += 0.01
    step0 = net.rts[1].start_time
    mark = (tmp_path / "ready_3.json").read_bytes()
    net.clock.t += 5.0                                     # 3 dies and is restarted (spawn: join) 5 s on
    again = AgentRuntime(net.scn.agent(3), net.scn.initial[3].copy(), net.scn.dt, net.scn.steps,
                         AgentOptions(run_id=RUN, mode="realtime", join=True, record_dir=tmp_path),
                         net.ports[3], clock=net.clock, epoch=5003, gate=StartGate(tmp_path, RUN, net.scn.ids))
    assert again.check_start()
    assert again.start_time == step0 and (tmp_path / "ready_3.json").read_bytes() == mark
    late = net.clock.wall() - step0
    assert again.k == math.ceil(late / net.scn.dt) > 0     # on the grid, where the others are


def test_an_agent_restarted_before_its_first_mark_opens_the_gate_for_the_others(tmp_path):
    net = gated(tmp_path)
    for _ in range(50):                                    # 3 died before its barrier: the others wait
        for i, rt in net.rts.items():
            if i != 3 and not rt.started:
                rt.check_start()
        net.clock.t += 0.01
    assert not any(rt.started for rt in net.rts.values())
    again = AgentRuntime(net.scn.agent(3), net.scn.initial[3].copy(), net.scn.dt, net.scn.steps,
                         AgentOptions(run_id=RUN, mode="realtime", join=True, record_dir=tmp_path),
                         net.ports[3], clock=net.clock, epoch=5003, gate=StartGate(tmp_path, RUN, net.scn.ids))
    net.rts[3] = again
    for _ in range(50):
        for rt in net.rts.values():
            if not rt.started:
                rt.check_start()
        net.clock.t += 0.01
    assert all(rt.started and rt.failure is None and rt.k == 0 for rt in net.rts.values())
    assert len({rt.start_time for rt in net.rts.values()}) == 1


def test_a_large_gate_reads_only_the_marks_that_are_there_and_looks_less_often(tmp_path):
    gate = StartGate(tmp_path, RUN, range(1, 1025))
    gate.mark(7, 1.7e9)
    gate.mark(900, 1.7e9 + 1.0)
    reads = []
    read = gate._read
    gate._read = lambda agent: reads.append(agent) or read(agent)
    assert gate.start_time(0.0) is None
    assert sorted(reads) == [7, 900]                     # not an open per missing agent (1022 failed ones)
    assert len(gate.missing()) == 1022
    assert gate.start_time(0.04) is None and sorted(reads) == [7, 900]   # 1024 agents: every 50 ms
