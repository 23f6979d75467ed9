"""The wire: what travels between the processes of a run, and how.

The signing of the run's messages and their CDR bytes (:mod:`.signing`), the ROS-free
codec of every message the network sends (:mod:`.codec`), the same messages as std_msgs
objects for the nodes that need them (:mod:`.messages`), the topics' QoS (:mod:`.qos`) and
the Fast DDS settings a node applies before ``rclpy.init`` (:mod:`.middleware`, with
``fastdds_profile.xml``). The topic names and field layouts themselves are numbers of the
model and live in :mod:`passcoord_ros.core.wire`.

May import: :mod:`passcoord_ros.core`, :mod:`passcoord_ros.protocol`; :mod:`.qos` and
:mod:`.messages` import rclpy and std_msgs, the others do not, so :mod:`passcoord_ros.agent`
and :mod:`passcoord_ros.network` use only those. Nothing is imported here: ``import
passcoord_ros.wire.codec`` loads no ROS.
"""
__all__ = ["codec", "messages", "middleware", "qos", "signing"]
