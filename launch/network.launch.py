"""Start a scenario's network: ``ros2 launch passcoord_ros network.launch.py scenario:=FILE``.

For full ROS 2 installs; without one, ``passcoord spawn`` runs the same plan
(:func:`passcoord_ros.network.plan.network_plan`, which
:func:`passcoord_ros.network.launch_plan.launch_plan` turns into launch_ros actions: agents, plant nodes of simulated
``type: topic`` plants, the recorder, the Foxglove bridge, the monitor with
``exit_when_done``). The launch ends by itself, by spawn's rules
(:class:`passcoord_ros.network.launch_plan.LaunchEnd`): when the agents and the monitor have
ended (last line: the verdict), or at once when a process fails (last line: the failure).

SIGINT, SIGTERM and SIGHUP, to the launch or to its whole process group, at any moment,
stop the run once: every node gets one SIGINT from the launch (the nodes run in sessions
of their own, so a terminal's Ctrl-C or a ``kill`` of the group reaches only the launch),
and the last line says the run was interrupted and where its parts are. The last line
names the run's ``summary.json``; the launch exits with the run's status (0 converged,
1 not converged, 3 failed or interrupted) when nothing else it started still runs.
"""
import shutil
import signal
import threading

from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, LogInfo, OpaqueFunction, RegisterEventHandler,
                            TimerAction)
from launch.event_handlers import OnProcessExit, OnProcessStart, OnShutdown
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from passcoord_ros.network.launch_plan import (LAUNCH_ARGUMENTS, LAUNCH_STOP_SIGNALS, LaunchEnd, launch_plan,
                                               live_children, signal_name)
from passcoord_ros.network.plan import prepare
from passcoord_ros.network.spawn import insecure_line


def _leave(code):
    """End the launch with the run's exit status, unless another process of the launch still runs."""
    def leave(context):
        if code and live_children() == []:
            raise SystemExit(code)   # ros2 launch's own status is 0 or 1; the last line says it either way
    return OpaqueFunction(function=leave)


def _actions(end, decided):
    """The launch actions of the rules' decisions (:meth:`LaunchEnd.exited`)."""
    out = []
    for kind, value in decided:
        if kind == "shutdown":
            out.append(EmitEvent(event=Shutdown(reason=value)))
        elif kind == "shutdown_in":
            out.append(TimerAction(period=value, actions=[OpaqueFunction(
                function=lambda context: _actions(end, end.timer_fired()))]))
        elif kind == "exit":
            out.append(_leave(value))
        else:                          # say, log
            out.append(LogInfo(msg=value))
    return out


def _ending(end, label):
    """The on_exit callback of one process: end the launch, and say its last line, as the rules say."""
    return lambda event, context: _actions(end, end.exited(label, event.returncode)) or None


def _launched(end, stops, label):
    """Right after a node's action: it starts, or never will (the launch was shutting down already)."""
    def launched(context):
        if context.is_shutdown:
            stops.started(label)
        return _actions(end, end.launched(label, not context.is_shutdown)) or None
    return launched


def _started(stops, label):
    """The on_start callback of one process."""
    return lambda event, context: stops.started(label)


def _signal_manager():
    """The running launch's signal manager (launch keeps it under a private name; None where it is not)."""
    from launch.utilities import signal_management
    manager = getattr(getattr(signal_management, "AsyncSafeSignalManager", None),
                      "_AsyncSafeSignalManager__current", None)
    return manager if callable(getattr(manager, "handle", None)) else None


def _heard(signum, frame):
    """A Python handler for the signal, so that it reaches launch's signal manager (and nothing else)."""


def _hearing_thread():
    """A thread that never blocks the stop signals: it takes them while the main thread does."""
    threading.Thread(target=threading.Event().wait, name="passcoord-stop-signals", daemon=True).start()


class Stops:
    """SIGINT, SIGTERM and SIGHUP to the launch: one clean stop of the run, whatever the signal and whenever.

    launch's own handling sends the nodes nothing on a Ctrl-C (the terminal did) and leaves
    them running on SIGTERM; here each signal shuts the launch down as a stop asked for, and
    launch sends every node one SIGINT (escalating only if one hangs). ``setsid`` starts the
    nodes in sessions of their own, so that SIGINT is the only one they get. Until every node
    has started, the launch's main thread (which starts them) blocks the stop signals: a node
    inherits them blocked, so one sent while its interpreter starts waits for its entry point
    (:mod:`passcoord_ros.nodes.entry`), which unblocks and takes it quietly; the launch itself hears
    them meanwhile through a thread of its own.
    """

    def __init__(self):
        self.asked = None
        self.context = None
        self.starting = None

    def install(self, context):
        """Take the stop signals over from launch; False (launch's own handling stays) where that cannot be."""
        manager = _signal_manager()
        if manager is None or shutil.which("setsid") is None or not hasattr(signal, "pthread_sigmask") or \
                threading.current_thread() is not threading.main_thread():
            return False
        self.context = context
        for sig in LAUNCH_STOP_SIGNALS:
            manager.handle(sig, self.stop)
            signal.signal(sig, _heard)
        _hearing_thread()
        signal.pthread_sigmask(signal.SIG_BLOCK, LAUNCH_STOP_SIGNALS)   # that thread still hears them
        self.starting = set()
        return True

    def expect(self, labels):
        """The nodes about to start: the stop signals stay blocked here until each has started (or never will)."""
        if self.starting is not None:
            self.starting.update(labels)
            self.started(None)

    def started(self, label):
        """A node has started, or will not: once none is left to start, the main thread takes the signals again."""
        if self.starting is None:
            return
        self.starting.discard(label)
        if not self.starting:
            self.starting = None
            signal.pthread_sigmask(signal.SIG_UNBLOCK, LAUNCH_STOP_SIGNALS)

    def stop(self, signum):
        """A stop signal (launch's signal manager calls this in its loop): the first shuts the launch down."""
        if self.asked is None:
            self.asked = signal_name(signum)
            self.context.emit_event_sync(Shutdown(reason=f"stopped by {self.asked}", due_to_sigint=False))

    def reason(self, event):
        """What stopped the launch: the signal, or the shutdown's own reason."""
        return self.asked or getattr(event, "reason", None) or "a shutdown"


def _network(context, stops):
    if context.is_shutdown:     # stopped while the launch file loaded: nothing is planned or started
        return [LogInfo(msg="interrupted before the run started: nothing was started (exit 3)"), _leave(3)]
    isolated = stops.install(context)
    try:
        plan = launch_plan({name: LaunchConfiguration(name).perform(context) for name in LAUNCH_ARGUMENTS})
        prepare(plan)
    except BaseException:
        stops.expect(())           # nothing will start: the signals are the main thread's again
        raise
    end = LaunchEnd(plan)
    line = insecure_line(plan, "launch")
    actions = [LogInfo(msg=line)] if line else []
    actions.append(RegisterEventHandler(OnShutdown(
        on_shutdown=lambda event, context: _actions(end, end.interrupted(stops.reason(event))) or None)))
    prefix = {"prefix": [shutil.which("setsid") + " ", LaunchConfiguration("launch-prefix", default="")]} \
        if isolated else {}
    specs = plan.nodes
    stops.expect(spec.label for spec in specs)
    for spec in specs:
        node = Node(package="passcoord_ros", executable=spec.executable, exec_name=spec.executable,
                    parameters=[spec.parameters], output="screen", emulate_tty=False,   # no tty: no \r line
                    **prefix)
        actions += [node, OpaqueFunction(function=_launched(end, stops, spec.label)),
                    RegisterEventHandler(OnProcessStart(target_action=node, on_start=_started(stops, spec.label))),
                    RegisterEventHandler(OnProcessExit(target_action=node, on_exit=_ending(end, spec.label)))]
    return actions


def generate_launch_description():
    """The launch arguments and the network they plan."""
    stops = Stops()
    return LaunchDescription(
        [DeclareLaunchArgument(name, description=text, **({"default_value": default} if default else {}))
         for name, (default, text) in LAUNCH_ARGUMENTS.items()]   # no default: required (scenario)
        + [OpaqueFunction(function=lambda context: _network(context, stops))])
