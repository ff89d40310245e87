"""The robot's TF tree: tf2_msgs built from its definition is Jazzy's own type; local_map_node places returns by
/tf and /tf_static through a chain with a moving mount, in metres; a gap in /tf drops the cloud and says where;
the bag player republishes a bag's transforms (read back by the real ``ros2 topic echo``); the planner grid's
height band at its edges; and the sample bag gives the same map with TF as with the Odometry route."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
tf2_msgs = pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs is built by scripts/bootstrap.sh")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import TransformStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from occmae_core.pointcloud2 import decode  # noqa: E402
from occmae_ros import messages  # noqa: E402
from occmae_ros.live_run import stop_process  # noqa: E402
from tests.ros_helpers import wait  # noqa: E402

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
JAZZY_TFMESSAGE = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
LATCHED = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE, durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE)
START_NS = 1_700_000_000_000_000_000
VOXEL = np.array([0.4, 0.4, 0.2])


@pytest.fixture(scope="module")
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def test_the_built_tf2_msgs_is_jazzys_type(ros):
    prefixes = os.environ.get("AMENT_PREFIX_PATH", sys.prefix).split(os.pathsep)
    found = [Path(p) / "share" / "tf2_msgs" / "msg" / "TFMessage.json" for p in prefixes]
    desc = json.loads(next(f for f in found if f.is_file()).read_text())
    assert desc["type_hashes"][0] == {"type_name": "tf2_msgs/msg/TFMessage", "hash_string": JAZZY_TFMESSAGE}
    node = rclpy.create_node(f"tf_hash_{os.getpid()}")
    try:
        node.create_publisher(tf2_msgs.TFMessage, "/tf_hash_check", 1)
        [info] = node.get_publishers_info_by_topic("/tf_hash_check")
        assert str(info.topic_type_hash) == JAZZY_TFMESSAGE  # what a real robot's tf2 matches on the wire
    finally:
        node.destroy_node()


def yaw_matrix(yaw: float, xyz) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    m[:3, 3] = xyz
    return m


def transform(parent: str, child: str, stamp: int, m: np.ndarray) -> TransformStamped:
    from occmae_core.sources.poses import matrix_to_quat

    tr = TransformStamped(header=messages.header_of(stamp, parent), child_frame_id=child)
    tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z = (float(v) for v in m[:3, 3])
    q = matrix_to_quat(m[:3, :3])
    tr.transform.rotation.x, tr.transform.rotation.y, tr.transform.rotation.z, tr.transform.rotation.w = map(float, q)
    return tr


# the robot drives along x at 2 m/s turning 0.1 rad/s; its LiDAR sits on a mount 1.0 m ahead, 0.3 m left and
# 1.6 m up that turns 0.5 rad/s (a scanning head); /tf_static puts base_footprint under base_link
def base_in_odom(t: float) -> np.ndarray:
    return yaw_matrix(0.1 * t, [2.0 * t, 0.0, 0.0])


def lidar_in_base(t: float) -> np.ndarray:
    return yaw_matrix(0.5 * t, [1.0, 0.3, 1.6])


FOOTPRINT = yaw_matrix(0.0, [0.0, 0.0, -0.2])  # base_footprint in base_link


def wall_in_odom() -> np.ndarray:
    """Points of a wall at x = 14 m, y from -3 to 7 m, z from 0.2 to 2.6 m: on voxel centres, so that the voxel
    holding each is unambiguous."""
    ys = np.arange(-3.2, 6.8, 0.4) + 0.2
    zs = np.arange(0.2, 2.6, 0.2) + 0.1
    y, z = np.meshgrid(ys, zs)
    return np.stack([np.full(y.size, 14.2), y.ravel(), z.ravel()], axis=1)


class Client:
    def __init__(self):
        self.node = rclpy.create_node(f"tf_test_{os.getpid()}")
        self.maps: list[PointCloud2] = []
        self.diag: list[DiagnosticArray] = []
        self.node.create_subscription(PointCloud2, "/local_map_node/local_map", self.maps.append, LATCHED)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diag.append, RELIABLE)
        self.pub_tf = self.node.create_publisher(tf2_msgs.TFMessage, "/tf", RELIABLE)
        self.pub_static = self.node.create_publisher(tf2_msgs.TFMessage, "/tf_static", LATCHED)
        self.pub_occ = self.node.create_publisher(PointCloud2, "/occupancy_node/occupancy", RELIABLE)
        self.pub_points = self.node.create_publisher(PointCloud2, "/points", RELIABLE)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def diag_values(self) -> dict[str, str]:
        for msg in reversed(self.diag):
            for st in msg.status:
                if st.name == "occmae: local_map_node":
                    return {kv.key: kv.value for kv in st.values} | {"message": st.message}
        return {}

    def send_tf(self, t: float) -> None:
        stamp = START_NS + int(t * 1e9)
        self.pub_tf.publish(tf2_msgs.TFMessage(transforms=[
            transform("odom", "base_link", stamp, base_in_odom(t)), transform("base_link", "lidar", stamp,
                                                                               lidar_in_base(t))]))

    def send_cloud(self, t: float, xyz: np.ndarray) -> None:
        header = messages.header_of(START_NS + int(t * 1e9), "lidar")
        self.pub_points.publish(messages.xyz_cloud(xyz.astype(np.float32), header))
        time.sleep(0.05)
        self.pub_occ.publish(messages.xyz_cloud(xyz.astype(np.float32), header, probability=np.ones(len(xyz), np.float32),
                                                observed=np.ones(len(xyz), np.float32)))

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def map_node(transform_timeout: float) -> tuple[subprocess.Popen, Client]:
    """local_map_node on its defaults (poses from TF) in its own process, and a client once the node is up."""
    proc = subprocess.Popen([str(BIN / "local_map_node"), "--ros-args", "-p", "publish_rate:=10.0",
                             "-p", f"transform_timeout:={transform_timeout}"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    client = Client()
    if not wait(lambda: client.diag_values(), 60):
        client.close()
        pytest.fail(stop_process(proc)[-3000:])
    return proc, client


def test_a_moving_mount_on_tf_puts_every_return_where_it_lies_and_a_gap_drops_the_cloud(ros):
    proc, client = map_node(0.3)
    try:
        client.pub_static.publish(tf2_msgs.TFMessage(transforms=[transform("base_link", "base_footprint", START_NS,
                                                                           FOOTPRINT)]))
        wall = wall_in_odom()
        times = [0.0, 0.5, 1.0, 1.5, 2.0]
        for t in np.arange(-0.1, 2.15, 0.05):  # /tf at 20 Hz around every cloud
            client.send_tf(float(t))
        time.sleep(0.3)
        for k, t in enumerate(times):  # one at a time: the node fuses the newest answer (depth 1), as it should
            lidar = base_in_odom(t) @ lidar_in_base(t)  # the LiDAR's pose in odom through the chain
            local = (wall - lidar[:3, 3]) @ lidar[:3, :3]  # the wall's points in the LiDAR's frame at t
            client.send_cloud(t, local)
            assert wait(lambda: client.diag_values().get("fused") == str(k + 1), 20), client.diag_values()
        assert wait(lambda: client.maps and client.maps[-1].header.frame_id == "odom" and client.maps[-1].width > 0)
        time.sleep(0.5)
        got = decode(client.maps[-1], ["x", "y", "z"]).points.astype(np.float64)
        # each map voxel holds a wall point: its centre within half a voxel of one (the map's lattice is odom's)
        near = np.abs(got[:, None, :] - wall[None, :, :]) <= VOXEL / 2 + 1e-3
        assert near.all(axis=2).any(axis=1).all(), got[~near.all(axis=2).any(axis=1)][:5]
        assert len(got) >= 0.9 * len(wall)  # and the wall is there, nearly whole
        # a mount taken as fixed at its first pose would have put the last cloud's wall metres away
        stale = base_in_odom(2.0) @ lidar_in_base(0.0)
        lidar = base_in_odom(2.0) @ lidar_in_base(2.0)
        moved = ((wall - lidar[:3, 3]) @ lidar[:3, :3]) @ stale[:3, :3].T + stale[:3, 3]
        assert np.linalg.norm(moved - wall, axis=1).min() > 2.0

        # a transform that is no transform (a zero quaternion, a NaN) is rejected and named; the node goes on
        bad = transform("odom", "base_link", START_NS + 3_000_000_000, base_in_odom(2.0))
        bad.transform.rotation.x = bad.transform.rotation.y = bad.transform.rotation.z = bad.transform.rotation.w = 0.0
        nan = transform("base_link", "lidar", START_NS + 3_000_000_000, lidar_in_base(2.0))
        nan.transform.translation.x = float("nan")
        client.pub_tf.publish(tf2_msgs.TFMessage(transforms=[bad, nan]))
        assert wait(lambda: client.diag_values().get("rejected") == "2", 15), client.diag_values()
        assert "rejected transform 'base_link' -> 'lidar' on /tf" in client.diag_values()["message"]
        # a gap: /tf stops at 2.1 s, a cloud at 4.0 s waits transform_timeout, then is dropped and named
        client.send_cloud(4.0, np.array([[5.0, 1.0, 0.0]]))
        assert wait(lambda: client.diag_values().get("dropped_without_pose") == "1", 15), client.diag_values()
        message = client.diag_values()["message"]
        assert "'lidar'" in message and "'odom'" in message and "stamp 1700000004.000" in message, message
        assert "1900 ms after the newest transform" in message, message
        assert client.diag_values()["fused"] == str(len(times)) and proc.poll() is None
    finally:
        client.close()
        out = stop_process(proc)
    assert "Traceback" not in out, out[-3000:]


def test_a_lookup_from_a_frame_below_the_root_goes_through_their_common_root():
    from occmae_core.sources.poses import PoseBuffer, PoseLookupError, matrix_to_quat

    buf = PoseBuffer()
    map_odom = yaw_matrix(0.7, [100.0, -40.0, 0.0])  # localization: odom in map
    for t in (0.0, 1.0):
        stamp = START_NS + int(t * 1e9)
        for parent, child, m in (("map", "odom", map_odom), ("odom", "base_link", base_in_odom(t)),
                                 ("base_link", "lidar", lidar_in_base(t))):
            buf.add(parent, child, stamp, m[:3, 3], matrix_to_quat(m[:3, :3]))
    t = 0.5
    want = base_in_odom(t) @ lidar_in_base(t)  # lidar in odom; interpolation of each edge is exact here:
    got = buf.relative("odom", "lidar", START_NS + int(t * 1e9))  # constant rates, halfway in yaw and position
    np.testing.assert_allclose(got[:3, 3], want[:3, 3], atol=0.02)  # (the turning base's path is an arc)
    np.testing.assert_allclose(got[:3, :3], want[:3, :3], atol=1e-9)
    np.testing.assert_allclose(buf.relative("map", "lidar", START_NS + int(t * 1e9)), map_odom @ got, atol=1e-9)
    buf.add("world", "other", START_NS, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    with pytest.raises(PoseLookupError, match="in no common tree"):
        buf.relative("other", "lidar", START_NS)
    # a mount known only from /tf_static is part of the robot: no fixed frame places it yet
    static = PoseBuffer()
    static.add("base_link", "velodyne", START_NS, [0.27, 0.0, 1.73], [0.0, 0.0, 0.0, 1.0], static=True)
    assert not static.moves("velodyne") and static.root("velodyne") == "base_link"
    static.add("map", "base_link", START_NS, [5.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    assert static.moves("velodyne") and static.root("velodyne") == "map" and buf.moves("lidar")


def test_the_planner_grid_height_band_at_its_edges_in_metres():
    from occmae_core.config import preset
    from occmae_core.local_map import LocalMap

    cfg = preset("realtime")
    pose = yaw_matrix(0.3, [4.0, -2.0, 1.7])  # the sensor 1.7 m up, turned: the band is relative to it
    m = LocalMap(tuple(cfg.voxel.voxel_size), cfg.map)
    m.fuse(np.array([[6.0, 1.0, -0.5]], np.float32), np.zeros((0, 3), np.float32), pose)
    nz = m.shape[0]
    centres = m.lower[2] + (np.arange(nz) + 0.5) * m.voxel_size[2] - m.sensor_xyz[2]  # voxel centres from the sensor
    z_min, z_max = float(centres[10]), float(centres[30])  # the band's edges on voxel centres: inclusive
    # (x, y) on cell centres of the fixed frame's 0.4 m lattice, z above the sensor
    columns = {"top inside": (7.0, 3.0, z_max), "top outside": (9.0, -3.0, z_max + 0.2),
               "bottom inside": (11.0, 2.2, z_min), "bottom outside": (8.2, 5.0, z_min - 0.2)}
    world = {}
    for name, (x, y, z) in columns.items():  # a return at that height above (x, y), in the fixed frame
        world[name] = np.array([x, y, m.sensor_xyz[2] + z])
    local = (np.stack(list(world.values())) - pose[:3, 3]) @ pose[:3, :3]
    m.fuse(local.astype(np.float32), np.zeros((0, 3), np.float32), pose)
    _, _, cells, origin = m.read(z_min, z_max)

    def cell(p):
        return cells[int((p[1] - origin[1]) // m.voxel_size[1]), int((p[0] - origin[0]) // m.voxel_size[0])]

    assert cell(world["top inside"]) == 100 and cell(world["bottom inside"]) == 100
    assert cell(world["top outside"]) != 100 and cell(world["bottom outside"]) != 100
    # the same returns in a band a voxel and a bit wider each way: all four occupied
    _, _, cells, origin = m.read(z_min - 0.25, z_max + 0.25)
    assert all(cell(p) == 100 for p in world.values())


def _write_tf_bag(path: Path) -> Path:
    from occmae_core.pointcloud2 import encode
    from occmae_core.sources.writer import BagWriter

    with BagWriter(path) as w:
        w.write_transforms("/tf_static", START_NS, [("base_link", "lidar", np.array([0.5, 0.0, 1.8]),
                                                     np.array([0.0, 0.0, 0.0, 1.0]))])
        for i in range(20):
            stamp = START_NS + i * 100_000_000
            w.write_transforms("/tf", stamp, [("map", "base_link", np.array([0.3 * i, 1.0, 0.0]),
                                               np.array([0.0, 0.0, 0.0, 1.0]))])
            w.write_cloud("/points", encode({"x": np.ones(3, np.float32), "y": np.zeros(3, np.float32),
                                             "z": np.zeros(3, np.float32)}), stamp, "lidar")
    return path


@pytest.mark.long
def test_bag_player_republishes_the_bags_tf_for_ros2_topic_echo(ros, ros2cli, tmp_path):
    bag = _write_tf_bag(tmp_path / "tf_bag")
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix, PYTHONPATH=str(ros2cli),
               PATH=f"{ros2cli / 'bin'}:{os.environ['PATH']}")
    player = subprocess.Popen([str(BIN / "bag_player"), "--ros-args", "-p", f"bag:={bag}", "-p", "loop:=true",
                               "-p", "rate:=0.5"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        echo = [sys.executable, str(ros2cli / "bin" / "ros2"), "topic", "echo", "--once", "--no-daemon"]
        dynamic = subprocess.run(echo + ["/tf", "tf2_msgs/msg/TFMessage"], env=env, capture_output=True, text=True,
                                 timeout=120)
        assert "frame_id: map" in dynamic.stdout and "child_frame_id: base_link" in dynamic.stdout, \
            dynamic.stdout[-2000:] + dynamic.stderr[-2000:]
        static = subprocess.run(echo + ["/tf_static", "tf2_msgs/msg/TFMessage", "--qos-durability",
                                        "transient_local", "--qos-reliability", "reliable"], env=env,
                                capture_output=True, text=True, timeout=120)
        assert "child_frame_id: lidar" in static.stdout and "z: 1.8" in static.stdout, \
            static.stdout[-2000:] + static.stderr[-2000:]
    finally:
        out = stop_process(player)
    assert "Traceback" not in out, out[-3000:]


def kitti_bag(sequence: Path, out: Path) -> Path:
    """A real KITTI drive as a rosbag2 bag: its LiDAR poses as /tf (map -> base_link) behind a velodyne mount
    1.73 m above and 0.27 m ahead of base_link on /tf_static, its scans on /velodyne_points."""
    from occmae_core.pointcloud2 import encode
    from occmae_core.sources.kitti import KittiSequence
    from occmae_core.sources.poses import matrix_to_quat
    from occmae_core.sources.writer import BagWriter

    mount = yaw_matrix(0.0, [0.27, 0.0, 1.73])
    seq = KittiSequence(sequence)
    with BagWriter(out) as w:
        w.write_transforms("/tf_static", START_NS, [("base_link", "velodyne", mount[:3, 3], np.array([0, 0, 0, 1.0]))])
        for i, f in enumerate(seq.frames()):
            stamp = START_NS + i * 100_000_000
            base = f.pose @ np.linalg.inv(mount)
            w.write_transforms("/tf", stamp, [("map", "base_link", base[:3, 3], matrix_to_quat(base[:3, :3]))])
            w.write_cloud("/velodyne_points", encode({c: f.points[:, k] for k, c in enumerate(f.channels)}), stamp,
                          "velodyne")
    return out


@pytest.fixture(params=["sample_vlp16", "kitti_02"])
def drive_bag(request, tmp_path) -> Path:
    if request.param == "sample_vlp16":
        return ROOT / "bags" / "sample_vlp16"
    realdata = request.getfixturevalue("realdata")
    return kitti_bag(realdata / "kitti_odometry" / "sequences" / request.param[-2:], tmp_path / request.param)


@pytest.mark.long
def test_a_drive_gives_the_same_map_by_tf_as_by_odometry(ros, drive_bag):
    """bag_player + occupancy_node + two local_map_nodes on the sample bag and on the held-out real drive 02 (held-out
    drive 04 is, like it, ten scans of a nearly straight road, and turns less): one placing clouds by the bag's /tf and
    /tf_static (the default, no pose parameter), one by the player's ~/odometry."""
    from occmae_core.sources import Bag

    from occmae_ros.dds_profile import bundled_profile

    sample = drive_bag
    with Bag(sample) as bag:
        clouds = bag.pointcloud_topic().count
    # occmae's Fast DDS profile on every side: 2 MB clouds whole (best effort over UDP fragments loses some on a
    # loaded machine, and a cloud one map node lost would make the maps differ for a reason other than poses)
    env = {**os.environ, "FASTRTPS_DEFAULT_PROFILES_FILE": str(bundled_profile())}
    procs = [subprocess.Popen([str(BIN / "occupancy_node"), "--ros-args", "-r", "points:=/points",
                               "-p", "publish_features:=false"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env=env)]
    for name, extra in (("map_tf", []), ("map_odom", ["-r", "odometry:=/bag_player/odometry",
                                                       "-p", "pose_source:=odometry"])):
        procs.append(subprocess.Popen([str(BIN / "local_map_node"), "--ros-args", "-r", f"__node:={name}",
                                       "-r", "points:=/points", "-p", "publish_rate:=5.0", "-p", "nice:=0", *extra],
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env))
    node = rclpy.create_node(f"tf_sample_{os.getpid()}")
    maps: dict[str, list] = {"map_tf": [], "map_odom": []}
    fused: dict[str, str] = {}
    details: dict[str, dict] = {}  # each map node's last diagnostics, for the failure message
    for name, got in maps.items():
        node.create_subscription(PointCloud2, f"/{name}/local_map", got.append, LATCHED)

    def on_diag(msg):
        for st in msg.status:
            if st.name == "occmae: local_map_node":
                values = {kv.key: kv.value for kv in st.values}
                fused[st.hardware_id.strip("/")] = values.get("fused", "")
                details[st.hardware_id.strip("/")] = {**values, "message": st.message}
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, RELIABLE)
    answers: set[int] = set()  # the occupancy node's answers (it may skip a cloud on a loaded machine)
    node.create_subscription(PointCloud2, "/occupancy_node/occupancy",
                             lambda m: answers.add(m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec), RELIABLE)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    warm = node.create_publisher(PointCloud2, "/points", RELIABLE)  # the occupancy node subscribes once it sees one
    try:
        assert wait(lambda: node.count_subscribers("/points") >= 3 and len(fused) == 2, 120), \
            [stop_process(p)[-1500:] for p in procs]
        # slowly, the map nodes at normal priority: both fuse every answer (each keeps only the newest, and
        # skipping different ones on a loaded machine would make their maps differ for a reason other than poses)
        rate = 0.2 if clouds > 10 else 0.1  # the real drives' 120k-point clouds: one a second
        player = subprocess.run([str(BIN / "bag_player"), "--ros-args", "-p", f"bag:={sample}", "-p", f"rate:={rate}",
                                 "-p", "output_topic:=/points", "-p", "min_subscribers:=3"],  # the three nodes
                                capture_output=True, text=True, timeout=300, env=env)
        assert player.returncode == 0, player.stderr[-2000:]
        assert wait(lambda: fused.get("map_tf") == fused.get("map_odom") == str(len(answers)), 30), (details, len(answers))
        assert len(answers) >= clouds // 2, (len(answers), clouds)
        time.sleep(1.0)
        a, b = maps["map_tf"][-1], maps["map_odom"][-1]
        assert a.header.frame_id == b.header.frame_id == "map"
        pa, pb = (decode(m, ["x", "y", "z", "probability"]).points for m in (a, b))
        assert len(pa) > 1000
        order = lambda p: p[np.lexsort(p[:, :3].T)]  # noqa: E731
        np.testing.assert_array_equal(order(pa), order(pb))  # voxel for voxel, probability for probability
    finally:
        executor.shutdown()
        node.destroy_node()
        outs = [stop_process(p) for p in procs]
    assert not any("Traceback" in o for o in outs), [o[-2000:] for o in outs]


@pytest.mark.long
def test_the_sample_with_map_fills_the_local_map_from_the_bags_tf(tmp_path):
    """`scripts/run_sample.sh --map` (the live run it ends in): bag_player + occupancy_node + local_map_node on the
    sample bag, no pose parameter; the map fuses the answered clouds in the bag's fixed frame, none without a pose."""
    res = subprocess.run([sys.executable, "-m", "occmae_ros.live_run", str(ROOT / "bags" / "sample_vlp16"), "--map",
                          "--png", str(tmp_path / "last.png"), "--json", str(tmp_path / "run.json")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    s = json.loads((tmp_path / "run.json").read_text())
    m = s["local_map"]
    assert m["map_frame"] == "map" and m["dropped_without_pose"] == "0", m
    # every cloud has its pose; on a loaded machine the map node may skip an answer (it fuses the newest)
    assert s["frames_answered"] >= 3 and int(m["fused"]) >= min(3, s["frames_answered"]), (m, s["frames_answered"])
    assert s["local_map_voxels"] > 1000 and s["local_map_grid_known_cells"] > 1000, s
    assert "local map: " in res.stdout and "clouds fused in frame 'map'" in res.stdout, res.stdout


def test_a_map_frame_by_default_waits_for_a_moving_transform(ros):
    """The mount arrives first (/tf_static is latched, /tf is not): a cloud then reaches only base_link, which is
    no fixed frame. It waits for /tf and is fused in the tree's real root, map."""
    proc, client = map_node(3.0)
    try:
        client.pub_static.publish(tf2_msgs.TFMessage(transforms=[transform("base_link", "lidar", START_NS,
                                                                           lidar_in_base(0.0))]))
        time.sleep(0.5)
        client.send_cloud(1.0, np.array([[6.2, 1.4, -0.5]]))
        time.sleep(1.0)  # within transform_timeout: waiting, not fused in base_link
        assert client.diag_values().get("fused") == "0" and not client.maps, client.diag_values()
        for t in (0.9, 1.0, 1.1):
            client.pub_tf.publish(tf2_msgs.TFMessage(transforms=[
                transform("map", "base_link", START_NS + int(t * 1e9), base_in_odom(t))]))
        assert wait(lambda: client.maps and client.maps[-1].width > 0, 15), client.diag_values()
        assert client.maps[-1].header.frame_id == "map"
        assert wait(lambda: client.diag_values().get("fused") == "1", 5), client.diag_values()
    finally:
        client.close()
        out = stop_process(proc)
    assert "Traceback" not in out, out[-3000:]
