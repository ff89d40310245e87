"""``bag_player``: publish the clouds and the transforms of any bag occmae reads, at the recorded rate.

For installs without ``ros2 bag play``. Parameters: ``bag`` (path), ``topic`` (cloud topic in the bag; default:
the only one), ``rate`` (1.0 = recorded speed), ``loop``, ``output_topic`` (default ``points``), ``qos``
(reliable or sensor_data), ``restamp`` (stamp each cloud and each transform with the time it is published,
so that both follow the recorded log times), ``min_subscribers`` (wait for that many subscribers of the clouds
before playing, at most 60 s; default 1). The bag's ``/tf`` messages go out on ``/tf`` in their recorded order among the clouds, its
``/tf_static`` transforms once on ``/tf_static``, latched (TRANSIENT_LOCAL), as tf2's static broadcaster sends
them: what ``local_map_node`` and every tf2 listener read. Where the bag has /tf or Odometry, the cloud frame's
pose in the root of its tree also goes out as geometry_msgs/PoseStamped on ``~/pose`` and as nav_msgs/Odometry
on ``~/odometry`` (for ``local_map_node``'s ``pose_source:=odometry``), each before its cloud.
"""
from __future__ import annotations

import time

import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from occmae_core.sources import Bag
from occmae_core.sources.bags import TF_TYPES, stamp_ns
from occmae_core.sources.poses import PoseLookupError, read_poses
from occmae_ros.dds_profile import apply_or_exit
from occmae_ros.messages import cloud_from_serialized, header_of
from occmae_ros.occupancy_node import _shut_down_by_signal
from occmae_ros.qos import TF_QOS, TF_STATIC_QOS


def _tf_message(transforms, stamp: int | None = None):
    """A tf2_msgs/TFMessage of the bag's transforms (any reader's message objects), each with ``stamp`` (ns)
    where given, else its own."""
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    out = TFMessage()
    for tr in transforms:
        when = stamp_ns(tr.header) if stamp is None else stamp
        m = TransformStamped(header=header_of(when, str(tr.header.frame_id)),
                             child_frame_id=str(tr.child_frame_id))
        t, q = tr.transform.translation, tr.transform.rotation
        m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = float(t.x), float(t.y), float(t.z)
        m.transform.rotation.x, m.transform.rotation.y = float(q.x), float(q.y)
        m.transform.rotation.z, m.transform.rotation.w = float(q.z), float(q.w)
        out.transforms.append(m)
    return out


def _pose_msg(pose, stamp: int, frame: str) -> PoseStamped:
    import numpy as np

    msg = PoseStamped()
    msg.header = header_of(stamp, frame)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in pose[:3, 3])
    m = pose[:3, :3]
    w = float(np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2)
    w4 = 4 * w if w > 1e-9 else 1e-9
    msg.pose.orientation.w = w
    msg.pose.orientation.x = float((m[2, 1] - m[1, 2]) / w4)
    msg.pose.orientation.y = float((m[0, 2] - m[2, 0]) / w4)
    msg.pose.orientation.z = float((m[1, 0] - m[0, 1]) / w4)
    return msg


class BagPlayer(Node):
    def __init__(self) -> None:
        super().__init__("bag_player")
        self.declare_parameter("bag", "")
        self.declare_parameter("topic", "")
        self.declare_parameter("rate", 1.0)
        self.declare_parameter("loop", False)
        self.declare_parameter("output_topic", "points")
        self.declare_parameter("qos", "reliable")
        self.declare_parameter("restamp", False)
        self.declare_parameter("min_subscribers", 1)
        self.path = str(self.get_parameter("bag").value)
        if not self.path:
            raise ValueError("set the bag parameter: --ros-args -p bag:=PATH")
        qos = qos_profile_sensor_data if self.get_parameter("qos").value == "sensor_data" else \
            QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(PointCloud2, str(self.get_parameter("output_topic").value), qos)
        self.pub_pose = self.create_publisher(PoseStamped, "~/pose", 10)
        self.pub_odometry = self.create_publisher(Odometry, "~/odometry", 10)
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:  # the clouds and ~/odometry still go out
            self.pub_tf = self.pub_tf_static = None
            self.get_logger().warning("tf2_msgs does not import here (scripts/bootstrap.sh builds it): the bag's "
                                      "/tf and /tf_static are not republished")
        else:
            self.pub_tf = self.create_publisher(TFMessage, "/tf", TF_QOS)
            self.pub_tf_static = self.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
        self.published = 0

    def wait_for_subscribers(self, timeout: float = 5.0) -> int:
        """Wait (at most ``timeout`` s, or 60 s when ``min_subscribers`` is above 1) until ``min_subscribers``
        subscribe to the clouds and the subscriber counts of every topic it sends (clouds, transforms, poses) have
        held still for half a second, so that the first messages are not lost to discovery; returns the clouds'
        subscriber count."""
        want = max(1, int(self.get_parameter("min_subscribers").value))
        timeout = max(timeout, 60.0) if want > 1 else timeout
        pubs = [p for p in (self.pub, self.pub_tf, self.pub_tf_static, self.pub_odometry, self.pub_pose) if p]
        end = time.monotonic() + timeout
        counts, since = None, time.monotonic()
        while time.monotonic() < end:
            now = [p.get_subscription_count() for p in pubs]
            if now != counts:
                counts, since = now, time.monotonic()
            elif now[0] >= want and time.monotonic() - since >= 0.5:
                break
            time.sleep(0.05)
        return self.pub.get_subscription_count()

    def play(self) -> int:
        """Publish the bag once (or forever with loop); returns the clouds published."""
        rate = float(self.get_parameter("rate").value)
        restamp = bool(self.get_parameter("restamp").value)
        topic = str(self.get_parameter("topic").value) or None
        while rclpy.ok():
            with Bag(self.path) as bag:
                info = bag.pointcloud_topic(topic)
                poses = read_poses(bag)
                tf_topics = [t.topic for t in bag.topics() if t.msgtype in TF_TYPES] if self.pub_tf else []
                static = [t for t in tf_topics if "static" in t]
                now = (lambda: self.get_clock().now().nanoseconds) if restamp else (lambda: None)  # noqa: E731
                if static:  # every static transform at once, latched, before anything moves
                    transforms = [tr for _, _, m in bag.messages(static) for tr in m.transforms]
                    self.pub_tf_static.publish(_tf_message(transforms, now()))
                start_wall, start_log = time.monotonic(), None
                for name, log_time, msg in bag.messages([info.topic] + [t for t in tf_topics if t not in static]):
                    start_log = log_time if start_log is None else start_log
                    due = start_wall + (log_time - start_log) / 1e9 / max(rate, 1e-6)
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    if name != info.topic:
                        self.pub_tf.publish(_tf_message(msg.transforms, now()))
                        continue
                    stamp = stamp_ns(msg.header)
                    out = cloud_from_serialized(msg, stamp, str(msg.header.frame_id))
                    if restamp:  # the publish time, for end-to-end latency measured from the header
                        out.header.stamp = self.get_clock().now().to_msg()
                    if len(poses):
                        published = out.header.stamp.sec * 1_000_000_000 + out.header.stamp.nanosec
                        self._publish_pose(poses, str(msg.header.frame_id), stamp, published)
                    self.pub.publish(out)
                    self.published += 1
                    if not rclpy.ok():
                        break
            # a reliable cloud still on its way (a multi-MB one in fragments) is lost if the player leaves now
            self.pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
            self.get_logger().info(f"played {info.count} clouds of {info.topic} from {self.path}")
            if not self.get_parameter("loop").value:
                break
        return self.published

    def _publish_pose(self, poses, frame: str, stamp: int, published_stamp: int) -> None:
        """The pose of ``frame`` at the bag's ``stamp``, stamped ``published_stamp`` (the cloud's, restamped or
        not), on ~/pose and ~/odometry."""
        try:
            pose = _pose_msg(poses.lookup(frame, stamp), published_stamp, poses.root(frame))
        except PoseLookupError:
            return
        self.pub_pose.publish(pose)
        odometry = Odometry(header=pose.header, child_frame_id=frame.lstrip("/"))
        odometry.pose.pose = pose.pose
        self.pub_odometry.publish(odometry)


def main(args=None) -> None:
    transport = apply_or_exit("bag_player")  # the player is the driver here: its clouds travel whole
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.ALL)
    node = None
    try:
        node = BagPlayer()
        node.get_logger().info(transport)
        node.wait_for_subscribers()
        node.play()
    except BaseException as exc:  # SIGINT while publishing: rclpy's context is gone, not an error of the bag
        if not _shut_down_by_signal(exc):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
