"""``local_map_node``: the occupancy node's clouds fused over time into a rolling local map for planners.

Inputs: ``points`` (the LiDAR's sensor_msgs/PointCloud2, the occupancy node's own input: its returns are the
map's hits and rays), ``/occupancy_node/occupancy`` (PointCloud2 with x, y, z, probability and observed:
``occupancy_node``'s ``~/occupancy`` of the same cloud, same stamp: the voxels it publishes without a return are
the map's completions) and the poses: by default ``/tf`` and ``/tf_static`` (tf2_msgs/TFMessage; the transform
from ``map_frame`` to each cloud's ``frame_id`` at the cloud's stamp, through any chain of frames, interpolated
as tf2 does by :class:`~occmae_core.sources.poses.PoseBuffer`; static transforms latched and never expiring), or
with ``pose_source:=odometry`` a nav_msgs/Odometry topic ``odometry`` of the robot in ``map_frame``, with a
fixed ``sensor_in_base`` mount for a cloud frame other than the odometry's child frame. A cloud whose pose or
whose returns are not there yet waits up to ``transform_timeout`` seconds, then is dropped with a warning and a
diagnostic that name the frames, the stamp and how far it lies beyond the newest transform, the map left as it
was.

Outputs, at ``publish_rate`` Hz, RELIABLE and TRANSIENT_LOCAL (a planner or RViz started later gets the last map):
``~/local_map`` (PointCloud2 in ``map_frame``: x, y, z and probability of every occupied voxel) and
``~/local_map_grid`` (nav_msgs/OccupancyGrid of the height band: 100 occupied, 0 free, -1 unknown, nav2's trinary
costmap values); ``/diagnostics`` once a second.

It is a node of its own, in its own process, one thread and a lower priority (``nice``, 19), so that fusing (about
15 ms per 64-beam cloud on one thread of a 2-core AMD Zen 3) gives way to every thread of normal priority when the
cores are busy (the occupancy node's model, under SCHED_IDLE by default, is the one it does not yield to); its
middleware threads keep their priority, so the driver's clouds are still taken as they come. It fuses the newest cloud and skips the ones it had no time for.
"""
from __future__ import annotations

import math
import os
import time
from collections import deque

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from occmae_core.checkpoint import checkpoint_config, load_checkpoint
from occmae_core.local_map import LocalMap
from occmae_core.pointcloud2 import PointCloudLayoutError, decode, xyz_rows
from occmae_core.sources.bags import stamp_ns
from occmae_core.sources.poses import PoseBuffer, PoseLookupError, pose_matrix
from occmae_core.sources.wire import SerializedCloud, WireFormatError, parse_cdr_pointcloud2
from occmae_ros import messages
from occmae_ros.occupancy_node import _describe, _shut_down_by_signal, default_checkpoint
from occmae_ros.qos import TF_LISTENER_QOS, TF_STATIC_QOS, when_published

#: the last map for late subscribers
MAP_QOS = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
#: the newest cloud only: a map that fell behind fuses the latest cloud, not a queue of old ones
INPUT_QOS = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=1, reliability=QoSReliabilityPolicy.RELIABLE)
FIELDS = ("x", "y", "z", "probability", "observed")
#: the LiDAR's clouds, kept until the occupancy node's answer of the same stamp comes (it takes about a period):
#: with the driver's own reliability (BEST_AVAILABLE, taken once the driver publishes)
RETURNS_QOS = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=5,
                         reliability=QoSReliabilityPolicy.BEST_AVAILABLE,
                         durability=QoSDurabilityPolicy.BEST_AVAILABLE)
#: raw clouds held for pairing whose answers have not come, newest last (those of waiting answers stay as well)
RETURNS_HELD = 5
#: how much history of each moving frame the node keeps (tf2's default cache time)
TF_CACHE_NS = 10_000_000_000
#: every parameter the node declares, in declaration order
PARAMETER_NAMES = ("checkpoint", "pose_source", "map_frame", "size_xy", "size_z", "z_below", "hit", "completion",
                   "crossed_completion", "miss", "clamp_min", "clamp_max", "decay", "threshold", "bev_z_min",
                   "bev_z_max", "publish_rate", "transform_timeout", "sensor_in_base", "num_threads", "nice")

def euler_pose(xyz_rpy: list[float]) -> np.ndarray:
    """(4, 4) from x, y, z (m) and roll, pitch, yaw (rad; R = Rz(yaw) Ry(pitch) Rx(roll), as tf2's setRPY)."""
    x, y, z, roll, pitch, yaw = (float(v) for v in xyz_rpy)
    cr, sr, cp, sp, cy, sy = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2), \
        math.cos(yaw / 2), math.sin(yaw / 2)
    q = np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                  cr * cp * cy + sr * sp * sy])
    return pose_matrix(np.array([x, y, z]), q)


class LocalMapNode(Node):
    def __init__(self) -> None:
        super().__init__("local_map_node")
        p = self.declare_parameter
        p("checkpoint", default_checkpoint(), _describe("the occupancy node's checkpoint: its voxel size and map "
                                                        "defaults"))
        config = checkpoint_config(load_checkpoint(str(self.get_parameter("checkpoint").value)))
        m = config.map
        p("pose_source", "tf", _describe("where each cloud's pose comes from: tf (/tf and /tf_static) or odometry "
                                         "(nav_msgs/Odometry on odometry, with sensor_in_base)"))
        p("map_frame", "", _describe("fixed frame of the map (default: the root of the cloud frame's TF tree, e.g. "
                                     "map or odom; with pose_source odometry, the odometry's header.frame_id)"))
        p("size_xy", float(m.size_m[0]), _describe("window edge around the robot, x and y (m)", 1.0, 1000.0))
        p("size_z", float(m.size_m[2]), _describe("window height (m)", 0.2, 100.0))
        p("z_below", float(m.z_below_m), _describe("window reach below the sensor (m)", 0.0, 100.0))
        p("hit", float(m.hit), _describe("log-odds added where a return lands", 0.01, 10.0))
        p("completion", float(m.completion), _describe("log-odds added where the decoder completes", 0.0, 10.0))
        p("crossed_completion", float(m.crossed_completion),
          _describe("log-odds added where the decoder completes a voxel that a ray of the cloud crossed", -10.0, 10.0))
        p("miss", float(m.miss), _describe("log-odds added where a ray crossed", -10.0, -0.01))
        p("clamp_min", float(m.clamp_min), _describe("lowest log-odds", -20.0, -0.01))
        p("clamp_max", float(m.clamp_max), _describe("highest log-odds", 0.01, 20.0))
        p("decay", float(m.decay), _describe("factor on every log-odds per cloud (1: none)", 0.01, 1.0))
        p("threshold", float(m.threshold), _describe("probability published as occupied", 0.01, 0.99))
        p("bev_z_min", -1.5, _describe("bottom of ~/local_map_grid's height band (m, from the sensor)", -20.0, 20.0))
        p("bev_z_max", 1.0, _describe("top of ~/local_map_grid's height band (m, from the sensor)", -20.0, 20.0))
        p("publish_rate", 2.0, _describe("map publications per second", 0.1, 50.0))
        p("transform_timeout", 0.5, _describe("how long a cloud waits for its pose and its LiDAR cloud (s)", 0.0, 10.0))
        p("sensor_in_base", [0.0] * 6, _describe("with pose_source odometry: x y z roll pitch yaw of the cloud frame "
                                                 "in the odometry's child frame, when they differ (m, rad)"))
        p("num_threads", 1, _describe("torch CPU threads", 1, 256, integer=True))
        p("nice", 19, _describe("added to the niceness of the node's thread at start (the middleware's threads, "
                                "started before, keep theirs): the map yields to every thread of normal priority "
                                "but the occupancy node's model, which runs under SCHED_IDLE by default",
                                0, 19, integer=True))
        g = lambda n: self.get_parameter(n).value
        torch.set_num_threads(int(g("num_threads")))
        if int(g("nice")):
            os.nice(int(g("nice")))
        size = (float(g("size_xy")), float(g("size_xy")), float(g("size_z")))
        self.map_config = config.merged({"map": {
            "size_m": list(size), "z_below_m": float(g("z_below")), "hit": float(g("hit")),
            "completion": float(g("completion")), "crossed_completion": float(g("crossed_completion")),
            "miss": float(g("miss")), "clamp_min": float(g("clamp_min")),
            "clamp_max": float(g("clamp_max")), "decay": float(g("decay")), "threshold": float(g("threshold"))}}).map
        self.map = LocalMap(config.voxel.voxel_size, self.map_config)
        self.map_frame = str(g("map_frame")).lstrip("/")
        self.pose_source = str(g("pose_source"))
        if self.pose_source not in ("tf", "odometry"):
            raise ValueError(f"pose_source {self.pose_source!r}: give tf or odometry")
        self.band = (float(g("bev_z_min")), float(g("bev_z_max")))
        self.timeout_ns = int(float(g("transform_timeout")) * 1e9)
        self.mount = euler_pose(list(g("sensor_in_base")))
        self.poses = PoseBuffer()
        self.base_frame = ""
        self.pending: deque[tuple[int, str, np.ndarray, float]] = deque(maxlen=10)
        self.clouds: dict[tuple[int, str], SerializedCloud] = {}  # (stamp, frame) -> the LiDAR's cloud, decoded when fused
        self.fused = self.rejected = 0
        self.dropped_without = {"pose": 0, "returns": 0}  # answers dropped after transform_timeout, by what lacked
        self.last_problem = ""
        self.fuse_ms: deque[float] = deque(maxlen=100)
        self.returns_received = 0
        self.returns_age_ms: deque[float] = deque(maxlen=100)  # from a LiDAR cloud's stamp to its callback here
        self._changed = False
        self.pub_map = self.create_publisher(PointCloud2, "~/local_map", MAP_QOS)
        self.pub_grid = self.create_publisher(OccupancyGrid, "~/local_map_grid", MAP_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._pose_messages = 0
        if self.pose_source == "tf":
            try:
                from tf2_msgs.msg import TFMessage
            except ImportError as exc:
                raise RuntimeError("pose_source tf needs the tf2_msgs message type, which does not import here: "
                                   "scripts/bootstrap.sh builds it into .venv (a full ROS 2 install has it); or "
                                   "set -p pose_source:=odometry") from exc
            self.create_subscription(TFMessage, "/tf", lambda m: self._on_tf(m, False), TF_LISTENER_QOS)
            self.create_subscription(TFMessage, "/tf_static", lambda m: self._on_tf(m, True), TF_STATIC_QOS)
        else:
            self.create_subscription(Odometry, "odometry", self._on_odometry, QoSProfile(depth=100))
        # serialized (raw=True), parsed without a copy: rclpy's deserializing of a 6.6 MB Ouster cloud into a
        # message takes 2.4 ms, parsing it 0.04 ms (a 2-core AMD Zen 3)
        when_published(self, "points", lambda: self.create_subscription(PointCloud2, "points", self._on_points,
                                                                        RETURNS_QOS, raw=True))
        self.create_subscription(PointCloud2, "/occupancy_node/occupancy", self._on_occupancy, INPUT_QOS, raw=True)
        self.create_timer(1.0 / float(g("publish_rate")), self._publish_map)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(0.1, self._fuse_pending)  # a cloud whose pose never comes is dropped on time
        self.get_logger().info(f"local_map_node ready: {size[0]:g} x {size[1]:g} x {size[2]:g} m window at "
                               f"{' x '.join(f'{v:g}' for v in config.voxel.voxel_size)} m voxels in "
                               f"{self.map_frame!r} ({self.map.nbytes / 1e6:.1f} MB)")

    # ------------------------------------------------------------------ input
    def _on_tf(self, msg, static: bool) -> None:
        topic = "/tf_static" if static else "/tf"
        for tr in msg.transforms:
            t, q = tr.transform.translation, tr.transform.rotation
            trans, rot = (t.x, t.y, t.z), (q.x, q.y, q.z, q.w)
            if not (all(map(math.isfinite, trans + rot)) and sum(v * v for v in rot) > 1e-12):
                self.rejected += 1
                self._problem(f"rejected transform {tr.header.frame_id!r} -> {tr.child_frame_id!r} on {topic}: "
                              f"translation {trans}, rotation {rot}")
                continue
            self.poses.add(tr.header.frame_id, tr.child_frame_id, stamp_ns(tr.header), trans, rot, static=static)
        self._pose_added()

    def _on_odometry(self, msg: Odometry) -> None:
        parent, child = msg.header.frame_id.lstrip("/"), msg.child_frame_id.lstrip("/")
        if self.map_frame and parent != self.map_frame:
            self._problem(f"odometry is in frame {parent!r}, the map in {self.map_frame!r}: set map_frame")
            return
        self.map_frame = parent
        self.base_frame = child
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        self.poses.add(parent, child, stamp_ns(msg.header), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
        self._pose_added()

    def _pose_added(self) -> None:
        self._pose_messages += 1
        if self._pose_messages % 100 == 0:  # bounded memory over hours of /tf at 100 Hz
            newest = self.poses.newest()
            if newest is not None:
                self.poses.forget_before(newest - TF_CACHE_NS)
        self._fuse_pending()

    def _on_points(self, raw: bytes) -> None:
        try:
            msg = parse_cdr_pointcloud2(raw)
        except (WireFormatError, ValueError, OverflowError) as exc:
            self.rejected += 1
            self._problem(f"rejected cloud on {self.resolve_topic_name('points')}: {exc}")
            return
        self.returns_received += 1
        self.returns_age_ms.append((time.time_ns() - msg.header.stamp) / 1e6)
        self.clouds[(msg.header.stamp, msg.header.frame_id.lstrip("/"))] = msg
        # the oldest go beyond RETURNS_HELD, but not one whose answer waits (for its pose, or in line behind
        # another answer): a cloud sent in 64 KB fragments (a driver on Fast DDS's defaults) can come hundreds of
        # ms late, and the answers behind it would otherwise outwait their own clouds here, one after another
        answered = {(stamp, frame) for stamp, frame, _, _ in self.pending}
        unanswered = [k for k in self.clouds if k not in answered]
        for key in unanswered[:max(0, len(unanswered) - RETURNS_HELD)]:
            del self.clouds[key]
        self._fuse_pending()

    def _on_occupancy(self, raw: bytes) -> None:
        msg = None
        try:
            msg = parse_cdr_pointcloud2(raw)
            cloud = decode(msg, list(FIELDS)).points
        except (PointCloudLayoutError, WireFormatError, KeyError, ValueError, OverflowError) as exc:
            self.rejected += 1
            frame = f" (frame {msg.header.frame_id!r})" if msg is not None else ""
            self._problem(f"rejected occupancy cloud{frame}: {exc}; it needs fields {', '.join(FIELDS)} "
                          "(occupancy_node's ~/occupancy)")
            return
        completions = cloud[cloud[:, 4] <= 0.5, :3]
        self.pending.append((msg.header.stamp, msg.header.frame_id.lstrip("/"), completions, time.monotonic()))
        self._fuse_pending()

    def _fuse_pending(self) -> None:
        """Fuse the waiting answers in order while their poses and returns are there; drop the oldest once it
        waited longer than ``transform_timeout``. In order, so that two map nodes given the same answers build the
        same map whatever the timing; the clouds of the answers that wait stay held meanwhile (``_on_points``)."""
        while self.pending:
            stamp, frame, completions, arrived = self.pending[0]
            raw, missing = self.clouds.get((stamp, frame)), ""
            if raw is None:
                missing = "returns"
                problem = (f"no cloud of frame {frame!r} at stamp {stamp / 1e9:.3f} on "
                           f"{self.resolve_topic_name('points')}: the map fuses a cloud's returns with the "
                           "occupancy node's completions of it (remap points to the occupancy node's input)")
            else:
                try:
                    pose = self._sensor_pose(frame, stamp)
                except PoseLookupError as exc:
                    missing = "pose"
                    problem = (f"no pose of {frame!r} in {self.map_frame or 'the root of its TF tree'!r} at stamp "
                               f"{stamp / 1e9:.3f}: {exc}")
            if missing:
                if (time.monotonic() - arrived) * 1e9 < self.timeout_ns:
                    return
                self.pending.popleft()
                self.dropped_without[missing] += 1
                self._problem(f"{problem}; the cloud is dropped and the map left as it was")
                continue
            self.pending.popleft()
            del self.clouds[(stamp, frame)]
            try:
                # the buffer itself where x, y, z lead each point (no copy of a multi-MB cloud), else decoded
                returns = xyz_rows(raw)
                if returns is None:
                    returns = decode(raw, ["x", "y", "z"], drop_zeros=True).points
            except (PointCloudLayoutError, KeyError, ValueError) as exc:
                self.rejected += 1
                self._problem(f"rejected cloud on {self.resolve_topic_name('points')} (frame {frame!r}): {exc}")
                continue
            t0 = time.perf_counter()
            self.map.fuse(returns, completions, pose)
            self.fuse_ms.append((time.perf_counter() - t0) * 1e3)
            self.fused += 1
            self._changed = True

    def _sensor_pose(self, frame: str, stamp: int) -> np.ndarray:
        """(4, 4) pose of the cloud frame in the map frame at ``stamp`` ns."""
        if self.pose_source == "tf":
            if not len(self.poses):
                raise PoseLookupError("no transform received yet on /tf or /tf_static")
            if not self.map_frame and not self.poses.moves(frame):
                # only /tf_static reaches it so far: its root is the robot's base, not a fixed frame
                raise PoseLookupError(f"frame {frame!r} is reached by static transforms only (its tree's root is "
                                      f"{self.poses.root(frame)!r}); waiting for /tf to place it in a fixed frame "
                                      "(or set map_frame)")
            target = self.map_frame or self.poses.root(frame)
            pose = self.poses.relative(target, frame, stamp)
            self.map_frame = target  # the default, the root of the cloud's tree, holds from the first cloud on
            return pose
        if not self.base_frame:
            raise PoseLookupError(f"no odometry received yet on {self.resolve_topic_name('odometry')}")
        base = self.poses.lookup(self.base_frame, stamp)
        return base if frame == self.base_frame else base @ self.mount

    def _problem(self, text: str) -> None:
        self.last_problem = text
        self.get_logger().warning(text, throttle_duration_sec=2.0)

    # ------------------------------------------------------------------ output
    def _publish_map(self) -> None:
        if not self._changed:
            return
        self._changed = False
        now = self.get_clock().now()
        header = messages.header_of(now.nanoseconds, self.map_frame)
        xyz, prob, cells, origin = self.map.read(*self.band)
        self.pub_map.publish(messages.xyz_cloud(xyz, header, probability=prob))
        self.pub_grid.publish(messages.occupancy_grid(cells, float(self.map.voxel_size[0]), origin, header))

    def _publish_diagnostics(self) -> None:
        level = DiagnosticStatus.WARN if self.last_problem else DiagnosticStatus.OK
        values = {"fused": self.fused, "returns_received": self.returns_received,
                  "returns_age_ms_p50": messages.quantile_text(self.returns_age_ms, 0.5, empty=""),
                  "returns_age_ms_p99": messages.quantile_text(self.returns_age_ms, 0.99, empty=""),
                  "dropped_without_pose": self.dropped_without["pose"],
                  "dropped_without_returns": self.dropped_without["returns"], "rejected": self.rejected,
                  "waiting": len(self.pending), "fuse_time_ms_p50": messages.quantile_text(self.fuse_ms, 0.5, empty=""),
                  "map_bytes": self.map.nbytes, "map_frame": self.map_frame}
        self.pub_diag.publish(messages.diagnostics("occmae: local_map_node", self.get_fully_qualified_name(), level,
                                                   self.last_problem or "ok", values, self.get_clock().now().to_msg()))


def main(args=None) -> None:
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.ALL)
    node = None
    try:
        node = LocalMapNode()
        rclpy.spin(node)
    except BaseException as exc:
        if not _shut_down_by_signal(exc):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
