"""The link of a batched process's bundles on ROS 2: one publisher, one reader per neighbouring process.

:mod:`.agent.bundle` plans the bundles and routes their rows (ROS-free); this module is their
rclpy entities.

:class:`BundleLink` is a :class:`~passcoord_ros.nodes.hotpath.CouplingReceiver`: the process's
:class:`~passcoord_ros.nodes.hotpath.CouplingLoop` takes the bundles' serialized bytes with the
agents' own samples; the link decodes and checks each bundle (:func:`~.codec.decode_bundle`)
and its :class:`~.agent.bundle.BundleRouter` hands the rows to the agents. A bundle refused
whole (its MAC, its shape, a row of an agent of another process) is counted by each agent
that reads it, under the reason, as a refused sample would be.
"""
from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any, Callable

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from std_msgs.msg import Float64MultiArray

from ..agent.bundle import BundleRouter, ProcessBundles
from ..wire.codec import decode_bundle, encode_bundle
from ..core.wire import bundle_topic
from ..protocol import Rejected
from ..wire.qos import coupling_qos, coupling_reader_qos

if TYPE_CHECKING:
    from rclpy.node import Node

    from ..agent.runtime import AgentRuntime


class BundleLink:
    """The bundles of the process whose agents are ``runtimes`` (batch order), over ``node``'s entities."""

    def __init__(self, node: "Node", plan: ProcessBundles, runtimes: list["AgentRuntime"], key: bytes | None,
                 callback_group=None, overridable: Callable[[str], Any] = lambda topic: None) -> None:
        """``overridable(topic)``: the QoS overriding options of a bundle topic (``-p qos_overrides...``)."""
        self.plan, self.key = plan, key
        self.run_id = runtimes[0].run_id
        self.router = router = BundleRouter(plan, runtimes)
        own = bundle_topic(plan.first)
        self.pub = node.create_publisher(Float64MultiArray, own, coupling_qos(8),
                                         qos_overriding_options=overridable(own))
        self.subs = {first: node.create_subscription(
            Float64MultiArray, bundle_topic(first), partial(self.on_coupling, first), coupling_reader_qos(True),
            qos_overriding_options=overridable(bundle_topic(first)),
            raw=True, callback_group=callback_group, event_callbacks=SubscriptionEventCallbacks(
                liveliness=partial(self._liveliness, first),
                message_lost=lambda s, first=first: router.lost(first, s.total_count_change)))
            for first in plan.sources}
        self.entities_version = 0
        self.failure: str | None = None

    @property
    def done(self) -> bool:
        """Every agent of the process done or failed."""
        return self.router.done

    @property
    def sent(self) -> int:
        """Bundles sent so far."""
        return self.router.sent

    def send(self, k: int, t: float, lam, z) -> None:
        """Publish the step-k bundle (``lam``, ``z``: the batch's, by batch index)."""
        self.pub.publish(encode_bundle(self.router.samples(k, t, lam, z), self.key))

    def on_coupling(self, first: int, data: bytes) -> None:
        """One serialized bundle from the process of ``first``."""
        try:
            samples = decode_bundle(data, self.plan.sources[first], self.run_id, self.key)
        except Rejected as r:
            self.router.refuse(first, r, bundle_topic(first))
            return
        self.router.deliver(first, samples)

    def publishers(self, j: int) -> int:
        """Matched publishers of the bundle that carries neighbour j."""
        return self.subs[self.plan.via[j]].get_publisher_count()

    def read_by_all(self) -> bool:
        """Whether every process that reads this one's bundle has matched it."""
        return self.pub.get_subscription_count() >= len(self.plan.sources)

    def _liveliness(self, first: int, status) -> None:
        self.router.liveliness(first, status.alive_count, status.alive_count_change)

    def close(self, linger: float) -> None:
        """Let the last bundles be acknowledged (at most ``linger`` seconds)."""
        try:
            self.pub.wait_for_all_acked(rclpy.duration.Duration(seconds=linger))
        except Exception:  # noqa: BLE001 - the context may already be shut down
            pass
