"""``bag_player``: publish the clouds (and the cloud frame's poses) of any bag occmae reads, at the recorded rate.

For installs without ``ros2 bag play``. Parameters: ``bag`` (path), ``topic`` (cloud topic in the bag; default:
the only one), ``rate`` (1.0 = recorded speed), ``loop``, ``output_topic`` (default ``points``), ``qos``
(reliable or sensor_data), ``restamp`` (stamp each cloud with the time it is published). Poses, where the bag has /tf or Odometry, go out as geometry_msgs/PoseStamped on
``~/pose`` and as nav_msgs/Odometry on ``~/odometry`` (the cloud frame in the root of its tree, what
``local_map_node`` takes; tf2_msgs is not available from PyPI). Each pose is published before its cloud.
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
from occmae_core.sources.bags import stamp_ns
from occmae_core.sources.poses import PoseLookupError, read_poses
from occmae_ros.dds_profile import apply_or_exit
from occmae_ros.messages import cloud_from_serialized, header_of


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
        self.path = str(self.get_parameter("bag").value)
        if not self.path:
            raise ValueError("set the bag parameter: --ros-args -p bag:=PATH")
        qos = qos_profile_sensor_data if self.get_parameter("qos").value == "sensor_data" else \
            QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(PointCloud2, str(self.get_parameter("output_topic").value), qos)
        self.pub_pose = self.create_publisher(PoseStamped, "~/pose", 10)
        self.pub_odometry = self.create_publisher(Odometry, "~/odometry", 10)
        self.published = 0

    def wait_for_subscribers(self, timeout: float = 5.0) -> int:
        """Wait (at most ``timeout`` s) until someone subscribes, so that the first clouds are not lost to
        discovery; returns the subscriber count."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.pub.get_subscription_count() == 0:
            time.sleep(0.05)
        time.sleep(0.3)  # the remaining subscribers of the same graph change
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
                start_wall, start_log = time.monotonic(), None
                for _, log_time, msg in bag.messages([info.topic]):
                    start_log = log_time if start_log is None else start_log
                    due = start_wall + (log_time - start_log) / 1e9 / max(rate, 1e-6)
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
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
    rclpy.init(args=args)
    node = None
    try:
        node = BagPlayer()
        node.get_logger().info(transport)
        node.wait_for_subscribers()
        node.play()
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
