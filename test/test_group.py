"""A batch's failure flows one way: the runtime that fails tells its stepper, which fails the others (ROS-free)."""
from __future__ import annotations

import numpy as np
import yaml

from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate
from passcoord_ros.protocol import LOST_GRACE_S, Cause

from conftest import CONFIG
from test_agent_runtime import Net, inventory


def _diverging(tmp_path):
    raw = yaml.safe_load((CONFIG / "nonminimum_phase.yaml").read_text())
    raw["agents"][2]["initial"] = {"x": [0.0, 1000.0, 0.0]}     # cubic zero dynamics far out
    graph = raw["graph"]
    if isinstance(graph, str):
        raw["graph"] = {"edges": yaml.safe_load((CONFIG / graph).read_text())["edges"]}
    path = tmp_path / "nonminimum_phase.yaml"
    path.write_text(yaml.safe_dump(raw))
    return load_scenario(path).with_t_final(1.0)


def _failed_once(net: Net) -> None:
    for port in net.ports.values():
        assert [s for s in port.statuses if s.startswith("failed")] == [port.statuses[-1]]
        assert len(port.failures) == 1


def test_a_batched_agent_that_diverges_fails_as_simulate_names_it_and_its_batch_stops_with_it(tmp_path):
    scn = _diverging(tmp_path)
    ref = simulate(scn).diverged
    net = Net(scn, groups=(tuple(scn.ids),))
    net.run()
    group, culprit = net.groups[0], net.rts[ref.agent]
    assert group.stopped
    assert culprit.fault.cause is Cause.DIVERGED and culprit.k == ref.step
    assert culprit.failure == f"agent {ref.agent} diverged: at t = {ref.t:g} ({ref.quantity} = {ref.value:g})"
    for i, rt in net.rts.items():
        assert np.array_equal(rt.state, group.batch.state(i))      # the batch's state is each runtime's
        if i != ref.agent:
            assert rt.fault.cause is Cause.STALLED and rt.fault.culprit == ref.agent
            assert rt.failure.endswith(f"agent {ref.agent} of the same process failed (diverged)")
    _failed_once(net)


def test_a_batched_agent_that_fails_on_its_own_stops_the_batch_and_the_others_name_the_culprit():
    net = Net(inventory(), groups=((1, 2, 3),))      # agent 4 in another process
    net.start()
    net.drain(limit=200)
    group, rt3 = net.groups[0], net.rts[3]
    assert rt3.started and not rt3.done and not group.stopped
    net.alive.discard(4)                               # agent 4 is killed: lost to 3 (and to 2)
    for j in (2, 3):
        net.rts[j].on_liveliness(4, 0, -1)
    net.queue.clear()
    net.clock.t += LOST_GRACE_S
    rt3.housekeeping()                                 # its own rule fails it: the stepper is told
    assert rt3.fault.cause is Cause.LOST and rt3.fault.culprit == 4
    assert group.stopped
    for i in (1, 2):
        assert net.rts[i].fault.cause is Cause.STALLED and net.rts[i].fault.culprit == 4
        assert net.rts[i].failure.endswith("agent 3 of the same process failed (lost)")
    net.rts[2].housekeeping()                          # already failed: nothing more
    for i in (1, 2, 3):
        assert net.rts[i].k == group.k
    assert len([p for i, p in net.ports.items() if i != 4 for _ in p.failures]) == 3
