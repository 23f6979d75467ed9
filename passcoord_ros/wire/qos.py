"""QoS profiles of the network's topics, in one place."""
from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rclpy.qos_overriding_options import QoSOverridingOptions

#: Liveliness lease of the coupling topics: a killed neighbour is noticed within this.
LIVELINESS_LEASE_S = 1.0


def coupling_qos(depth: int = 8) -> QoSProfile:
    """Reliable, transient-local, with an automatic liveliness lease.

    Reliable and keep-last with a few samples loses nothing in lockstep (a
    neighbour is at most one step ahead); transient-local lets a late joiner
    (or a restarted agent) read the latest values at once.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
        liveliness=LivelinessPolicy.AUTOMATIC,
        liveliness_lease_duration=Duration(seconds=LIVELINESS_LEASE_S),
    )


def coupling_reader_qos(lockstep: bool) -> QoSProfile:
    """The subscriber's side: keep-all in lockstep.

    A keep-last reader queue is shared by every writer on the topic, so a
    flooding publisher could push a neighbour's genuine sample out before it is
    taken, and lockstep would wait for it forever. Keep-all never evicts; the
    writer side stays keep-last, so transient-local history stays bounded.
    """
    qos = coupling_qos(8)   # realtime: the newest is used, but every sample is seen (and counted if refused)
    if lockstep:
        qos.history = HistoryPolicy.KEEP_ALL
    return qos


def telemetry_qos() -> QoSProfile:
    """Reliable volatile keep-last: the monitor wants recent samples, not all of them."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def telemetry_reader_qos() -> QoSProfile:
    """The monitor's side: keep-all, so that no writer on the topic can evict a genuine sample.

    A keep-last reader queue is shared by every writer on the topic: a replay of the run's
    own telemetry at a few hundred hertz pushed the agent's final sample (the verdict's) out
    before it was taken. Keep-all never evicts; the reader's resource limits
    (``fastdds_profile.xml``) keep its memory bounded, and a reliable writer whose sample
    found the queue full sends it again.
    """
    qos = telemetry_qos()
    qos.history = HistoryPolicy.KEEP_ALL
    return qos


def latched_qos() -> QoSProfile:
    """Transient-local depth 1: a late `ros2 topic echo` still sees the value."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def overridable() -> QoSOverridingOptions:
    """Let history, depth and reliability of a topic be overridden, as rclcpp allows.

    ``-p qos_overrides./<ns>/<topic>.publisher.<policy>:=...`` (or ``.subscription.``).
    """
    return QoSOverridingOptions.with_default_policies()
