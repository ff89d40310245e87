"""The ROS 2 node with real rclpy in separate processes (a private ROS_DOMAIN_ID for the run, see conftest):
the colcon build and ros2-run lookup, real KITTI clouds through the bag player, bad clouds, parameters."""
from __future__ import annotations

import math
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, QoSReliabilityPolicy  # noqa: E402

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import OccupancyGrid  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from occmae_ros.live_run import stop_process  # noqa: E402
from tests.ros_helpers import wait  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)


class Listener:
    """A test-side node that records every message of the node's outputs and can publish clouds."""

    def __init__(self, ns: str = "/occupancy_node"):
        self.node = rclpy.create_node(f"test_listener_{os.getpid()}")
        self.got: dict[str, list] = {k: [] for k in ("occupancy", "grid", "features", "bev", "markers", "diag")}
        self.lock = threading.Lock()
        for key, typ, topic in (("occupancy", PointCloud2, f"{ns}/occupancy"), ("grid", OccupancyGrid, f"{ns}/occupancy_grid"),
                                ("features", PointCloud2, f"{ns}/features"), ("bev", Float32MultiArray, f"{ns}/bev_features"),
                                ("markers", MarkerArray, f"{ns}/occupancy_markers"), ("diag", DiagnosticArray, "/diagnostics")):
            self.node.create_subscription(typ, topic, lambda m, k=key: self._add(k, m), RELIABLE)
        self.pub = self.node.create_publisher(PointCloud2, "/points", RELIABLE)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _add(self, key, msg):
        with self.lock:
            self.got[key].append(msg)

    def count(self, key) -> int:
        with self.lock:
            return len(self.got[key])

    def wait(self, pred, timeout=60.0) -> bool:
        return wait(pred, timeout)

    def quiet(self, seconds: float = 2.0, timeout: float = 60.0) -> bool:
        """Wait until no output has arrived for ``seconds`` (late answers of an earlier test, on a loaded machine)."""
        end = time.time() + timeout
        last = {k: self.count(k) for k in self.got if k != "diag"}
        calm = time.time()
        while time.time() < end:
            time.sleep(0.1)
            now = {k: self.count(k) for k in self.got if k != "diag"}
            if now != last:
                last, calm = now, time.time()
            elif time.time() - calm >= seconds:
                return True
        return False

    def diag_value(self, key: str) -> str | None:
        with self.lock:
            for msg in reversed(self.got["diag"]):
                for st in msg.status:
                    if st.name.startswith("occmae"):
                        return {kv.key: kv.value for kv in st.values}.get(key)
        return None

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture(scope="module")
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def start_node(*params: str) -> subprocess.Popen:
    args = [str(BIN / "occupancy_node"), "--ros-args", "-r", "points:=/points",
            "-p", "publish_bev_features:=true", "-p", "publish_markers:=true", *sum((["-p", p] for p in params), [])]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture(scope="module")
def node(ros):
    # compute_policy normal: the keep_pace test times the node, and under its default SCHED_IDLE the model yields
    # to whatever else the machine runs at normal priority (the other test worker)
    proc = start_node("threshold:=0.3", "compute_policy:=normal")
    listener = Listener()
    ok = listener.wait(lambda: listener.count("diag") > 0, timeout=90)
    if not ok:
        out = stop_process(proc)
        pytest.fail(f"occupancy_node did not come up:\n{out[-3000:]}")
    yield proc, listener
    listener.close()
    stop_process(proc)


def fields_of(msg: PointCloud2) -> list[str]:
    return [f.name for f in msg.fields]


def xyz_of(msg: PointCloud2) -> np.ndarray:
    from occmae_core.pointcloud2 import decode

    return decode(msg, ["x", "y", "z"]).points


@pytest.mark.parametrize("bag, frame", [("bags_ros2/kitti_sequence_velodyne_mcap", "velodyne"),
                                        ("bags_ros2/kitti_object_pclxyzi_sqlite3", "lidar")])
def test_real_clouds_reach_every_output_with_their_stamp_and_frame(node, realdata, bag, frame):
    from occmae_core.sources import iter_frames

    proc, lst = node
    stamps = {f.stamp_ns for f in iter_frames([realdata / bag], fields=[])}
    assert lst.quiet(seconds=5.0)  # the previous bag's last answers may still be on their way
    before = {k: lst.count(k) for k in lst.got}
    player = subprocess.run([str(BIN / "bag_player"), "--ros-args", "-p", f"bag:={realdata / bag}", "-p", "rate:=0.25",
                             "-p", "output_topic:=/points"], capture_output=True, text=True, timeout=120)
    assert player.returncode == 0, player.stderr[-2000:]
    assert lst.wait(lambda: all(lst.count(k) > before[k] for k in ("occupancy", "grid", "features", "bev", "markers")),
                    timeout=60), {k: lst.count(k) - before[k] for k in lst.got}
    time.sleep(1.0)
    with lst.lock:
        new = {k: lst.got[k][before[k]:] for k in ("occupancy", "grid", "features")}
    from occmae_core.config import preset

    pcr = preset("realtime").voxel.point_cloud_range
    for key, msgs in new.items():
        for m in msgs:
            assert m.header.frame_id == frame
            assert m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec in stamps
    occ = new["occupancy"][-1]
    assert fields_of(occ) == ["x", "y", "z", "probability", "observed"] and occ.width > 100
    xyz = xyz_of(occ)
    assert np.all(xyz >= np.array(pcr[:3]) - 1e-3) and np.all(xyz <= np.array(pcr[3:]) + 1e-3)
    feats = new["features"][-1]
    assert fields_of(feats)[:3] == ["x", "y", "z"] and len(fields_of(feats)) == 3 + 128
    grid = new["grid"][-1]
    assert grid.info.width == grid.info.height == 256 and grid.info.resolution == pytest.approx(0.4)
    assert grid.info.origin.position.x == pytest.approx(pcr[0])
    data = np.array(grid.data, dtype=np.int8)
    assert data.min() >= -1 and data.max() <= 100 and (data > 30).any()
    with lst.lock:
        bev = lst.got["bev"][-1]
    assert [d.label for d in bev.layout.dim] == ["C", "H", "W"] and [d.size for d in bev.layout.dim] == [256, 32, 32]


def _good_cloud(n=20000, seed=0) -> PointCloud2:
    from occmae_core.pointcloud2 import VELODYNE_DTYPE, encode
    from occmae_ros.messages import header_of, to_ros_cloud

    rng = np.random.default_rng(seed)
    arr = np.zeros(n, VELODYNE_DTYPE)
    arr["x"], arr["y"] = rng.uniform(-30, 30, n), rng.uniform(-30, 30, n)
    arr["z"] = -1.7 + rng.normal(0, 0.02, n)
    arr["intensity"] = rng.uniform(0, 100, n)
    return to_ros_cloud(encode(arr), header_of(1_000_000_000 + seed, "lidar"))


def _bad_clouds() -> list[tuple[str, PointCloud2]]:
    import array

    from occmae_core.pointcloud2 import encode
    from occmae_ros.messages import header_of, to_ros_cloud

    no_intensity = to_ros_cloud(encode({"x": np.ones(10), "y": np.ones(10), "z": np.ones(10)}), header_of(5, "lidar"))
    truncated = _good_cloud(100, 1)
    truncated.data = array.array("B", bytes(truncated.data)[:500])
    absurd = _good_cloud(10, 2)
    absurd.width = 3_000_000_000 // 22
    overlapping = _good_cloud(10, 3)
    overlapping.fields[2].offset = 20
    return [("intensity", no_intensity), ("need at least", truncated), ("exceeds", absurd), ("runs past", overlapping)]


def test_bad_clouds_are_rejected_and_good_ones_answered(node):
    proc, lst = node
    time.sleep(1.5)
    rejected0 = int(lst.diag_value("rejected") or 0)
    processed0 = int(lst.diag_value("processed") or 0)
    answered = 0
    for i, (_, bad) in enumerate(_bad_clouds()):
        n0 = lst.count("occupancy")
        lst.pub.publish(bad)
        time.sleep(0.5)
        lst.pub.publish(_good_cloud(seed=10 + i))
        assert lst.wait(lambda: lst.count("occupancy") > n0, timeout=30)
        answered += 1
    assert lst.wait(lambda: int(lst.diag_value("rejected") or 0) == rejected0 + 4
                    and int(lst.diag_value("processed") or 0) >= processed0 + answered, timeout=10), \
        (lst.diag_value("rejected"), lst.diag_value("processed"))
    assert proc.poll() is None  # still alive


def test_the_example_turns_the_features_into_openpcdet_tensors(node):
    """examples/features_for_openpcdet.py against the live node: the sparse stride-8 features with their voxel
    indices and the BEV map as [C, H, W] are one encoder output (scattered and height-compressed, they agree)."""
    import json

    _, lst = node
    example = subprocess.Popen([sys.executable, str(ROOT / "examples" / "features_for_openpcdet.py"), "--once"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.time() + 90
        while example.poll() is None and time.time() < end:
            lst.pub.publish(_good_cloud(seed=77))
            time.sleep(2.0)
        out, err = example.communicate(timeout=10)
    finally:
        if example.poll() is None:
            example.kill()
    assert example.returncode == 0, err[-2000:]
    got = json.loads(out.strip().splitlines()[-1])
    m = got["voxel_features"][0]
    assert m > 10 and got["voxel_features"] == [m, 128] and got["voxel_coords"] == [m, 4]
    assert got["spatial_shape"] == [2, 32, 32] and got["spatial_features"] == [1, 256, 32, 32]
    assert got["max_difference"] == 0.0


def test_diagnostics_name_the_path_the_processor_runs(node):
    """precision, backend and instruction set in /diagnostics, as this processor's flags say they must be: the
    bundled checkpoint on the native kernels (a compiler is there), bfloat16 only with AVX-512-BF16."""
    _, lst = node
    flags = next((ln for ln in open("/proc/cpuinfo") if ln.startswith(("flags", "Features"))), "").split()
    if platform.machine() == "x86_64":
        isa = "avx512-bf16" if "avx512_bf16" in flags else "avx512" if "avx512f" in flags else \
            "avx2" if {"avx2", "fma"} <= set(flags) else "portable"
    else:
        isa = "neon" if platform.machine() == "aarch64" else "portable"
    assert lst.wait(lambda: lst.diag_value("instruction_set") is not None, timeout=10)
    assert lst.diag_value("instruction_set") == isa
    assert lst.diag_value("backend") == "native"
    assert lst.diag_value("precision") == ("bfloat16" if isa == "avx512-bf16" else "float32")


def test_keep_pace_widens_the_model_range_while_clouds_fit_and_narrows_it_when_they_come_too_fast(node):
    """With keep_pace the node starts at the nearest model range, widens it while small clouds at 10 Hz fit 80 % of
    the period, and narrows it when large clouds come at 50 Hz (a 16 ms budget); /diagnostics says which range
    runs, and off again it is every voxel."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    _, lst = node
    client = lst.node.create_client(SetParameters, "/occupancy_node/set_parameters")
    assert client.wait_for_service(timeout_sec=20)

    def keep_pace(on: bool) -> None:
        fut = client.call_async(SetParameters.Request(parameters=[Parameter(name="keep_pace", value=ParameterValue(
            type=ParameterType.PARAMETER_BOOL, bool_value=on))]))
        assert lst.wait(lambda: fut.done(), timeout=20) and fut.result().results[0].successful

    def feed(cloud: PointCloud2, period_s: float, until, timeout: float = 40.0) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            value = lst.diag_value("model_range_m")
            if value is not None and until(float(value)):
                return True
            lst.pub.publish(cloud)
            time.sleep(period_s)
        return False

    assert lst.wait(lambda: lst.diag_value("model_range_m") == "inf", timeout=10)
    keep_pace(True)
    try:
        assert lst.wait(lambda: lst.diag_value("model_range_m") == "15", timeout=10)
        assert feed(_good_cloud(n=2000, seed=4), 0.1, lambda r: r >= 25.0), lst.diag_value("model_range_m")
        assert feed(_good_cloud(seed=3), 0.02, lambda r: r <= 20.0), lst.diag_value("model_range_m")
    finally:
        keep_pace(False)
    assert lst.wait(lambda: lst.diag_value("model_range_m") == "inf", timeout=10)


def _walls_cloud(stamp_ns: int) -> tuple[PointCloud2, np.ndarray]:
    """Two walls, not symmetric in x and y: A at x = 10.1 m for y in [2, 6] m, B at y = -15.3 m for x in
    [3, 5] m, both from z = -1.0 to 0.5 m, points every 5 cm. Returns the cloud and its (N, 3) points."""
    from occmae_core.pointcloud2 import encode
    from occmae_ros.messages import header_of, to_ros_cloud

    s = np.arange(0.0, 1.0001, 0.0125)
    zz = np.arange(-1.0, 0.5001, 0.05)
    a = np.array([(10.1, 2.0 + 4.0 * u, z) for u in s for z in zz])
    b = np.array([(3.0 + 2.0 * u, -15.3, z) for u in s for z in zz])
    xyz = np.concatenate([a, b]).astype(np.float32)
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": np.full(len(xyz), 0.5, np.float32)}
    return to_ros_cloud(encode(cols), header_of(stamp_ns, "wall_frame")), xyz


def test_outputs_land_where_the_walls_are_in_metres(node):
    """The published voxels and grid cells of a known scene, computed here from metres and the realtime grid
    (origin -51.2 m, 0.4 x 0.4 x 0.2 m voxels), not from the node's code."""
    proc, lst = node
    cloud, xyz = _walls_cloud(7_000_000_000)
    n0, g0 = lst.count("occupancy"), lst.count("grid")
    lst.pub.publish(cloud)
    assert lst.wait(lambda: lst.count("occupancy") > n0 and lst.count("grid") > g0, timeout=30)
    with lst.lock:
        occ = next(m for m in lst.got["occupancy"][n0:] if m.header.stamp.sec == 7)
        grid = next(m for m in lst.got["grid"][g0:] if m.header.stamp.sec == 7)
    assert occ.header.frame_id == grid.header.frame_id == "wall_frame"
    # every input voxel's centre is published: wall A's points at x = 10.1 fall in the voxel [10.0, 10.4)
    lo, vs = np.array([-51.2, -51.2, -5.0]), np.array([0.4, 0.4, 0.2])
    want = {tuple(np.round(lo + (np.floor((p - lo) / vs) + 0.5) * vs, 3)) for p in xyz.astype(np.float64)}
    got = xyz_of(occ).astype(np.float64)
    published = {tuple(np.round(p, 3)) for p in got}
    assert want <= published, sorted(want - published)[:5]
    assert (10.2, 2.2, -0.9) in want and (3.0, -15.4, 0.1) in want  # the centres, by hand
    # every published point is a voxel centre (a corner would sit half a voxel off in x, y and z)
    frac = (got - lo) / vs - 0.5
    np.testing.assert_allclose(frac, np.round(frac), atol=1e-3)
    # the grid: row iy, column ix, origin at the corner of cell (0, 0); wall cells are certain (observed)
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == pytest.approx((-51.2, -51.2))
    cells = np.array(grid.data, dtype=np.int8).reshape(grid.info.height, grid.info.width)
    ix = lambda x: int(np.floor((x + 51.2) / 0.4))  # noqa: E731
    for x, y in ((10.1, 2.1), (10.1, 5.9), (3.1, -15.3), (4.9, -15.3)):
        assert cells[ix(y), ix(x)] == 100, (x, y)
    # the same cells transposed lie 10 m and more from both walls: nothing is certain there
    for x, y in ((2.1, 10.1), (5.9, 10.1), (-15.3, 3.1), (-15.3, 4.9)):
        assert cells[ix(y), ix(x)] < 100, (x, y)


def test_an_empty_cloud_gets_empty_outputs(node):
    """A covered or blinded sensor sends clouds without points: the node answers them with empty outputs
    instead of rejecting them (spconv cannot convolve nothing)."""
    from occmae_core.pointcloud2 import encode
    from occmae_ros.messages import header_of, to_ros_cloud

    proc, lst = node
    time.sleep(1.2)
    rejected0 = int(lst.diag_value("rejected") or 0)
    empty = np.zeros(0, np.float32)
    far = np.full(5, 300.0, np.float32)  # every point beyond the node's max_range (200 m)
    for stamp, (x, y) in ((8, (empty, empty)), (9, (far, far))):
        cloud = to_ros_cloud(encode({"x": x, "y": y, "z": np.zeros_like(x), "intensity": np.zeros_like(x)}),
                             header_of(stamp * 1_000_000_000, "lidar"))
        n0, g0, f0 = lst.count("occupancy"), lst.count("grid"), lst.count("features")
        lst.pub.publish(cloud)
        assert lst.wait(lambda: lst.count("occupancy") > n0 and lst.count("grid") > g0 and lst.count("features") > f0,
                        timeout=30), stamp
        with lst.lock:
            occ = next(m for m in lst.got["occupancy"][n0:] if m.header.stamp.sec == stamp)
            grid = next(m for m in lst.got["grid"][g0:] if m.header.stamp.sec == stamp)
            feats = next(m for m in lst.got["features"][f0:] if m.header.stamp.sec == stamp)
        assert occ.width * occ.height == 0 and feats.width * feats.height == 0
        assert fields_of(occ) == ["x", "y", "z", "probability", "observed"]
        assert max(grid.data) < 50 and len(grid.data) == 256 * 256
    time.sleep(1.2)
    assert int(lst.diag_value("rejected") or 0) == rejected0


def test_malformed_clouds_never_displace_a_waiting_valid_one(node):
    """Two valid clouds back to back (the second waits while the first is processed), then a burst of malformed
    ones: those are rejected in the callback, so the waiting valid cloud is still answered."""
    proc, lst = node
    time.sleep(1.2)
    rejected0 = int(lst.diag_value("rejected") or 0)
    first, second = _good_cloud(60000, seed=501), _good_cloud(60000, seed=502)
    first.header.stamp.sec, second.header.stamp.sec = 501, 502
    n0 = lst.count("occupancy")
    lst.pub.publish(first)
    time.sleep(0.02)
    lst.pub.publish(second)
    bad = [m for _, m in _bad_clouds()] + [m for _, m in _bad_clouds()][:2]  # 8 messages: within the depth 10
    for m in bad:  # of the publisher's and the node's KEEP_LAST history, so DDS itself drops none
        lst.pub.publish(m)
    assert lst.wait(lambda: any(m.header.stamp.sec == 502 for m in list(lst.got["occupancy"])[n0:]), timeout=30), \
        [m.header.stamp.sec for m in list(lst.got["occupancy"])[n0:]]
    assert lst.wait(lambda: int(lst.diag_value("rejected") or 0) >= rejected0 + len(bad), timeout=10)
    assert proc.poll() is None


def test_layout_changes_and_new_or_extra_publishers_do_not_stop_the_node(node):
    """The point layout changing mid-stream (Velodyne 22 bytes, PCL 32, Ouster-like 48), a second publisher on the
    topic, and the publisher going away and a new one coming: every cloud is answered, in its own layout."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_reliability import _layouts

    from occmae_core.pointcloud2 import VELODYNE_DTYPE, encode
    from occmae_ros.messages import header_of, to_ros_cloud

    proc, lst = node
    time.sleep(1.2)
    rng = np.random.default_rng(900)
    arr = np.zeros(20000, VELODYNE_DTYPE)
    arr["x"], arr["y"] = rng.uniform(-30, 30, 20000), rng.uniform(-30, 30, 20000)
    arr["z"], arr["intensity"] = -1.7 + rng.normal(0, 0.02, 20000), rng.uniform(0, 100, 20000)
    layouts = _layouts(encode(arr))
    assert [m.point_step for _, m in layouts] == [22, 32, 48]

    def answered(pub, body, sec: int) -> bool:
        n0 = lst.count("occupancy")
        pub.publish(to_ros_cloud(body, header_of(sec * 1_000_000_000, "lidar")))
        return lst.wait(lambda: any(m.header.stamp.sec == sec for m in list(lst.got["occupancy"])[n0:]), timeout=30)

    for k, (name, body) in enumerate(layouts * 2):
        assert answered(lst.pub, body, 910 + k), name
    second = lst.node.create_publisher(PointCloud2, "/points", RELIABLE)
    assert answered(second, layouts[1][1], 920) and answered(lst.pub, layouts[0][1], 921)
    lst.node.destroy_publisher(second)
    lst.node.destroy_publisher(lst.pub)
    time.sleep(1.0)
    lst.pub = lst.node.create_publisher(PointCloud2, "/points", RELIABLE)  # a restarted driver
    time.sleep(1.0)
    assert answered(lst.pub, layouts[2][1], 930)
    assert proc.poll() is None


@pytest.mark.parametrize("moment", ["starting", "waiting for a publisher", "processing clouds"])
def test_sigterm_ends_the_node_as_cleanly_as_sigint(ros, moment):
    """At each moment of the node's life: while it is still being built (the signal arrives as soon as its name is
    in the graph, while the checkpoint loads), while it waits for its first publisher (its timer polls the graph),
    and while clouds arrive at 10 Hz. SIGINT only at the second: the moments are the same for both signals."""
    import signal

    if moment == "waiting for a publisher":
        runs = [(signal.SIGTERM, 1.0), (signal.SIGINT, 1.0)]
    elif moment == "starting":  # the build takes about a second: three points in it
        runs = [(signal.SIGTERM, 0.0), (signal.SIGTERM, 0.4), (signal.SIGTERM, 0.8)]
    else:
        runs = [(signal.SIGTERM, 0.0)]
    for sig, delay in runs:
        topic = f"/term_points_{moment.split()[0]}"
        proc = subprocess.Popen([str(BIN / "occupancy_node"), "--ros-args", "-r", "__node:=term_node", "-r",
                                 f"points:={topic}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        node = rclpy.create_node(f"term_test_{os.getpid()}")
        try:
            end = time.time() + 90
            while time.time() < end and "term_node" not in node.get_node_names():
                time.sleep(0.05)
            time.sleep(delay)
            if moment == "processing clouds":
                pub = node.create_publisher(PointCloud2, topic, 10)
                cloud = _good_cloud()
                for _ in range(40):
                    pub.publish(cloud)
                    time.sleep(0.1)
            proc.send_signal(sig)
            out, _ = proc.communicate(timeout=30)
        finally:
            node.destroy_node()
        assert proc.returncode in (0, -sig, 128 + sig), (moment, sig, delay, proc.returncode, out[-2000:])
        assert "Traceback" not in out and "ExternalShutdownException" not in out, out[-3000:]
        assert "RCLError" not in out and "Error" not in out.replace("ErrorCode", ""), out[-3000:]


def test_raising_the_threshold_carving_nearer_or_a_shorter_model_range_publishes_fewer_voxels(node):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    proc, lst = node
    client = lst.node.create_client(SetParameters, "/occupancy_node/set_parameters")
    assert client.wait_for_service(timeout_sec=20)
    counts, far_completed = [], []
    # (threshold, carve_beyond in m, model_range in m): the bundled checkpoint carves beyond 50 m; from 1 m on, the
    # completions in front of the returns go too; with the model seeing 10 m around the sensor, the ground beyond
    # is published as its returns only
    double = lambda name, value: Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                                           double_value=value))
    for thr, carve, modelled in ((0.2, math.inf, math.inf), (0.6, math.inf, math.inf), (0.2, 1.0, math.inf),
                                 (0.2, math.inf, 10.0)):
        req = SetParameters.Request(parameters=[double("threshold", thr), double("carve_beyond", carve),
                                                double("model_range", modelled)])
        fut = client.call_async(req)
        assert lst.wait(lambda: fut.done(), timeout=20) and all(r.successful for r in fut.result().results)
        n0 = lst.count("occupancy")
        lst.pub.publish(_good_cloud(seed=42))
        assert lst.wait(lambda: lst.count("occupancy") > n0, timeout=30)
        with lst.lock:
            msg = lst.got["occupancy"][-1]
        counts.append(msg.width)
        from occmae_core.pointcloud2 import decode

        xyz_observed = decode(msg, ["x", "y", "z", "observed"]).points
        beyond = np.hypot(xyz_observed[:, 0], xyz_observed[:, 1]) > 15.0  # 10 m and the decoder's reach
        far_completed.append(int((xyz_observed[beyond, 3] == 0).sum()))
    assert counts[0] > counts[1] and counts[0] > counts[2] and counts[0] > counts[3], counts
    assert far_completed[0] > 100 and far_completed[3] == 0, far_completed
    req = SetParameters.Request(parameters=[Parameter(name="device", value=ParameterValue(
        type=ParameterType.PARAMETER_STRING, string_value="cuda"))])
    fut = client.call_async(req)
    assert lst.wait(lambda: fut.done(), timeout=20)
    assert not fut.result().results[0].successful and "start-up only" in fut.result().results[0].reason


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    """The package built by colcon as a ROS workspace would build it; returns the install prefix of occmae_ros."""
    colcon = BIN / "colcon"
    if not colcon.exists():
        pytest.skip("colcon is not installed in this environment")
    tmp_path = tmp_path_factory.mktemp("colcon")
    src = tmp_path / "src" / "occmae_ros"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "*.egg-info",
                                                              "__pycache__", ".pytest_cache", ".hypothesis", "bags",
                                                              "out"))
    res = subprocess.run([str(colcon), "build", "--base-paths", str(tmp_path / "src"), "--build-base",
                          str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return tmp_path / "install" / "occmae_ros"


def test_colcon_build_and_the_ros2_run_lookup(ros, colcon_install):
    env = dict(os.environ, AMENT_PREFIX_PATH=f"{colcon_install}:{sys.prefix}")
    # what `ros2 run occmae_ros occupancy_node` does: the ament index, then lib/<package>/<executable>
    lookup = subprocess.run([sys.executable, "-c", (
        "import os, sys; from ament_index_python.packages import get_package_prefix;"
        "p = get_package_prefix('occmae_ros'); exe = os.path.join(p, 'lib', 'occmae_ros', 'occupancy_node');"
        "assert os.path.isfile(exe) and os.access(exe, os.X_OK), exe; print(exe)")],
        env=env, capture_output=True, text=True, timeout=60)
    assert lookup.returncode == 0, lookup.stderr
    exe = lookup.stdout.strip()
    share = colcon_install / "share" / "occmae_ros"
    assert (share / "package.xml").exists() and (share / "config" / "occupancy_node.yaml").exists()
    assert (share / "launch" / "occupancy.launch.py").exists()
    proc = subprocess.Popen([exe, "--ros-args", "-r", "__node:=built_node", "--params-file",
                             str(share / "config" / "occupancy_node.yaml")], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lst = Listener(ns="/built_node")
    try:
        assert lst.wait(lambda: any(st.hardware_id.endswith("built_node") for m in list(lst.got["diag"])
                                    for st in m.status), timeout=90), "the built executable never answered"
    finally:
        lst.close()
        out = stop_process(proc)
    assert "occupancy_node ready" in out


def test_incompatible_qos_is_logged_with_the_fix(ros):
    from rclpy.qos import qos_profile_sensor_data

    proc = subprocess.Popen([str(BIN / "occupancy_node"), "--ros-args", "-r", "__node:=qos_node", "-r",
                             "points:=/qos_points", "-p", "input_qos:=reliable"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = rclpy.create_node(f"qos_test_{os.getpid()}")
    pub = node.create_publisher(PointCloud2, "/qos_points", qos_profile_sensor_data)  # BEST_EFFORT
    try:
        end = time.time() + 90
        while time.time() < end and node.count_subscribers("/qos_points") == 0:
            time.sleep(0.2)
        time.sleep(2.0)
        pub.publish(_good_cloud(100))
    finally:
        out = stop_process(proc)
        node.destroy_node()
    assert "incompatible QoS" in out and "RELIABILITY" in out and "input_qos" in out, out[-2000:]


def _process_in_group(pgid: int, comm: str) -> int:
    """The pid of the process named ``comm`` in process group ``pgid`` (``ros2 run`` starts the node as a child)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name, rest = text[text.index("(") + 1:text.rindex(")")], text[text.rindex(")") + 2:].split()
        if name == comm and int(rest[2]) == pgid:
            return int(stat.parent.name)
    raise AssertionError(f"no process {comm!r} in group {pgid}")


def _thread_policies(pid: int) -> dict[int, tuple[str, int]]:
    """{thread id: (its name, its scheduling policy)} of ``pid``'s threads."""
    from occmae_core.proc_stats import thread_names

    return {tid: (name, os.sched_getscheduler(tid)) for tid, name in thread_names(pid).items()}


@pytest.mark.long
def test_the_literal_ros2_run_command_and_real_clients(ros, colcon_install, ros2cli):
    """What a user types: ``ros2 run occmae_ros occupancy_node``; then ``ros2 param describe`` shows every
    parameter's description (and range where it has one), and ``ros2 topic echo --once`` receives each output."""
    env = dict(os.environ, AMENT_PREFIX_PATH=f"{colcon_install}:{sys.prefix}", PYTHONPATH=str(ros2cli),
               PATH=f"{ros2cli / 'bin'}:{os.environ['PATH']}")
    ros2 = [sys.executable, str(ros2cli / "bin" / "ros2")]
    proc = subprocess.Popen(ros2 + ["run", "occmae_ros", "occupancy_node", "--ros-args", "-r", "__node:=cli_node",
                                    "-r", "points:=/cli_points", "-p", "publish_bev_features:=true",
                                    "-p", "publish_markers:=true"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # ros2 run forwards SIGINT; signal the whole group
    pub_node = rclpy.create_node(f"cli_test_{os.getpid()}")
    pub = pub_node.create_publisher(PointCloud2, "/cli_points", RELIABLE)
    try:
        end = time.time() + 90
        while time.time() < end and pub_node.count_subscribers("/cli_points") == 0:
            time.sleep(0.2)
        assert pub_node.count_subscribers("/cli_points") > 0, "ros2 run never brought the node up"
        from occmae_ros.occupancy_node import PARAMETER_NAMES

        res = subprocess.run(ros2 + ["param", "describe", "--no-daemon", "--spin-time", "5", "/cli_node",
                              *PARAMETER_NAMES], env=env,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        blocks = res.stdout.split("Parameter name: ")[1:]
        assert sorted(b.splitlines()[0].strip() for b in blocks) == sorted(PARAMETER_NAMES)
        for b in blocks:
            assert "Description: " in b and len(b.split("Description: ")[1].splitlines()[0]) > 8, b
        threshold = next(b for b in blocks if b.startswith("threshold"))
        assert "Min value: 0.0" in threshold and "Max value: 1.0" in threshold, threshold
        # topic: (type, echo options, what its answer must hold); the type is given, so no discovery race
        topics = {"/cli_node/occupancy": ("sensor_msgs/msg/PointCloud2", ["--field", "fields"],
                                          "name='probability', offset=12"),
                  "/cli_node/occupancy_grid": ("nav_msgs/msg/OccupancyGrid", ["--field", "info"], "resolution: 0.4"),
                  "/cli_node/features": ("sensor_msgs/msg/PointCloud2", ["--field", "point_step"], "524"),
                  "/cli_node/bev_features": ("std_msgs/msg/Float32MultiArray", ["--field", "layout"], "label: C"),
                  "/cli_node/occupancy_markers": ("visualization_msgs/msg/MarkerArray", ["--no-arr"],
                                                  "visualization_msgs/msg/Marker, length: 2"),
                  "/cli_node/processing_time_ms": ("std_msgs/msg/Float32", [], "data: ")}
        echoes = {t: subprocess.Popen(ros2 + ["topic", "echo", "--once", "--no-daemon", *opts, t, typ], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                  for t, (typ, opts, _) in topics.items()}
        outputs = {}
        end = time.time() + 120
        seed = 0
        while time.time() < end and len(outputs) < len(echoes):
            pub.publish(_good_cloud(5000, seed=100 + seed))
            seed += 1
            time.sleep(1.0)
            for t, e in echoes.items():
                if t not in outputs and e.poll() is not None:
                    outputs[t] = e.stdout.read()
        for e in echoes.values():
            if e.poll() is None:
                e.kill()
        assert set(outputs) == set(topics), sorted(set(topics) - set(outputs))
        for t, (_, _, marker) in topics.items():
            assert marker in outputs[t], (t, outputs[t][-500:])
        # on its defaults the model's threads run under SCHED_IDLE (num_threads 2: the main thread, one OpenMP
        # worker of torch's libgomp, one of spconv's), every other thread at normal policy: the middleware's, the
        # executor's and rclpy's own, which carry the process's name as the workers do
        pid = _process_in_group(proc.pid, "occupancy_node")
        policies = _thread_policies(pid)
        idle = {tid for tid, (_, p) in policies.items() if p == os.SCHED_IDLE}
        assert pid in idle and 2 <= len(idle) <= 3, policies
        assert {policies[t][0] for t in idle} == {"occupancy_node"}, policies
        others = {t: policies[t] for t in set(policies) - idle}
        assert {p for _, p in others.values()} == {os.SCHED_OTHER}, policies
        assert {"occmae-exec", "occupancy_node"} <= {n for n, _ in others.values()}, policies  # rclpy's threads
    finally:
        pub_node.destroy_node()
        out = stop_process(proc, group=True)
    assert "occupancy_node ready" in out
