"""A process's shared housekeeping: one graph scan for all its agents, one diagnostics round, a bounded teardown.

The scan runs against a fake graph here (what it asks and what it concludes); the teardown
runs in a child interpreter whose middleware teardown is made to hang, with a real agent
process's ``main``.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

from passcoord_ros.agent import AgentRuntime
from passcoord_ros.agent.constants import FOREIGN_CHECK_EVERY, MAX_FOREIGN
from passcoord_ros.agent.housekeeping import GraphScan, Housekeeper

from rosutil import ROOT, fresh_domain, ros_env

NS = "/inv"


class FakeGraph:
    """Nodes and what each publishes; counts the queries."""

    def __init__(self, nodes: dict[tuple[str, str], list[str]]) -> None:
        self.nodes = nodes
        self.extra: list[tuple[str, str]] = []    # listed, but gone when asked
        self.asked: list[tuple[str, str]] = []
        self.listed = 0

    def get_node_names_and_namespaces(self):
        self.listed += 1
        return list(self.nodes) + self.extra

    def get_publisher_names_and_types_by_node(self, name, ns):
        self.asked.append((name, ns))
        if (name, ns) not in self.nodes:
            raise RuntimeError("node not found")
        return [(topic, ["std_msgs/msg/Float64MultiArray"]) for topic in self.nodes[(name, ns)]]


class FakeRuntime(SimpleNamespace):
    """What the scan and the housekeeper read of a runtime; foreign publishers noted by the runtime's own rule."""

    note_foreign = AgentRuntime.note_foreign


def rt(nbrs):
    return FakeRuntime(nbrs=list(nbrs), foreign=set(), done=False, failure=None, batched=frozenset())


def own(i):
    return [f"{NS}/agent_{i}/coupling", f"{NS}/agent_{i}/telemetry", f"{NS}/agent_{i}/status"]


def test_one_sweep_for_the_process_finds_every_foreign_publisher_and_no_own_node():
    graph = FakeGraph({("agent_1", NS): own(1), ("agent_2", NS): own(2),          # this process
                       ("agent_3", NS): own(3),                                    # a neighbour elsewhere
                       ("rogue", "/"): [f"{NS}/agent_2/coupling"],                 # on a neighbour's topic
                       ("agent_3", "/other"): [f"{NS}/agent_1/coupling"],          # named as another agent
                       ("monitor", NS): [f"{NS}/max_error"]})
    a1, a2 = rt([2, 3]), rt([1])
    scan = GraphScan(graph, [a1, a2], NS, [("agent_1", NS), ("agent_2", NS)])
    scan.final()
    assert a1.foreign == {"/rogue"}                      # watches 2 (and 3, whose own node is fine)
    assert a2.foreign == {"/other/agent_3"}              # watches 1
    assert graph.listed == 1 and ("agent_1", NS) not in graph.asked and ("agent_2", NS) not in graph.asked
    assert len(graph.asked) == 4                         # one query per other node, not per agent and neighbour


def test_a_foreign_publisher_on_a_bundle_topic_is_found_for_every_agent_that_reads_through_it():
    from passcoord_ros.agent.bundle import process_bundles
    # processes [1, 2] and [3, 4] on a ring 1-2-3-4-1: this process reads bundle_3 for 2 (its 3) and 1 (its 4)
    nbrs = {1: [2, 4], 2: [1, 3], 3: [2, 4], 4: [3, 1]}
    plan = process_bundles(((1, 2), (3, 4)), (1, 2), nbrs)
    graph = FakeGraph({("agent_3", NS): own(3) + [f"{NS}/bundle_3"],               # the genuine bundle publisher
                       ("agent_4", NS): own(4),
                       ("rogue", "/"): [f"{NS}/bundle_3"]})                        # a second one
    a1, a2 = rt(nbrs[1]), rt(nbrs[2])
    scan = GraphScan(graph, [a1, a2], NS, [("agent_1", NS), ("agent_2", NS)], bundles=plan)
    scan.final()
    assert a1.foreign == a2.foreign == {"/rogue"}
    clean = FakeGraph({("agent_3", NS): own(3) + [f"{NS}/bundle_3"]})
    b1, b2 = rt(nbrs[1]), rt(nbrs[2])
    GraphScan(clean, [b1, b2], NS, [("agent_1", NS), ("agent_2", NS)], bundles=plan).final()
    assert b1.foreign == b2.foreign == set()


def test_a_node_with_the_name_of_one_of_ours_elsewhere_is_still_asked():
    graph = FakeGraph({("agent_1", NS): own(1)})
    graph.extra = [("agent_1", NS)]                      # a second node of that name: listed twice
    scan = GraphScan(graph, [rt([2])], NS, [("agent_1", NS)])
    scan.final()
    assert graph.asked == [("agent_1", NS)]              # one of the two is ours, the other is asked


def test_a_node_gone_between_listing_and_asking_is_skipped():
    graph = FakeGraph({("rogue", "/"): [f"{NS}/agent_2/coupling"]})
    graph.extra = [("ghost", "/")]
    a = rt([2])
    GraphScan(graph, [a], NS, []).final()
    assert a.foreign == {"/rogue"}


def test_each_round_asks_a_bounded_number_of_nodes_and_a_sweep_starts_every_few_rounds():
    nodes = {(f"agent_{i}", NS): own(i) for i in range(1, 101)}
    nodes[("rogue", "/")] = [f"{NS}/agent_2/coupling"]
    graph = FakeGraph(nodes)
    a = rt([2])
    scan = GraphScan(graph, [a], NS, [("agent_1", NS)], per_round=10)
    scan.round()
    assert graph.listed == 1 and len(graph.asked) == 10
    for _ in range(FOREIGN_CHECK_EVERY * 3):
        before = len(graph.asked)
        scan.round()
        assert len(graph.asked) - before <= 10
    assert a.foreign == {"/rogue"}                       # 100 others at 10 a round: found within the sweep
    assert graph.listed >= 2                             # and the next sweep started once this one ended


def test_foreign_publishers_are_bounded_per_agent():
    graph = FakeGraph({(f"rogue_{i}", "/"): [f"{NS}/agent_2/coupling"] for i in range(MAX_FOREIGN + 10)})
    a = rt([2])
    GraphScan(graph, [a], NS, []).final()
    assert len(a.foreign) == MAX_FOREIGN


def test_a_reload_that_changes_the_neighbours_changes_what_the_next_sweep_watches():
    graph = FakeGraph({("rogue", "/"): [f"{NS}/agent_5/coupling"]})
    a = rt([2])
    scan = GraphScan(graph, [a], NS, [])
    scan.final()
    assert a.foreign == set()
    a.nbrs.append(5)
    scan.final()
    assert a.foreign == {"/rogue"}


class FakeTimer:
    def __init__(self, period, callback):
        self.period, self.callback, self.cancelled = period, callback, False

    def cancel(self):
        self.cancelled = True


class FakeHost:
    def __init__(self, graph):
        self.graph, self.timers = graph, []

    def create_timer(self, period, callback):
        self.timers.append(FakeTimer(period, callback))
        return self.timers[-1]

    def get_name(self):
        return "agent_process_1"

    def get_namespace(self):
        return NS

    def __getattr__(self, name):
        return getattr(self.graph, name)


class FakeAgentNode:
    def __init__(self, i, nbrs, starts_after=0):
        self.rt, self.i, self.calls = rt(nbrs), i, starts_after

    def get_name(self):
        return f"agent_{self.i}"

    def get_namespace(self):
        return NS

    def check_start(self):
        self.calls -= 1
        return self.calls < 0


def test_two_timers_for_the_whole_process_and_a_batch_reports_its_end_once():
    graph = FakeGraph({("rogue", "/"): [f"{NS}/agent_1/coupling"]})
    host = FakeHost(graph)
    nodes = [FakeAgentNode(i, [j for j in (1, 2, 3) if j != i], starts_after=i) for i in (1, 2, 3)]
    published = []
    keeper = Housekeeper(host, nodes, lambda ns: published.append([n.i for n in ns]), NS)
    assert len(host.timers) == 2                          # the barrier and the diagnostics round, not 2 per agent
    barrier, diagnostics = host.timers
    for _ in range(3):
        barrier.callback()
    assert not barrier.cancelled
    barrier.callback()
    assert barrier.cancelled                              # every agent passed its barrier
    diagnostics.callback()
    assert published == [[1, 2, 3]]                       # one round: every agent's status
    for n in nodes:
        n.rt.batched = frozenset({1, 2, 3})
    for n in nodes:                                       # a batch finishes its agents one after the other
        n.rt.done = True
        keeper.ended(n)
    assert published == [[1, 2, 3], [1, 2, 3]]           # the end: once, all of them, after a whole sweep
    assert nodes[1].rt.foreign == {"/rogue"} and nodes[2].rt.foreign == {"/rogue"}
    keeper.finish()
    assert len(published) == 2


def test_an_agent_that_ends_alone_shows_its_last_status_at_once():
    host = FakeHost(FakeGraph({}))
    nodes = [FakeAgentNode(1, [2]), FakeAgentNode(2, [1])]
    published = []
    keeper = Housekeeper(host, nodes, lambda ns: published.append([n.i for n in ns]), NS)
    nodes[0].rt.done = True
    keeper.ended(nodes[0])
    assert published == [[1]]
    nodes[1].rt.done = True
    keeper.ended(nodes[1])
    assert published == [[1], [1, 2]]


OVERRUN = textwrap.dedent("""
    import sys, time
    import passcoord_ros.nodes.agent_node as an
    an.TEARDOWN_LIMIT_S = 1.0
    from rclpy.publisher import Publisher
    def hang(self, timeout):
        time.sleep(600)         # acknowledgments that never come: a middleware hang in the teardown
    Publisher.wait_for_all_acked = hang
    sys.exit(an.main(sys.argv[1:]))
""")


def four_agents_in_one_process(script: str, record_dir: Path) -> subprocess.CompletedProcess:
    """The paper's inventory, 50 lockstep steps, its four agents in one agent process run by ``script``."""
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(fresh_domain())    # 1..99: its ports stay below the ephemeral range
    scenario = ROOT / "config" / "inventory.yaml"
    cmd = [sys.executable, "-c", script, "--ros-args", "-p", f"scenario:={scenario}", "-p", "agent_ids:=[1,2,3,4]",
           "-p", "t_final:=0.5", "-p", f"record_dir:={record_dir}", "-p", "mode:=lockstep"]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)


def test_a_teardown_that_overruns_after_every_step_keeps_exit_0_and_the_record(tmp_path):
    """All four agents in one process (no neighbour outside): done, then the wait for acknowledgments hangs.

    Every agent's record and facts are on disk before the process waits on the middleware at all.
    """
    done = four_agents_in_one_process(OVERRUN, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "teardown took longer than 1 s" in done.stderr
    for i in (1, 2, 3, 4):
        facts = json.loads((tmp_path / f"agent_{i}.json").read_text())
        assert facts["done"] and facts["steps"] == 50, facts
        rows = (tmp_path / f"agent_{i}.csv").read_text().splitlines()
        assert rows[-1].startswith("50,"), rows[-1]


FULL_DISK = textwrap.dedent("""
    import errno, sys
    import passcoord_ros.nodes.agent_node as an
    from passcoord_ros.agent.facts import AgentFacts
    write = AgentFacts.write
    def full(self, directory):
        if self.agent == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(self, directory)
    AgentFacts.write = full
    sys.exit(an.main(sys.argv[1:]))
""")


def test_a_result_that_cannot_be_written_at_the_end_is_one_line_and_exit_3_and_the_rest_is_written(tmp_path):
    """Agent 2's facts meet a full disk: one error line naming it, exit 3 (not 0), the other agents' facts kept."""
    done = four_agents_in_one_process(FULL_DISK, tmp_path)
    assert done.returncode == 3, done.stderr[-3000:]
    assert "error: agent 2's record or facts could not be written: [Errno 28] No space left on device" in done.stderr
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    assert not (tmp_path / "agent_2.json").exists()
    for i in (1, 3, 4):
        assert json.loads((tmp_path / f"agent_{i}.json").read_text())["steps"] == 50


def test_the_diagnostics_array_made_by_hand_is_the_message_rclpy_reads():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.serialization import deserialize_message
    from passcoord_ros.agent.diagnostics import encode_statuses
    statuses = [(0, "inv/agent_1/inputs", "inputs clean", "agent_1", (("rejected", "0"), ("step", "12"))),
                (3, "inv/agent_22/inputs", "3 coupling messages rejected; stale [3]", "agent_22", ()),
                (1, "x", "", "agent_ä", (("stale", ""), ("foreign_publishers", "/rogue")))]
    arr = DiagnosticArray()
    arr.header.stamp.sec, arr.header.stamp.nanosec = 17, 5
    for level, name, message, hw, values in statuses:
        st = DiagnosticStatus(level=bytes([level]), name=name, message=message, hardware_id=hw)
        st.values = [KeyValue(key=k, value=v) for k, v in values]
        arr.status.append(st)
    assert deserialize_message(encode_statuses(17, 5, statuses), DiagnosticArray) == arr
    assert deserialize_message(encode_statuses(0, 0, []), DiagnosticArray) == DiagnosticArray()


def test_the_monitor_polls_less_often_when_a_poll_is_slow_so_polling_stays_a_tenth_of_a_core():
    from passcoord_ros.nodes.monitor_node import poll_wait
    assert poll_wait(0.001, 0.05) == 0.05                       # a small network: the usual 20 polls a second
    assert abs(poll_wait(0.045, 0.05) - 0.405) < 1e-12           # 45 ms a poll (1024 agents): 45 / 450 ms
    assert poll_wait(0.5, 0.05) == 1.0                           # never more than a second between polls
