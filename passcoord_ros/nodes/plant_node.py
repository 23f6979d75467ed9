"""A stand-in for hardware: runs an agent's external plant (``type: topic``) as its own node.

    python -m passcoord_ros.nodes.plant_node --ros-args -p scenario:=FILE -p agent_id:=2 [-p mode:=realtime]
    python -m passcoord_ros.nodes.plant_node --help      # its parameters (node_params.PLANT), with ranges

It publishes y_i on the plant's output topic (``[step, t, y, run, agent, incarnation]``,
``std_msgs/Float64MultiArray``; the incarnation is this node's start time, µs) and takes u_i
from its input topic (``[step, t, u, run, agent, epoch]``), both signed under the run's key
when it has one (``auth_key_file``), on the QoS of the coupling topics
(reliable, transient-local, liveliness lease 1 s). Lockstep: y_0 first; each u_k is answered
with y_{k+1} from one RK4 step of the plant with u_k held (what ``simulate --scheme split``
does, so the run equals it to the bit). Realtime: a wall-clock timer steps the plant with the
newest u (zero-order hold) and publishes y. Test-only options: ``noise`` (std of Gaussian
noise on y), ``delay_steps`` (input delay), ``nan_every`` (every N-th y is NaN).
"""
from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ..core.errors import PasscoordError, UsageError
from ..core.files import read_key
from ..core.scenario import Scenario, load_scenario
from ..core.usercode import UserCodeError
from ..core.wire import INPUT_FIELDS, PLANT_FIELDS, plant_topics
from ..wire.messages import check_stamped, encode_stamped
from ..protocol import Rejected, scenario_run_id
from ..node_params import PLANT, validate
from .main import node_main
from .ros_params import declare_all, process_values
from ..wire.qos import coupling_qos, coupling_reader_qos


class PlantNode(Node):
    """Agent ``agent_id``'s plant, stepped on its own (the agent node is its controller)."""

    def __init__(self, scn: Scenario, agent_id: int, params: dict | None = None) -> None:
        super().__init__(f"plant_{agent_id}", namespace="/" + scn.name)
        # its own parameters (ros2 param list/get/describe): the values shown are the values used
        p = declare_all(self, PLANT) if params is None else validate(PLANT, params)
        scn = scn.with_t_final(p["t_final"] if p["t_final"] > 0 else None)
        self.params = p
        self.model = scn.agent(agent_id)
        if not self.model.plant.external:
            raise UsageError(f"parameter agent_id: agent {agent_id}'s plant is not of type topic")
        mode, speed = p["mode"], p["speed"]
        noise, delay_steps, nan_every = p["noise"], p["delay_steps"], p["nan_every"]
        self.lockstep = mode == "lockstep"
        self.dt, self.n_steps = scn.dt, scn.steps
        self.x = scn.initial[agent_id][:self.model.plant.n_states].copy()
        self.k = 0
        self.u = 0.0
        self.pending: deque[float] = deque()
        self.noise, self.delay_steps, self.nan_every = noise, delay_steps, nan_every
        self.rng = np.random.default_rng(scn.seed + 1000 + agent_id)
        self.rejected = 0
        self.done = False
        self.failure = ""
        self.file = scn.path.name
        self.agent_id = agent_id
        self.run_id = p["run_id"] if p["run_id"] >= 0 else scenario_run_id(scn.name)
        self.key = read_key(p["auth_key_file"]) if p["auth_key_file"] else None
        self.incarnation = time.time_ns() // 1000
        self.agent_epoch = 0      # the controller's incarnation: an older one's inputs are replays
        self.last_input = -1
        y_topic, u_topic = plant_topics(agent_id, self.model.plant)
        self.pub = self.create_publisher(Float64MultiArray, y_topic, coupling_qos(8))
        self.sub = self.create_subscription(Float64MultiArray, u_topic, self._on_input,
                                            coupling_reader_qos(self.lockstep))
        if self.lockstep:
            self._publish()
        else:
            self.create_timer(self.dt / speed, self._tick)

    def _publish(self) -> None:
        y = self.model.plant.output(self.x)
        if self.noise:
            y += float(self.rng.normal(0.0, self.noise))
        if self.nan_every and self.k % self.nan_every == self.nan_every - 1:
            y = float("nan")
        self.pub.publish(encode_stamped(PLANT_FIELDS, self.k, self.k * self.dt, y, self.run_id, self.agent_id,
                                        self.incarnation, self.key))

    def _checked_input(self, msg: Float64MultiArray) -> tuple[float, ...] | None:
        """The input's ``(step, t, u)`` when it is this run's agent's (and signed), else None (counted)."""
        try:
            values, epoch = check_stamped(msg, INPUT_FIELDS, self.agent_id, self.run_id, self.key)
        except Rejected:
            values, epoch = (), None
        if epoch is not None:
            if epoch < self.agent_epoch:
                values = ()
            else:
                self.agent_epoch = epoch
        if len(values) != len(INPUT_FIELDS) or not all(np.isfinite(values)) or values[0] != int(values[0]):
            self.rejected += 1
            return None
        return values

    def _on_input(self, msg: Float64MultiArray) -> None:
        values = self._checked_input(msg)
        if values is None:
            return
        step, _, u = values
        if not self.lockstep:
            if step < self.last_input:
                self.rejected += 1
                return
            self.last_input = step
            self.pending.append(u)
            while len(self.pending) > self.delay_steps:
                self.u = self.pending.popleft()
            return
        if int(step) != self.k or self.done:
            self.rejected += 1
            return
        if self._step(u):
            self._publish()
        self.done = self.done or self.k >= self.n_steps

    def _step(self, u: float) -> bool:
        """One step of the plant; a model that raises ends the node with :attr:`failure` (exit 3)."""
        try:
            self.x = self.model.plant_step(self.x, u, self.dt)
        except UserCodeError as exc:
            self.failure = f"{self.file}: agent {self.agent_id}'s plant at t = {self.k * self.dt:g}: {exc.message}"
        except Exception as exc:  # noqa: BLE001 - user code may raise anything: name it, no traceback
            self.failure = (f"{self.file}: agent {self.agent_id}'s plant raised at t = {self.k * self.dt:g}: "
                            f"{type(exc).__name__}: {' '.join(str(exc).split())}")
        if self.failure:
            self.done = True
            return False
        self.k += 1
        return True

    def _tick(self) -> None:
        # the plant keeps running while its agent reads it (their clocks started apart)
        if self.k >= self.n_steps and (self.pub.get_subscription_count() == 0 or self.k >= 2 * self.n_steps):
            self.done = True
            return
        if self._step(self.u):
            self._publish()


def main(args: list[str] | None = None) -> int:
    """Run one plant (``--help``: its parameters); exit 0, 2 on a bad parameter, 3 when its model fails."""
    node = None

    def run() -> int:
        nonlocal node
        p = process_values(PLANT, required=("scenario", "agent_id"))
        scn = load_scenario(p["scenario"])
        if p["agent_id"] not in scn.ids:
            raise UsageError(f"parameter agent_id: {p['agent_id']} is not in {scn.path.name}")
        node = PlantNode(scn, p["agent_id"])
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.done:
            executor.spin_once(timeout_sec=0.1)
        end = time.monotonic() + 2.0   # let the last output be taken
        while rclpy.ok() and time.monotonic() < end and node.pub.get_subscription_count() > 0 and not node.failure:
            executor.spin_once(timeout_sec=0.1)
        if node.failure:
            print(f"error: {node.failure}", file=sys.stderr)
            return 3
        return 0

    def close(code: int) -> int:
        if node is not None:
            node.destroy_node()
        return code
    return node_main("plant_node", args, run, close, usage_errors=(PasscoordError, ValueError))


if __name__ == "__main__":
    sys.exit(main())
