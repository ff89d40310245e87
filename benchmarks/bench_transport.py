"""Transport of clouds between two processes: Fast DDS's defaults against occmae's large-data profile.

    python benchmarks/bench_transport.py [--hz 10] [--seconds 15]

This process publishes clouds of several sizes (the real KITTI sequence scans, 2.7 MB, and cut-down or
Ouster-like versions of them) at ``--hz``; a relay in its own process subscribes to them serialized (as the node
does) and answers each with its header. The latency is the time from publishing a cloud to its header coming back
(the return trip is a header of 30 bytes). Each row runs both processes with Fast DDS's default transports, then
with ``occmae_ros/config/fastdds_large_data.xml`` (``occmae_ros.dds_profile``), in the same run.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import kitti_cloud_bodies, ouster_like, table  # noqa: E402

#: the relay: python -c RELAY; subscribes raw to /transport_in, answers every cloud's header on /transport_out
RELAY = r"""
import rclpy
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from occmae_core.sources.wire import parse_cdr_pointcloud2
from occmae_ros.dds_profile import apply_large_data_profile
from occmae_ros.messages import header_of
apply_large_data_profile()
rclpy.init()
node = rclpy.create_node("transport_relay")
qos = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
pub = node.create_publisher(Header, "/transport_out", qos)
node.create_subscription(PointCloud2, "/transport_in",
                         lambda raw: pub.publish(header_of(parse_cdr_pointcloud2(raw).header.stamp, "relay")), qos,
                         raw=True)
rclpy.spin(node)
"""

#: this process's side, run once per transport setting (the profile must be set before rclpy.init)
SENDER = r"""
import json, os, pickle, subprocess, sys, threading, time, rclpy
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from occmae_ros.dds_profile import apply_large_data_profile
from occmae_ros.messages import header_of, to_ros_cloud
bodies, hz, seconds = pickle.load(open(sys.argv[1], "rb")), float(sys.argv[2]), float(sys.argv[3])
apply_large_data_profile()
relay = subprocess.Popen([sys.executable, "-c", sys.argv[4]])
rclpy.init()
node = rclpy.create_node("transport_sender")
qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
pub = node.create_publisher(PointCloud2, "/transport_in", qos)
got, lock = {}, threading.Lock()
def on(h):
    with lock:
        got[h.stamp.sec * 1_000_000_000 + h.stamp.nanosec] = time.time_ns()
node.create_subscription(Header, "/transport_out", on, qos)
ex = rclpy.executors.SingleThreadedExecutor()
ex.add_node(node)
threading.Thread(target=ex.spin, daemon=True).start()
end = time.time() + 60
while (pub.get_subscription_count() == 0 or node.count_publishers("/transport_out") == 0) and time.time() < end:
    time.sleep(0.05)
time.sleep(1.0)
result = {}
for name, body in bodies:
    msg = to_ros_cloud(body, header_of(0, "lidar"))
    sent = []
    t0 = time.time()
    for k in range(int(hz * seconds)):
        s = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(s, 1_000_000_000)
        pub.publish(msg)
        sent.append(s)
        time.sleep(max(0.0, t0 + (k + 1) / hz - time.time()))
    time.sleep(1.0)
    with lock:
        lat = [(got[s] - s) / 1e6 for s in sent if s in got]
    result[name] = {"sent": len(sent), "answered": len(lat), "lat": lat}
print(json.dumps(result), flush=True)
relay.kill()
relay.wait()
os._exit(0)  # rclpy's threads at interpreter exit abort the process ("terminate called"); nothing is left to do
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=15.0)
    args = ap.parse_args()
    import json
    import pickle
    import tempfile

    from occmae_core.pointcloud2 import decode, encode
    from occmae_ros.dds_profile import bundled_profile

    body = kitti_cloud_bodies(1)[0]
    pts = decode(body, ["x", "y", "z", "intensity"]).points
    sizes = []
    for n in (10_000, 20_000, 60_000):
        sizes.append((f"{n:,} points", encode(_cut(body, n))))
    sizes.append(("KITTI scan, Velodyne 22 B", body))
    sizes.append(("KITTI scan, Ouster-like 48 B", encode(ouster_like(pts))))
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bodies.pkl"
        with open(path, "wb") as f:
            pickle.dump(sizes, f)
        for setting in ("default", str(bundled_profile())):
            env = {k: v for k, v in os.environ.items() if k not in ("FASTRTPS_DEFAULT_PROFILES_FILE",
                                                                    "FASTDDS_DEFAULT_PROFILES_FILE")}
            env["OCCMAE_DDS_PROFILE"] = setting
            out = subprocess.run([sys.executable, "-c", SENDER, str(path), str(args.hz), str(args.seconds), RELAY],
                                 env=env, capture_output=True, text=True, timeout=600)
            if out.returncode != 0:
                sys.exit(f"the sender failed ({setting}):\n{out.stderr[-3000:]}")
            results[setting] = json.loads(out.stdout.strip().splitlines()[-1])
    rows = []
    for name, b in sizes:
        d, p = results["default"][name], results[str(bundled_profile())][name]
        pd, pp = (np.percentile(d["lat"], 50), np.percentile(d["lat"], 99)), (np.percentile(p["lat"], 50),
                                                                              np.percentile(p["lat"], 99))
        rows.append([name, f"{len(b.data) / 1e6:.2f}", f"{d['answered']}/{d['sent']}", f"{pd[0]:.1f} / {pd[1]:.1f}",
                     f"{p['answered']}/{p['sent']}", f"{pp[0]:.1f} / {pp[1]:.1f}", f"{pd[0] / pp[0]:.1f}x"])
    print(f"Clouds at {args.hz:g} Hz for {args.seconds:g} s per size, publish -> relay's answer (ms)")
    print(table(["cloud", "MB", "defaults: answered", "defaults p50 / p99", "profile: answered",
                 "profile p50 / p99", "p50 defaults / profile"], rows))


def _cut(body, n: int):
    """The first ``n`` points of ``body`` as a structured array in its own layout."""
    from occmae_core.pointcloud2 import structured_view

    return np.ascontiguousarray(structured_view(body).reshape(-1)[:n])


if __name__ == "__main__":
    main()
