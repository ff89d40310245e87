"""The QoS profiles occmae's nodes share, and subscribing with BEST_AVAILABLE once a publisher exists."""
from __future__ import annotations

from typing import Callable

from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

#: /tf as tf2's broadcaster sends it and its listener takes it
TF_QOS = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE)
#: /tf as occmae's nodes take it: BEST_EFFORT, which a RELIABLE broadcaster matches. A reliable reader delivers
#: in order, so one transform lost on the way (a driver's shared memory full of a cloud's fragments) holds back
#: every newer one until the writer's next heartbeat repairs it; best effort skips it, and interpolation between
#: its neighbours covers the gap
TF_LISTENER_QOS = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.BEST_EFFORT)
#: /tf_static latched, as tf2's static broadcaster sends it (one message holding every static transform)
TF_STATIC_QOS = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE,
                           durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)


def when_published(node: Node, topic: str, subscribe: Callable[[], None], period_s: float = 0.2) -> None:
    """Call ``subscribe()`` once ``topic`` has a publisher: now if it has one, else from a timer of ``node``.

    BEST_AVAILABLE resolves its policies against the publishers that exist when the subscription is created; with
    none it picks the strictest (RELIABLE, TRANSIENT_LOCAL, MANUAL_BY_TOPIC), which no ordinary driver matches. A
    LiDAR driver's clouds must be taken with the driver's own reliability: a BEST_EFFORT reader of a RELIABLE
    writer loses every multi-MB cloud one of whose 64 KB fragments is lost, with no repair."""
    resolved = node.resolve_topic_name(topic)
    if node.count_publishers(resolved) > 0:
        subscribe()
        return
    node.get_logger().info(f"waiting for a publisher on {resolved}")
    timer = None

    def check() -> None:
        if node.count_publishers(resolved) > 0:
            node.destroy_timer(timer)
            subscribe()

    timer = node.create_timer(period_s, check)
