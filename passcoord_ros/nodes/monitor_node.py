"""The monitor node: outputs against the centrally computed optimum, live.

Publishes ``/diagnostics`` (one status per agent: y, y*, error; OK / WARN /
STALE), ``<ns>/max_error`` and ``<ns>/residual`` (sum y - sum d0) as
``std_msgs/Float64``, ``<ns>/y_star`` (latched ``Float64MultiArray``) and, once,
``<ns>/verdict`` (latched ``std_msgs/String``, signed as a status of sender 0);
prints a compact progress line on stderr. The verdict rules: :mod:`passcoord_ros.network.verdict`.

    python -m passcoord_ros.nodes.monitor_node --ros-args -p scenario:=config/inventory.yaml
    python -m passcoord_ros.nodes.monitor_node --help    # its parameters (node_params.MONITOR), with ranges

It ends on SIGTERM or Ctrl-C without a traceback (exit 0), and by itself after the verdict
with ``-p exit_when_done:=true``.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections import Counter
from functools import partial

import rclpy
import rclpy.duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

from ..core.errors import PasscoordError
from ..network.delay_watch import DelayWatch, margin_figures
from ..core.files import read_key
from ..core.scenario import Scenario, load_scenario
from .hotpath import serve_ready
from ..node_params import MONITOR, validate
from .main import node_main
from .ros_params import declare_all, process_values
from ..core.wire import MONITOR_SENDER, TELEMETRY_FIELDS, status_topic, telemetry_topic
from ..wire.codec import check_status, encode_status
from ..wire.messages import check_telemetry
from ..protocol import Rejected, scenario_run_id
from ..network.verdict import FINAL_GRACE_S, TelemetryBook, Verdict, decide, few
from ..wire.qos import latched_qos, overridable, telemetry_reader_qos

STALE_AFTER_S = 2.0
#: The monitor looks at its inputs this often (see main).
POLL_S = 0.05
#: A poll builds a wait set over two subscriptions per agent: with a thousand agents it takes tens
#: of ms, so the monitor waits long enough between polls that they take at most this share of a
#: core (no telemetry is lost: each agent sends at most every N / 200 s into a reader 20 deep).
MAX_POLL_SHARE = 0.1
MAX_POLL_WAIT_S = 1.0


def poll_wait(spent_s: float, poll_s: float) -> float:
    """How long to sleep after a poll that took ``spent_s``: ``poll_s``, or more for a slow poll."""
    return min(max(poll_s, spent_s * (1.0 / MAX_POLL_SHARE - 1.0)), MAX_POLL_WAIT_S)


#: How long the monitor, its verdict given, waits at most for every reader of the run (the recorder,
#: the bridge, spawn) to acknowledge it before it goes: a reader that died unseen costs this much.
VERDICT_ACK_S = 5.0
#: Three heartbeats of the writers (fastdds_profile.xml): time for rcl's /rosout writer to resend.
ROSOUT_RESEND_S = 0.3
#: The delay margin (a few seconds of eigenvalues for 4 agents) is computed for networks up to this size.
MARGIN_MAX_AGENTS = 64
#: While some agent has sent nothing, the monitor says which, this often.
WAIT_SAY_S = 5.0


class MonitorNode(Node):
    """Subscribes to every agent's telemetry and reports the distance to y*."""

    def __init__(self, scn: Scenario, params: dict | None = None) -> None:
        super().__init__("monitor", namespace="/" + scn.name)
        # its own parameters (ros2 param list/get/describe), whether from -p, /** or a section
        # under its name: the values shown are the values used
        p = declare_all(self, MONITOR) if params is None else validate(MONITOR, params)
        scn = scn.with_t_final(p["t_final"] if p["t_final"] > 0 else None)
        self.params = p
        self.scn = scn
        # only this run's telemetry and status count (signed under its key, when it has one)
        self.run_id = p["run_id"] if p["run_id"] >= 0 else scenario_run_id(scn.name)
        self.key = read_key(p["auth_key_file"]) if p["auth_key_file"] else None
        self.refused: Counter = Counter()
        self.book = TelemetryBook(scn.steps)     # each agent's newest telemetry, in step order
        self.delay = DelayWatch()                 # the measured ages against the delay margin
        self._ended_at: float | None = None       # when every agent had said it ended
        self.heard: dict[int, float] = {}
        self.status: dict[int, str] = {}
        self.active = set(scn.ids)
        self.progress = p["progress"]
        self._last_print = 0.0
        self._stale: list[int] = []
        self._last_logged = 0.0
        self._last_wait_said = time.monotonic()    # the first "waiting for" line after WAIT_SAY_S
        self.verdict_said = False
        self.y_star = dict(zip(scn.ids, scn.optimum.y_star))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.err_pub = self.create_publisher(Float64, "max_error", 10)
        self.res_pub = self.create_publisher(Float64, "residual", 10)
        self.star_pub = self.create_publisher(Float64MultiArray, "y_star", latched_qos())
        # the verdict, signed as an agent's status is (sender 0): the live view ends on it, a script reads it
        self.verdict_pub = self.create_publisher(String, "verdict", latched_qos())
        self.epoch = time.time_ns() // 1000
        self._publish_y_star()
        self.components = [list(scn.ids)]
        self.drop_after = p["drop_after"]
        self.watch = p["watch_scenario"]
        self._mtime = scn.path.stat().st_mtime
        for agent_id in scn.ids:
            self._subscribe(agent_id)
        self.margin_child: subprocess.Popen | None = None   # computes the delay margin (see _watch_age)
        self.create_timer(1.0 / p["rate_hz"], self._report)
        self.create_timer(0.5, self._housekeeping)

    def _watch_age(self, age: float) -> None:
        """Take one measured age; at the first stale value (realtime), start computing the delay margin.

        The margin (seconds of eigenvalues) is computed by ``passcoord margin --no-simulate`` in a
        child at nice 19 with one BLAS thread, so that neither this node nor the agents wait for it;
        lockstep runs, whose values are never stale, never start it.
        """
        self.delay.add(age)
        if age > 0 and self.margin_child is None and len(self.scn.ids) <= MARGIN_MAX_AGENTS:
            env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
            self.margin_child = subprocess.Popen(
                [sys.executable, "-m", "passcoord_ros.cli", "margin", str(self.scn.path), "--json", "--no-simulate"],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, env=env,
                preexec_fn=lambda: os.nice(19))

    def _take_margin(self) -> None:
        """The margin child's answer, once it is there (housekeeping)."""
        child = self.margin_child
        if child is None or self.delay.margin is not None or child.poll() is None:
            return
        try:
            self.delay.margin = margin_figures(child.stdout.read())
        except ValueError as exc:
            self.delay.margin = margin_figures(None)
            self.get_logger().info(f"delay margin not computed: {exc}")
            return
        self.get_logger().info(self.delay.margin.line)

    def stop_margin_child(self) -> None:
        """End the margin child if it still runs (the monitor is going)."""
        if self.margin_child is not None and self.margin_child.poll() is None:
            self.margin_child.kill()
            self.margin_child.wait(5)

    def _subscribe(self, agent_id: int) -> None:
        self.create_subscription(Float64MultiArray, telemetry_topic(agent_id),
                                 partial(self._on_telemetry, agent_id), telemetry_reader_qos(),
                                 qos_overriding_options=overridable())
        self.create_subscription(String, status_topic(agent_id), partial(self._on_status, agent_id),
                                 latched_qos())

    def _publish_y_star(self) -> None:
        ids = sorted(self.active)
        layout = MultiArrayLayout(dim=[MultiArrayDimension(label="agents:" + ",".join(map(str, ids)),
                                                           size=len(ids), stride=len(ids))])
        self.star_pub.publish(Float64MultiArray(layout=layout, data=[float(self.y_star[i]) for i in ids]))

    def set_active(self, ids: set[int]) -> None:
        """Recompute y* for the agents that remain (or joined), per connected component."""
        self.active = set(ids)
        self.y_star, self.components = self.scn.optimum_of(self.active)
        self._publish_y_star()
        if len(self.components) > 1:
            parts = "; ".join("{" + ", ".join(map(str, c)) + "}" for c in self.components)
            self.get_logger().warn(f"the network is partitioned into {parts}: each part converges to its "
                                   "own optimum")
        self.get_logger().info(f"optimum recomputed for agents {sorted(self.active)}")

    def _housekeeping(self) -> None:
        """Agents silent past drop_after leave; a changed scenario file may add agents; the margin comes."""
        self._take_margin()
        now = time.monotonic()
        if self.drop_after > 0:
            gone = {i for i in self.active if i in self.heard and now - self.heard[i] > self.drop_after
                    and self.status.get(i) not in ("done",)}
            if gone and len(gone) < len(self.active):
                self.get_logger().warn(f"agents {sorted(gone)} silent for {self.drop_after:g} s: dropped")
                self.set_active(self.active - gone)
        if self.watch:
            try:
                mtime = self.scn.path.stat().st_mtime
                if mtime != self._mtime:
                    self._mtime = mtime
                    scn = load_scenario(self.scn.path).with_t_final(self.scn.t_final)
                    added = set(scn.ids) - set(self.scn.ids)
                    self.scn = scn
                    for i in sorted(added):
                        self._subscribe(i)
                    self.set_active((self.active | added) & set(scn.ids))
            except (OSError, PasscoordError) as exc:
                self.get_logger().error(f"scenario update ignored: {exc}")

    def _refuse(self, agent_id: int, kind: str, reason: str) -> None:
        key = f"{kind}_{reason}"
        if not self.refused[key]:
            why = ("older than a sample already taken: a replay" if reason == "order"
                   else "not this run's, or not its sender's")
            self.get_logger().warn(f"refused {kind} on agent {agent_id}'s topic ({reason}): {why} "
                                   "(counted from now on, once per reason)")
        self.refused[key] += 1

    def _on_telemetry(self, agent_id: int, msg: Float64MultiArray) -> None:
        try:
            tel = check_telemetry(msg, agent_id, self.run_id, self.key)
        except Rejected as r:
            self._refuse(agent_id, "telemetry", r.reason)
            return
        try:
            if not self.book.offer(agent_id, tel):
                return                             # the same sample again (the last step is sent twice)
        except Rejected as r:
            self._refuse(agent_id, "telemetry", r.reason)
            return
        self.heard[agent_id] = time.monotonic()
        self._watch_age(tel["age_steps"])
        if agent_id not in self.active and self.status.get(agent_id) != "leaving":
            self.get_logger().info(f"agent {agent_id} is back")
            self.set_active(self.active | {agent_id})

    def _on_status(self, agent_id: int, msg: String) -> None:
        try:
            status = check_status(msg.data, agent_id, self.run_id, self.key)
        except Rejected as r:
            self._refuse(agent_id, "status", r.reason)
            return
        text = status.text
        self.status[agent_id] = text
        if status.final is not None:
            self._take_final(agent_id, status.epoch, *status.final)
        if text == "leaving" and agent_id in self.active and len(self.active) > 1:
            self.get_logger().info(f"agent {agent_id} announced it leaves")
            self.set_active(self.active - {agent_id})

    def _take_final(self, agent_id: int, epoch: int, step: int, y: float) -> None:
        """An agent's final (step, y) from its signed status: into the book as its sample of that step."""
        held = self.book.get(agent_id)
        tel = dict(held) if held is not None and held["epoch"] == epoch else dict.fromkeys(TELEMETRY_FIELDS, math.nan)
        tel.update(agent=float(agent_id), step=float(step), t=step * self.scn.dt, y=y, epoch=float(epoch))
        try:
            self.book.offer(agent_id, tel)
        except Rejected as r:
            self._refuse(agent_id, "status", r.reason)

    @property
    def latest(self) -> dict[int, dict[str, float]]:
        """Each agent's newest telemetry taken (by epoch and step)."""
        return self.book.latest

    def errors(self) -> dict[int, float]:
        """|y_i - y_i*| of every active agent heard from."""
        return {i: abs(self.latest[i]["y"] - self.y_star[i]) for i in self.active if i in self.latest}

    def _report(self) -> None:
        now = time.monotonic()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        tol = self.scn.tolerance
        for i in self.scn.ids:
            st = DiagnosticStatus(name=f"passcoord/{self.scn.name}/agent_{i}", hardware_id=f"agent_{i}")
            tel = self.latest.get(i)
            if i not in self.active:
                st.level, st.message = DiagnosticStatus.STALE, "left the network"
            elif tel is None:
                st.level, st.message = DiagnosticStatus.STALE, "no telemetry yet"
            else:
                err = abs(tel["y"] - self.y_star[i])
                done = self.status.get(i) == "done"
                if not done and now - self.heard[i] > STALE_AFTER_S:
                    st.level, st.message = DiagnosticStatus.STALE, f"silent for {now - self.heard[i]:.1f} s"
                elif err <= tol:
                    st.level, st.message = DiagnosticStatus.OK, "at the optimum"
                else:
                    st.level, st.message = DiagnosticStatus.WARN, f"error {err:.3g} above tolerance {tol:g}"
                st.values = [KeyValue(key=k, value=f"{v:.10g}") for k, v in (
                    ("y", tel["y"]), ("y_star", self.y_star[i]), ("error", err), ("step", tel["step"]),
                    ("t", tel["t"]), ("d0_hat", tel["d0_hat"]), ("age_steps", tel["age_steps"]),
                    ("rejected", tel["rejected"]), ("neighbours", tel["neighbours"]))]
                st.values.append(KeyValue(key="status", value=self.status.get(i, "")))
            arr.status.append(st)
        arr.status.append(self._delay_status())
        self.diag_pub.publish(arr)
        news = self.delay.news()
        if news:
            self.get_logger().warn(news)
        errs = self.errors()
        if errs:
            self.err_pub.publish(Float64(data=max(errs.values())))
        if len(errs) == len(self.active):
            total = sum(self.scn.agent(i).sensor.d0 for i in self.active)
            self.res_pub.publish(Float64(data=sum(self.latest[i]["y"] for i in self.active) - total))
        stale = self.stale(now)
        if stale != self._stale:
            if stale:
                self.get_logger().warn(f"agents {stale} silent for more than {STALE_AFTER_S:g} s (STALE)")
            self._stale = stale
            self._last_print = 0.0     # say it now
        self._print(errs)

    def _delay_status(self) -> DiagnosticStatus:
        """The network's measured age of neighbour values beside the delay margin."""
        grade = self.delay.grade()
        level = {"ok": DiagnosticStatus.OK, "past_half": DiagnosticStatus.WARN}.get(grade, DiagnosticStatus.ERROR)
        text = {"ok": "neighbour values within half the delay margin", "past_half": "past half the delay margin",
                "past_margin": "past the delay margin"}[grade]
        return DiagnosticStatus(name=f"passcoord/{self.scn.name}/delay", hardware_id="network", level=level,
                                message=text, values=[KeyValue(key=k, value=v) for k, v in self.delay.values()])

    def stale(self, now: float) -> list[int]:
        """Active agents that have sent telemetry, have not finished, and are silent past STALE_AFTER_S."""
        return sorted(i for i in self.active if i in self.heard and self.status.get(i) != "done"
                      and now - self.heard[i] > STALE_AFTER_S)

    def _print(self, errs: dict[int, float]) -> None:
        tty = sys.stderr.isatty()
        now = time.monotonic()
        unheard = sorted(i for i in self.active if i not in self.book)
        if unheard and now - self._last_wait_said >= WAIT_SAY_S:   # a monitor never waits silently
            self._last_wait_said = now
            self.get_logger().info(f"waiting for agents {few(unheard)}: no telemetry of run {self.run_id} yet "
                                   f"(domain {os.environ.get('ROS_DOMAIN_ID', '0')})")
        if not errs:
            return
        if not tty and now - self._last_print < 5.0:
            return
        self._last_print = now
        t = min(self.latest[i]["t"] for i in errs)
        line = (f"t = {t:8.2f} / {self.scn.t_final:g} s   max |y - y*| = {max(errs.values()):.3e}   "
                f"agents {len(errs)}/{len(self.active)}" + (f"   STALE {self._stale}" if self._stale else ""))
        if now - self._last_logged >= 5.0 or not tty:   # the node's logger: console and /rosout
            self._last_logged = now
            self.get_logger().info("progress: " + " ".join(line.split()))
        if self.progress and tty:                        # and a live line for a person at a terminal
            sys.stderr.write("\r[monitor] " + line)
            sys.stderr.flush()

    def ready(self, now: float) -> bool:
        """Whether the verdict can be given: every active agent's final telemetry is in.

        Or every active agent said it ended (``done``, ``failed: ...``) :data:`FINAL_GRACE_S`
        ago and some final sample never came: the verdict then names those agents and is not
        ``converged``. A flood of forged statuses cannot keep the verdict back (the final
        telemetry alone decides), and no status can bring it forward.
        """
        if not self.book.missing_final(self.active):
            return True
        waiting = [i for i in self.active if not (self.book.is_final(i) or self.status.get(i, "") == "done"
                                                  or self.status.get(i, "").startswith("failed"))]
        # agents the monitor waits for that never spoke (added to a watched scenario, never started)
        # do not hold the verdict back once the others have ended
        silent = waiting and all(i not in self.heard for i in waiting) and any(
            self.book.is_final(i) for i in self.active)
        if waiting and not silent:
            self._ended_at = None
            return False
        if self._ended_at is None:
            self._ended_at = now
        return now - self._ended_at >= FINAL_GRACE_S

    def verdict(self) -> Verdict:
        """The verdict over the active agents from the telemetry taken."""
        return decide(self.book, self.active, self.y_star, self.scn.tolerance)

    def say_verdict(self) -> None:
        """The run's result, once, through the node's logger (so on /rosout)."""
        self.verdict_said = True
        v = self.verdict()
        line = v.line() + self.delay.verdict_note()
        (self.get_logger().info if v.converged else self.get_logger().warn)(line)
        signed = encode_status(line, MONITOR_SENDER, self.run_id, self.epoch, self.key)
        self.verdict_pub.publish(String(data=signed))

    def wait_for_readers(self, timeout_s: float = VERDICT_ACK_S) -> bool:
        """Before the node goes: whether every matched reader acknowledged the verdict and y* within ``timeout_s``.

        A fixed linger lost them (and the /rosout line said just before) when a reader was slow,
        e.g. a recorder on a loaded machine: the samples went with the writer. Each reader's
        samples of this process come in order through one port, so a reader that has the verdict
        has the /rosout line logged before it too.
        """
        deadline = time.monotonic() + timeout_s
        acked = True
        for pub in (self.star_pub, self.verdict_pub):
            left = max(0.0, deadline - time.monotonic())
            acked = pub.wait_for_all_acked(rclpy.duration.Duration(seconds=left)) and acked
        # the /rosout line said before the verdict: its writer (rcl's, out of reach) resends what a
        # reader missed when its next heartbeats (every 100 ms, fastdds_profile.xml) find it missing
        time.sleep(ROSOUT_RESEND_S)
        if not acked:
            self.get_logger().warn(f"verdict: not acknowledged by every reader within {timeout_s:g} s "
                                   "(a reader gone, or too slow): it may lack the verdict")
        return acked


def main(args: list[str] | None = None) -> int:
    """Run the monitor (``--help``: its parameters); exit 0, or 2 on a bad parameter."""
    node = None

    def run() -> int:
        nonlocal node
        scn = load_scenario(process_values(MONITOR)["scenario"])
        node = MonitorNode(scn)
        exit_when_done = node.params["exit_when_done"]
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # one wait set per poll, all that is ready served from it: a wait set per message (two
        # subscriptions per agent) cost a third of a core at 128 agents. 20 polls a second: an
        # agent sends at most 50 telemetry messages a second into a reader 20 deep, so none is
        # lost, and each poll (about 0.5 ms) costs the agents' cores 1 % instead of 5 % at 100 Hz.
        poll_s = min(POLL_S, 0.5 / node.params["rate_hz"])
        while rclpy.ok():
            began = time.monotonic()
            serve_ready(executor)
            time.sleep(poll_wait(time.monotonic() - began, poll_s))
            if not node.verdict_said and node.ready(time.monotonic()):
                node._report()
                node.say_verdict()
                if exit_when_done:
                    node.wait_for_readers()
                    break
        return 0

    def close(code: int) -> int:
        if sys.stderr.isatty() and node is not None and node._last_print:
            sys.stderr.write("\n")
        if node is not None:
            node.stop_margin_child()
            node.destroy_node()
        return code
    return node_main("monitor_node", args, run, close)


if __name__ == "__main__":
    sys.exit(main())
