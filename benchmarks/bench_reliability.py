"""Reliability: the node under overload and under publisher faults, and training under crashes and a full disk.

    python benchmarks/bench_reliability.py [--seconds 60] [--factors 2 5] [--kills 10] [--no-training]
        [--dds-defaults | --driver-defaults]

Every process runs with occmae's Fast DDS large-data profile (``occmae_ros.dds_profile``: the node applies it
itself, and this script gives it to its publishers, as a user gives it to the driver), or with ``--dds-defaults``
Fast DDS's default transports in all of them, or with ``--driver-defaults`` in the publishers only (a driver that
was not given the profile). The answers are taken serialized (only their stamps are read).

1. Overload. The occupancy node (bundled checkpoint, defaults) in its own process; this process publishes 64-beam
   clouds (real KITTI scans from $OCCMAE_REALDATA, else simulated HDL-64E sweeps) at ``factor`` x the node's
   capacity (1 / its processing time, measured first at 2 Hz) for ``--seconds`` each. Per load: clouds sent,
   answered, the node's drop counter against sent - answered, end-to-end latency p50 / p99 (cloud stamp = publish
   time, to its ~/occupancy arriving here) against the node's processing time p50, and the node's resident memory
   (first 10 s against the last 10 s). Goals: p99 <= 2 x processing time, growth < 50 MB, the counter exact.
2. Faults, each followed by valid clouds that must be answered: a publisher process killed (SIGKILL) and started
   again; a second publisher on the same topic; a publisher with incompatible QoS (BEST_EFFORT against the node's
   RELIABLE input); the point layout changing mid-stream (Velodyne 22-byte, PCL 32-byte, Ouster-like 48-byte).
3. Training faults: ``--kills`` SIGKILLs at random moments of a loop of checkpoint writes (the file must always load,
   whole); pretraining into a 16 MB tmpfs (root only) that fills up (a one-line error, the last checkpoint intact).
4. Damaged bags: copies of the real MCAP and SQLite bags cut at 25, 50, 75 and 95 %, one with a byte flipped in a
   CRC'd chunk, an empty file: the clouds still readable and the problem named.
"""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, kitti_cloud_bodies, table  # noqa: E402

TOPIC = "/reliability_points"

#: a publisher process: python -c PUBLISHER TOPIC STAMP0 COUNT HZ QOS(reliable|best_effort)
PUBLISHER = """
import sys, time, numpy as np, rclpy
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from occmae_core.pointcloud2 import VELODYNE_DTYPE, encode
from occmae_ros.messages import header_of, to_ros_cloud
topic, stamp0, count, hz, qos = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
rclpy.init()
node = rclpy.create_node(f"bench_publisher_{stamp0}")
rel = QoSReliabilityPolicy.RELIABLE if qos == "reliable" else QoSReliabilityPolicy.BEST_EFFORT
pub = node.create_publisher(PointCloud2, topic, QoSProfile(depth=10, reliability=rel))
rng = np.random.default_rng(stamp0)
arr = np.zeros(30000, VELODYNE_DTYPE)  # a street: ground at -1.7 m and two facades at y = +-12 m
arr["x"], arr["y"] = rng.uniform(-40, 40, 30000), rng.uniform(-40, 40, 30000)
arr["z"] = -1.7 + rng.normal(0, 0.03, 30000)
wall = rng.random(30000) < 0.3
arr["y"][wall] = np.where(rng.random(int(wall.sum())) < 0.5, -12.0, 12.0)
arr["z"][wall] = rng.uniform(-1.7, 6.0, int(wall.sum()))
arr["intensity"] = rng.uniform(0, 100, 30000)
body = encode(arr)
end = time.time() + 30
while pub.get_subscription_count() == 0 and time.time() < end:  # matched, not only discovered: the first
    rclpy.spin_once(node, timeout_sec=0.05)                      # messages would be lost to a reader still matching
time.sleep(0.5)
for k in range(count):
    pub.publish(to_ros_cloud(body, header_of((stamp0 + k) * 1_000_000_000, "lidar")))
    print(stamp0 + k, flush=True)
    time.sleep(1.0 / hz)
time.sleep(1.0)
"""


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _layouts(body) -> list:
    """The same points in three drivers' layouts: Velodyne (22 bytes), PCL PointXYZI (32), Ouster-like (48)."""
    from occmae_core.pointcloud2 import decode, encode

    pts = decode(body, ["x", "y", "z", "intensity"]).points
    pcl = np.zeros(len(pts), np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                                       "offsets": [0, 4, 8, 16], "itemsize": 32}))
    ouster = np.zeros(len(pts), np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring",
                                                    "ambient", "range"],
                                          "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                                          "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48}))
    for a in (pcl, ouster):
        for j, name in enumerate(("x", "y", "z", "intensity")):
            a[name] = pts[:, j]
    return [("velodyne 22 B", body), ("pcl xyzi 32 B", encode(pcl)), ("ouster-like 48 B", encode(ouster))]


class Client:
    """This process's rclpy side: a RELIABLE publisher on the node's input, its answers and diagnostics."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, QoSReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        rclpy.init()
        self.node = rclpy.create_node(f"bench_reliability_{os.getpid()}")
        qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        self.pub = self.node.create_publisher(PointCloud2, TOPIC, qos)
        self.answers: dict[int, float] = {}  # stamp s -> arrival time
        self.diag: dict[str, str] = {}
        self.lock = threading.Lock()
        # raw: this process only needs the answer's stamp, and must not add its own deserialization to the latency
        self.node.create_subscription(PointCloud2, "/occupancy_node/occupancy", self._on_occ, qos, raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos)
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)
        threading.Thread(target=self.ex.spin, daemon=True).start()

    def _on_occ(self, raw: bytes):
        from occmae_core.sources.wire import parse_cdr_pointcloud2

        arrived = time.time_ns()
        with self.lock:
            self.answers[parse_cdr_pointcloud2(raw).header.stamp] = arrived

    def _on_diag(self, msg):
        for st in msg.status:
            if st.name.startswith("occmae"):
                with self.lock:
                    self.diag = {kv.key: kv.value for kv in st.values}

    def counter(self, key: str) -> float:
        with self.lock:
            return float(self.diag.get(key, "nan"))

    def settled_counters(self, wait: float = 2.5) -> dict[str, float]:
        time.sleep(wait)  # diagnostics come once a second
        return {k: self.counter(k) for k in ("received", "processed", "dropped", "rejected", "lost_in_transport",
                                             "processing_time_ms_p50")}

    def publish(self, body, stamp_ns: int) -> None:
        from occmae_ros.messages import header_of, to_ros_cloud

        self.pub.publish(to_ros_cloud(body, header_of(stamp_ns, "velodyne")))

    def answered(self, stamps) -> int:
        with self.lock:
            return sum(s in self.answers for s in stamps)

    def close(self):
        import rclpy

        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown()


def overload(client: Client, pid: int, bodies: list, hz: float, seconds: float) -> dict:
    before = client.settled_counters()
    sent: list[int] = []
    rss: list[tuple[float, float]] = []
    t0 = time.time()
    k = 0
    while time.time() - t0 < seconds:
        stamp = time.time_ns()
        client.publish(bodies[k % len(bodies)], stamp)
        sent.append(stamp)
        k += 1
        if not rss or time.time() - rss[-1][0] >= 1.0:
            rss.append((time.time(), rss_mb(pid)))
        time.sleep(max(0.0, t0 + k / hz - time.time()))
    after = client.settled_counters(4.0)
    with client.lock:
        lat = sorted((client.answers[s] - s) / 1e6 for s in sent if s in client.answers)
    first = [m for t, m in rss if t - t0 <= 10]
    last = [m for t, m in rss if t - t0 >= seconds - 10]
    answered = len(lat)
    dropped = after["dropped"] - before["dropped"]
    lost = after["lost_in_transport"] - before["lost_in_transport"]
    return {"hz": hz, "sent": len(sent), "received": int(after["received"] - before["received"]),
            "processed": int(after["processed"] - before["processed"]), "answered": answered, "dropped": int(dropped),
            "lost": int(lost),
            "unaccounted": int(len(sent) - answered - dropped - lost), "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)), "processing": after["processing_time_ms_p50"],
            "rss_first": float(np.median(first)), "rss_last": float(np.median(last))}


def _publisher(stamp0: int, count: int, hz: float, qos: str = "reliable") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", PUBLISHER, TOPIC, str(stamp0), str(count), str(hz), qos],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def _stamps(proc: subprocess.Popen) -> list[int]:
    return [int(s) * 1_000_000_000 for s in proc.stdout.read().split()]


def faults(client: Client, node_proc: subprocess.Popen, bodies: list) -> list[list[object]]:
    rows = []
    # a publisher killed mid-stream, then started again
    p = _publisher(10_000, 1000, 3.0)
    time.sleep(4.0)
    p.kill()
    p.wait()
    first = _stamps(p)
    before = client.settled_counters()
    p = _publisher(11_000, 8, 3.0)
    again = _stamps(p) if p.wait(120) == 0 else []
    after = client.settled_counters()
    delta = {k: int(after[k] - before[k]) for k in ("received", "processed", "dropped", "lost_in_transport")}
    rows.append(["publisher SIGKILLed, restarted", node_proc.poll() is None,
                 f"{client.answered(again)} of {len(again)} (before the kill {client.answered(first)} of {len(first)}; "
                 f"node after the restart: {delta})"])
    # two publishers on the same topic at once
    a, b = _publisher(20_000, 8, 2.0), _publisher(21_000, 8, 2.0)
    sa, sb = _stamps(a), _stamps(b)
    a.wait(), b.wait()
    time.sleep(2.0)
    rows.append(["second publisher on the topic", node_proc.poll() is None,
                 f"{client.answered(sa)} of {len(sa)} and {client.answered(sb)} of {len(sb)} (newest first)"])
    # incompatible QoS: a BEST_EFFORT publisher cannot feed the node's RELIABLE input; the reliable one still does
    be = _publisher(30_000, 6, 2.0, "best_effort")
    sbe = _stamps(be)
    be.wait()
    ok = [time.time_ns() for _ in range(1)]
    client.publish(bodies[0], ok[0])
    time.sleep(3.0)
    rows.append(["BEST_EFFORT publisher (incompatible)", node_proc.poll() is None,
                 f"{client.answered(sbe)} of {len(sbe)} delivered (DDS refuses them); the RELIABLE one after it "
                 f"{client.answered(ok)} of 1"])
    # the point layout changes mid-stream
    before = client.settled_counters()
    sent = []
    for name, body in _layouts(bodies[0]) * 2:
        sent.append((name, time.time_ns()))
        client.publish(body, sent[-1][1])
        time.sleep(1.0)
    after = client.settled_counters(3.0)
    delta = {k: int(after[k] - before[k]) for k in ("received", "processed", "dropped", "lost_in_transport")}
    rows.append(["layout changes: " + ", ".join(n for n, _ in sent[:3]), node_proc.poll() is None,
                 f"{client.answered([s for _, s in sent])} of {len(sent)} (node: {delta})"])
    return rows


def training_faults(kills: int) -> list[list[object]]:
    import torch

    sys.path.insert(0, str(ROOT))
    from occmae_core.checkpoint import remove_stale_temporaries
    from tests.test_train import _WRITER

    rows = []
    rng = random.Random(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "last.pth"
        whole = mid_write = 0
        for _ in range(kills):
            proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
            done = [int(proc.stdout.readline())]
            time.sleep(rng.uniform(0.0, 0.1))
            proc.kill()
            proc.wait()
            done += [int(v) for v in proc.stdout.read().split()]
            ckpt = torch.load(path, weights_only=True)
            v = int(ckpt["version"])
            whole += v in (done[-1], done[-1] + 1) and bool(torch.all(ckpt["w"] == v))
            mid_write += bool(remove_stale_temporaries(Path(tmp)))
        rows.append([f"SIGKILL during checkpoint writes x {kills}", f"{whole} of {kills} loaded whole",
                     f"{mid_write} kills landed mid-write; their temporaries removed"])
        mnt = Path(tmp) / "disk"
        mnt.mkdir()
        if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)],
                          capture_output=True).returncode != 0:
            rows.append(["full disk", "not run", "mounting a tmpfs needs root"])
            return rows
        try:
            from occmae_core.simulate import write_simulated_bag

            bag = write_simulated_bag(Path(tmp) / "bag", "vlp16", 8, progress=False)
            out = mnt / "run"
            res = subprocess.run([str(Path(sys.executable).parent / "occmae"), "pretrain", str(bag), "--epochs", "2",
                                  "--batch-size", "2", "--checkpoint-every", "1", "--out", str(out)],
                                 capture_output=True, text=True, timeout=600)
            err = [line for line in res.stderr.splitlines() if "error" in line]
            from occmae_core.checkpoint import load_checkpoint

            step = load_checkpoint(out / "last.pth")["global_step"]
            rows.append(["full disk (16 MB tmpfs)", f"exit {res.returncode}, last.pth loads (step {step})",
                         err[0].split("\r")[-1].split("error: ")[-1][:160] if err else "no error line"])
        finally:
            subprocess.run(["umount", "-l", str(mnt)], check=False)
    return rows


def damaged_bags() -> list[list[object]]:
    """Real bags (copies in a temporary folder) cut at several offsets, one with a chunk failing its CRC, an empty
    file: what `occmae info` and --skip-bad recover of each."""
    import shutil

    from occmae_core.sources.health import check_bag

    sources = [REALDATA / "bags_ros2/kitti_sequence_velodyne_mcap/kitti_sequence_velodyne_mcap.mcap",
               REALDATA / "bags_ros2/kitti_object_pclxyzi_sqlite3/kitti_object_pclxyzi_sqlite3.db3"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for src in sources:
            if not src.exists():
                rows.append([src.name, "-", "not found (set OCCMAE_REALDATA)", "-"])
                continue
            data = src.read_bytes()
            whole = check_bag(src).readable
            for frac in (0.25, 0.5, 0.75, 0.95):
                cut = tmp / f"cut_{int(frac * 100)}{src.suffix}"
                cut.write_bytes(data[:int(len(data) * frac)])
                h = check_bag(cut)
                rows.append([f"{src.name} cut at {int(frac * 100)} %", f"{h.readable} of {whole}",
                             "; ".join(h.problems)[:90], ""])
        src = sources[0]
        if src.exists():  # rosbag2's C++ writer computes chunk CRCs; rosbags does not: rewrite it as the former does
            sys.path.insert(0, str(ROOT))
            from tests.test_damaged_bags import _rosbag2_style_mcap

            crc = _rosbag2_style_mcap(src, tmp / "crc.mcap")
            raw = bytearray(crc.read_bytes())
            raw[len(raw) // 2] ^= 0xFF
            (tmp / "bad_crc.mcap").write_bytes(bytes(raw))
            h = check_bag(tmp / "bad_crc.mcap")
            rows.append(["one byte flipped mid-file (CRC'd chunks)", f"{h.readable} of {check_bag(crc).readable}",
                         "; ".join(h.problems)[:90], ""])
        (tmp / "empty.mcap").write_bytes(b"")
        h = check_bag(tmp / "empty.mcap")
        rows.append(["empty .mcap", f"{h.readable}", "; ".join(h.problems), ""])
        shutil.rmtree(tmp, ignore_errors=True)
    return [r[:3] for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--factors", type=float, nargs="*", default=[2.0, 5.0], help="loads as multiples of the "
                    "capacity (none: skip the overload part)")
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--no-training", action="store_true", help="skip the training faults")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--dds-defaults", action="store_true", help="Fast DDS's default transports in every process "
                       "(default: occmae's large-data profile in the node and in this script's publishers, the "
                       "drivers)")
    which.add_argument("--driver-defaults", action="store_true", help="Fast DDS's default transports in this "
                       "script's publishers only; the node applies its profile")
    args = ap.parse_args()
    from occmae_ros.dds_profile import apply_large_data_profile
    from occmae_ros.live_run import stop_process

    if args.dds_defaults or args.driver_defaults:
        os.environ["OCCMAE_DDS_PROFILE"] = "default"
    print(f"transport of the publishers: {apply_large_data_profile()}")  # inherited by the publisher processes

    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    bodies = kitti_cloud_bodies(6)
    node_env = dict(os.environ)
    if args.driver_defaults:
        node_env.pop("OCCMAE_DDS_PROFILE")  # the node applies its profile, as it does by default
    node_proc = subprocess.Popen([str(Path(sys.executable).parent / "occupancy_node"), "--ros-args", "-r",
                                  f"points:={TOPIC}", "-p", "input_qos:=reliable"],
                                 env=node_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = Client()
    try:
        end = time.time() + 120
        while client.node.count_subscribers(TOPIC) == 0 and time.time() < end:
            time.sleep(0.1)
        for k in range(12):  # warm up and measure the processing time at 2 Hz
            client.publish(bodies[k % len(bodies)], time.time_ns())
            time.sleep(0.5)
        processing = client.settled_counters()["processing_time_ms_p50"]
        capacity = 1000.0 / processing
        print(f"node processing p50 {processing:.0f} ms at 2 Hz: capacity {capacity:.1f} clouds/s; "
              f"{len(bodies[0].data) / 1e6:.1f} MB clouds ({'KITTI' if (REALDATA / 'kitti_sequence').exists() else 'simulated'})")
        rows = []
        for f in args.factors:
            r = overload(client, node_proc.pid, bodies, f * capacity, args.seconds)
            rows.append([f"{f:g}x ({r['hz']:.1f} Hz)", r["sent"], r["received"], r["processed"], r["answered"],
                         r["dropped"], r["lost"],
                         r["unaccounted"],
                         f"{r['p50']:.0f}", f"{r['p99']:.0f}", f"{r['processing']:.0f}",
                         f"{r['p99'] / r['processing']:.2f}", f"{r['rss_first']:.0f} -> {r['rss_last']:.0f}"])
        print(f"\n1. Overload, {args.seconds:g} s per load")
        print(table(["load", "sent", "received", "processed", "answered", "dropped (newest first)",
                     "lost in transport",
                     "sent - answered - dropped - lost", "e2e p50 ms",
                     "e2e p99 ms", "processing p50 ms", "p99 / processing", "node RSS MB first -> last 10 s"], rows))
        print("\n2. Faults")
        print(table(["fault", "node alive", "valid clouds answered"], faults(client, node_proc, bodies)))
    finally:
        client.close()
        stop_process(node_proc)
    if not args.no_training:
        print("\n3. Training faults")
        print(table(["fault", "outcome", "detail"], training_faults(args.kills)))
    print("\n4. Damaged bags (what occmae info reports and --skip-bad reads)")
    print(table(["file", "clouds readable", "problem found"], damaged_bags()))


if __name__ == "__main__":
    main()
