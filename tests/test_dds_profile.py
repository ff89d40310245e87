"""The Fast DDS large-data profile: when occmae applies it, that Fast DDS really takes it (a shared-memory segment
that holds a whole 64-beam cloud), and that a multi-MB cloud crosses processes whole with it."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from occmae_ros.dds_profile import PROFILE_VARIABLE, SEGMENT_BYTES, apply_large_data_profile, bundled_profile


def test_applies_the_bundled_profile_only_where_nobody_chose_otherwise(tmp_path):
    env: dict[str, str] = {}
    assert "profile" in apply_large_data_profile(env)
    assert env[PROFILE_VARIABLE] == str(bundled_profile()) and bundled_profile().is_file()

    for choice in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}, {"FASTDDS_DEFAULT_PROFILES_FILE": "/x.xml"},
                   {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}):
        env = dict(choice)
        line = apply_large_data_profile(env)
        assert env == choice and "by the user" in line and next(iter(choice)) in line

    env = {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    assert "rmw_cyclonedds_cpp" in apply_large_data_profile(env) and PROFILE_VARIABLE not in env
    env = {"OCCMAE_DDS_PROFILE": "default"}
    assert "default" in apply_large_data_profile(env) and PROFILE_VARIABLE not in env

    mine = tmp_path / "mine.xml"
    mine.write_text("<profiles/>")
    env = {"OCCMAE_DDS_PROFILE": str(mine), "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    apply_large_data_profile(env)
    assert env[PROFILE_VARIABLE] == str(mine)
    with pytest.raises(FileNotFoundError, match="OCCMAE_DDS_PROFILE=.*nothere.xml"):
        apply_large_data_profile({"OCCMAE_DDS_PROFILE": str(tmp_path / "nothere.xml")})


def test_without_room_in_shared_memory_keeps_the_defaults(tmp_path):
    env: dict[str, str] = {}
    line = apply_large_data_profile(env, shm=str(tmp_path / "no_such_mount"))
    assert PROFILE_VARIABLE not in env and "--shm-size" in line and f"{4 * SEGMENT_BYTES // 2**20} MB" in line



@pytest.fixture
def small_shm(tmp_path):
    """mount(size_mb) -> path: a real tmpfs of that size, as a container's small /dev/shm (docker's default is
    64 MB); unmounted afterwards. Skips where this user may not mount."""
    mounts = []

    def mount(size_mb: int) -> str:
        where = tmp_path / f"shm_{size_mb}"
        where.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)],
                              capture_output=True, text=True)
        if done.returncode:
            pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'not root'})")
        mounts.append(where)
        return str(where)

    yield mount
    for where in mounts:
        subprocess.run(["umount", str(where)], capture_output=True)


def test_shared_memory_with_room_for_one_segment_keeps_the_defaults(small_shm):
    """The driver's participant and the node's each create a segment of SEGMENT_BYTES: a /dev/shm that holds one
    but not two must keep Fast DDS's defaults (else the second participant fails at run time); one with room to
    spare takes the profile."""
    one = SEGMENT_BYTES // 2**20 + 4  # MB: one segment and a little
    env: dict[str, str] = {}
    line = apply_large_data_profile(env, shm=small_shm(one))
    assert PROFILE_VARIABLE not in env and "--shm-size" in line, line
    env = {}
    assert apply_large_data_profile(env, shm=small_shm(6 * SEGMENT_BYTES // 2**20)).startswith("Fast DDS profile")
    assert env[PROFILE_VARIABLE] == str(bundled_profile())

#: a process that makes a ROS 2 participant and prints the sizes (bytes) of the Fast DDS segments it created
_SEGMENTS = r"""
import os, re, sys, rclpy
from occmae_ros.dds_profile import apply_large_data_profile
print(apply_large_data_profile(), file=sys.stderr)
rclpy.init()
node = rclpy.create_node("segment_probe")
own = set()
for line in open("/proc/self/maps"):
    m = re.search(r"/dev/shm/(fastrtps_[0-9a-f]{16})$", line.strip())
    if m:
        own.add(m.group(1))
print(" ".join(str(os.path.getsize("/dev/shm/" + name)) for name in sorted(own)))
"""


def _segments(profile: str) -> list[int]:
    env = {k: v for k, v in os.environ.items() if k not in ("FASTRTPS_DEFAULT_PROFILES_FILE",
                                                            "FASTDDS_DEFAULT_PROFILES_FILE")}
    env["OCCMAE_DDS_PROFILE"] = profile
    out = subprocess.run([sys.executable, "-c", _SEGMENTS], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    return [int(v) for v in out.stdout.split()]


def test_fast_dds_takes_the_profile_and_its_segment_holds_a_whole_cloud():
    pytest.importorskip("rclpy")
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        pytest.skip("Fast DDS is not the RMW of this run")
    with_profile, defaults = _segments(""), _segments("default")
    # Fast DDS sizes a segment a little above what it was asked for; a profile it failed to parse leaves 512 KB
    assert max(with_profile) >= SEGMENT_BYTES > 6_600_000, with_profile
    assert max(defaults) < 1_000_000, defaults


#: a publisher of one 3 MB cloud with a known pattern, in its own process, with the profile applied
_PUBLISHER = r"""
import sys, time, numpy as np, rclpy
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from occmae_ros.dds_profile import apply_large_data_profile
from occmae_ros.messages import header_of
apply_large_data_profile()
rclpy.init()
node = rclpy.create_node("large_cloud_publisher")
pub = node.create_publisher(PointCloud2, sys.argv[1], QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE))
msg = PointCloud2(header=header_of(123_000_000_456, "lidar"), height=1, width=3_000_000, point_step=1,
                  row_step=3_000_000, is_dense=True)
msg.data = (np.arange(3_000_000, dtype=np.uint64) * 7919 % 251).astype(np.uint8).tobytes()
end = time.time() + 60
while pub.get_subscription_count() == 0 and time.time() < end:
    time.sleep(0.05)
time.sleep(0.5)
pub.publish(msg)
time.sleep(3.0)  # RELIABLE: stay until the listener has it all
node.destroy_node()
rclpy.shutdown()
"""


def test_a_3_mb_cloud_crosses_processes_whole_through_the_large_segment():
    rclpy = pytest.importorskip("rclpy")
    import numpy as np
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    topic = f"/large_cloud_{os.getpid()}"
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("large_cloud_listener", context=context)
    got: list[PointCloud2] = []
    node.create_subscription(PointCloud2, topic, got.append,
                             QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    env = {k: v for k, v in os.environ.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    proc = subprocess.Popen([sys.executable, "-c", _PUBLISHER, topic], env=env, stderr=subprocess.PIPE, text=True)
    try:
        end = time.time() + 60
        while not got and time.time() < end and proc.poll() is None:
            time.sleep(0.05)
        assert got, f"no cloud arrived; publisher: {proc.communicate(timeout=10)[1][-2000:]}"
        msg = got[0]
        expected = (np.arange(3_000_000, dtype=np.uint64) * 7919 % 251).astype(np.uint8)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (123, 456)
        assert np.array_equal(np.frombuffer(bytes(msg.data), np.uint8), expected)
    finally:
        try:  # a clean exit: a SIGKILLed participant leaves its shared-memory ports for others to time out on
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


@pytest.mark.parametrize("program", ["occupancy_node", "bag_player"])
def test_a_profile_that_is_not_there_stops_the_program_with_one_line(program, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    env["OCCMAE_DDS_PROFILE"] = str(tmp_path / "missing.xml")
    out = subprocess.run([str(Path(sys.executable).parent / program)], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip() == f"{program}: error: OCCMAE_DDS_PROFILE={tmp_path / 'missing.xml'}: no such file " \
                                 "(a Fast DDS XML profile, or 'default' for Fast DDS's own transports)"
