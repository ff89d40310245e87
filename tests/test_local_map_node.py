"""local_map_node with real rclpy in its own process: a LiDAR return lands where the odometry and the mount put
it, in metres; the ray's voxels read free; the occupancy node's completion of the same cloud is known, not yet
occupied; a late subscriber gets the last map; an answer without a pose, or without its LiDAR cloud, leaves the
map as it was and says why; so do a malformed answer and a cloud cut short."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import OccupancyGrid, Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from occmae_core.pointcloud2 import decode  # noqa: E402
from occmae_ros import messages  # noqa: E402
from occmae_ros.live_run import stop_process  # noqa: E402
from tests.ros_helpers import wait  # noqa: E402

BIN = os.path.dirname(sys.executable)
LATCHED = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
YAW = math.radians(30.0)
BASE_XYZ = np.array([10.0, -3.0, 0.5])
MOUNT = [1.0, 0.0, 1.5, 0.0, 0.0, 0.0]  # the lidar 1 m ahead of and 1.5 m above base_link
START_NS = 1_700_000_000_000_000_000


def odometry(stamp_ns: int) -> Odometry:
    msg = Odometry(header=messages.header_of(stamp_ns, "odom"), child_frame_id="base_link")
    p = msg.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in BASE_XYZ)
    p.orientation.z, p.orientation.w = math.sin(YAW / 2), math.cos(YAW / 2)
    return msg


def sensor_to_odom(xyz: np.ndarray) -> np.ndarray:
    """By hand: the mount (a translation), then the base's yaw and position."""
    c, s = math.cos(YAW), math.sin(YAW)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (xyz + np.array(MOUNT[:3])) @ rot.T + BASE_XYZ


class Client:
    def __init__(self):
        self.node = rclpy.create_node(f"map_test_{os.getpid()}")
        self.maps: list[PointCloud2] = []
        self.grids: list[OccupancyGrid] = []
        self.diag: list[DiagnosticArray] = []
        self.lock = threading.Lock()
        self.subscribe(self.maps, self.grids)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diag.append, RELIABLE)
        self.pub_odom = self.node.create_publisher(Odometry, "/odometry", RELIABLE)
        self.pub_occ = self.node.create_publisher(PointCloud2, "/occupancy_node/occupancy", RELIABLE)
        self.pub_points = self.node.create_publisher(PointCloud2, "/points", RELIABLE)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def subscribe(self, maps: list, grids: list) -> None:
        self.node.create_subscription(PointCloud2, "/local_map_node/local_map", maps.append, LATCHED)
        self.node.create_subscription(OccupancyGrid, "/local_map_node/local_map_grid", grids.append, LATCHED)

    def diag_values(self) -> dict[str, str]:
        for msg in reversed(self.diag):
            for st in msg.status:
                if st.name == "occmae: local_map_node":
                    return {kv.key: kv.value for kv in st.values} | {"message": st.message}
        return {}

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def lidar_cloud(stamp_ns: int, xyz: np.ndarray) -> PointCloud2:
    return messages.xyz_cloud(xyz.astype(np.float32), messages.header_of(stamp_ns, "lidar"))


def occupancy_cloud(stamp_ns: int, xyz: np.ndarray, observed: np.ndarray) -> PointCloud2:
    return messages.xyz_cloud(xyz.astype(np.float32), messages.header_of(stamp_ns, "lidar"),
                              probability=np.ones(len(xyz), np.float32), observed=observed.astype(np.float32))


@pytest.fixture(scope="module")
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def test_the_map_holds_the_voxel_where_odometry_and_mount_put_it(ros):
    proc = subprocess.Popen([os.path.join(BIN, "local_map_node"), "--ros-args", "-r", "odometry:=/odometry",
                             "-p", "pose_source:=odometry", "-p", f"sensor_in_base:={MOUNT}", "-p", "publish_rate:=10.0",
                             "-p", "transform_timeout:=0.3"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = Client()
    try:
        assert wait(lambda: client.diag_values(), 60), stop_process(proc)[-3000:]
        # a wall return 8.2 m ahead and 2.2 m to the left of the lidar, 0.3 m below it
        target = np.array([[8.2, 2.2, -0.3]])
        for k in range(3):  # odometry before and after the cloud's stamp: the pose interpolates
            client.pub_odom.publish(odometry(START_NS + k * 50_000_000))
        time.sleep(0.3)
        # the LiDAR's cloud (its return, and a zero point as older Ouster drivers write for no return), then the
        # occupancy node's answer: the return, and a completion a metre beyond it
        client.pub_points.publish(lidar_cloud(START_NS + 50_000_000, np.vstack([target, np.zeros((1, 3))])))
        time.sleep(0.1)
        completed = target + np.array([[1.0, 0.0, 0.0]])
        client.pub_occ.publish(occupancy_cloud(START_NS + 50_000_000, np.vstack([target, completed]),
                                               np.array([True, False])))
        assert wait(lambda: client.maps and client.maps[-1].width > 0 and client.grids), client.diag_values()
        cloud = client.maps[-1]
        assert cloud.header.frame_id == "odom"
        got = decode(cloud, ["x", "y", "z", "probability"]).points
        want = sensor_to_odom(target)[0]
        assert len(got) == 1
        # the voxel holding the return: its centre within half a voxel (0.4 x 0.4 x 0.2 m) of the return
        assert np.all(np.abs(got[0, :3] - want) <= np.array([0.2, 0.2, 0.1]) + 1e-4), (got, want)
        assert got[0, 3] == pytest.approx(1 / (1 + math.exp(-0.85)), abs=1e-4)
        grid = client.grids[-1]
        assert grid.header.frame_id == "odom" and grid.info.resolution == pytest.approx(0.4)
        cells = np.array(grid.data, np.int8).reshape(grid.info.height, grid.info.width)

        def cell(xy):
            ix = int((xy[0] - grid.info.origin.position.x) // 0.4)
            iy = int((xy[1] - grid.info.origin.position.y) // 0.4)
            return cells[iy, ix]

        assert cell(want) == 100
        sensor = sensor_to_odom(np.zeros((1, 3)))[0]
        assert cell(sensor + 0.5 * (want - sensor)) == 0  # half way along the ray: free
        behind = sensor + 1.5 * (want - sensor)
        assert cell(behind) == -1  # beyond the return: nothing saw it
        mirrored = sensor_to_odom(target * np.array([1.0, -1.0, 1.0]))[0]
        assert cell(mirrored) == -1
        assert cell(sensor_to_odom(completed)[0]) == 0  # one completion is known, not occupied (it needs four)
        assert cell(sensor) == 0  # the rays start there; the zero point is no return, so no hit there

        # a subscriber that comes later gets the last map (TRANSIENT_LOCAL)
        late_maps, late_grids = [], []
        client.subscribe(late_maps, late_grids)
        assert wait(lambda: late_maps and late_grids, 10)
        assert late_maps[-1].width == 1

        # a cloud 5 s after the last odometry: no pose; dropped after the timeout, named, the map as it was
        late = START_NS + 5_000_000_000
        client.pub_points.publish(lidar_cloud(late, np.array([[-6.0, -4.0, 0.0]])))
        client.pub_occ.publish(occupancy_cloud(late, np.array([[-6.0, -4.0, 0.0]]), np.array([True])))
        assert wait(lambda: client.diag_values().get("dropped_without_pose") == "1", 15), client.diag_values()
        values = client.diag_values()
        assert "'lidar'" in values["message"] and "'odom'" in values["message"], values
        assert values["fused"] == "1"
        # an answer whose LiDAR cloud never came (a pose is there): dropped after the timeout, the topic named
        client.pub_occ.publish(occupancy_cloud(START_NS + 75_000_000, np.array([[-6.0, -4.0, 0.0]]),
                                               np.array([True])))
        assert wait(lambda: client.diag_values().get("dropped_without_returns") == "1", 15), client.diag_values()
        values = client.diag_values()
        assert "/points" in values["message"] and values["fused"] == "1", values
        # bad input, each named, the node alive and the map as it was: an answer without the observed field, and
        # a LiDAR cloud cut short in transport (the serialized bytes as they came)
        client.pub_occ.publish(messages.xyz_cloud(np.array([[3.0, 1.0, 0.0]], np.float32),
                                                  messages.header_of(START_NS + 80_000_000, "lidar"),
                                                  probability=np.ones(1, np.float32)))
        assert wait(lambda: client.diag_values().get("rejected") == "1", 15), client.diag_values()
        assert "'observed'" in client.diag_values()["message"], client.diag_values()
        from rclpy.serialization import serialize_message

        whole = serialize_message(lidar_cloud(START_NS + 90_000_000, np.ones((40, 3))))
        client.pub_points.publish(whole[: len(whole) // 2])
        assert wait(lambda: client.diag_values().get("rejected") == "2", 15), client.diag_values()
        assert "/points" in client.diag_values()["message"], client.diag_values()
        time.sleep(0.5)
        assert decode(client.maps[-1], ["x", "y", "z"]).points.shape == (1, 3)
        assert proc.poll() is None
    finally:
        client.close()
        out = stop_process(proc)
    assert "Traceback" not in out, out[-3000:]
