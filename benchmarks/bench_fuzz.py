"""Fuzzing: a seeded stress run of the PointCloud2 codec, the CDR wire parser, and the live node.

    python benchmarks/bench_fuzz.py [--messages 10000] [--wire 2000] [--node-malformed 600] [--node-valid 30]

1. Codec: ``--messages`` random clouds of every kind in ``tests/fuzz_clouds.py`` (random layouts and byte orders,
   NaN and Inf, row padding, oversized and truncated buffers, sizes whose product overflows, duplicate, unknown,
   zero-count, overlapping and missing fields, empty clouds). Each must decode to exactly the points the generator
   wrote or raise PointCloudLayoutError with the phrase for its defect; anything else is a crash or a wrong
   result. Peak allocation per decode is measured with tracemalloc, as a multiple of the message's data size.
2. Wire: ``--wire`` serialized CDR clouds, truncated or with random bytes overwritten, through
   ``parse_cdr_pointcloud2`` and ``decode``: WireFormatError, PointCloudLayoutError or a decode, never a crash.
3. Node: the occupancy node in its own process with the bundled checkpoint; from this process, ``--node-malformed``
   malformed clouds (every malformed kind, plus valid layouts that lack the model's intensity field) interleaved at
   random with ``--node-valid`` valid 64-beam clouds (real KITTI scans when $OCCMAE_REALDATA has them, else simulated
   HDL-64E sweeps), at 5 Hz for the valid ones. The node must stay up, reject each malformed cloud, and account for
   every valid one as answered or dropped by its newest-frame policy (never displaced by a malformed one).
"""
from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))
from _common import kitti_cloud_bodies, table  # noqa: E402

from tests.fuzz_clouds import KINDS, MALFORMED_KINDS, decode_case, outcome, random_case  # noqa: E402

#: allowed peak allocation of one decode: this multiple of the data size, plus a fixed allowance
ALLOC_FACTOR, ALLOC_SLACK = 8.0, 256 * 1024


def fuzz_codec(n: int, seed: int) -> tuple[list[list[object]], int, int]:
    """Rows per kind: messages, decoded, rejected, wrong, crashes, over the allocation budget, the largest peak
    allocation of a decode as a multiple of its data (messages of 64 KiB and more) and in KiB (smaller ones)."""
    rng = np.random.default_rng(seed)
    stats = {k: collections.Counter() for k in KINDS}
    ratio, small = collections.defaultdict(float), collections.defaultdict(float)
    failures = []
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        case = random_case(rng, kind)
        size = len(case.msg.data)
        tracemalloc.start()
        try:
            decode_case(case)
        except Exception:  # judged by outcome() below
            pass
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        if size >= 64 * 1024:
            ratio[kind] = max(ratio[kind], peak / size)
        else:
            small[kind] = max(small[kind], peak / 1024)
        result = outcome(case)
        s = stats[kind]
        s["messages"] += 1
        s["over budget"] += peak > ALLOC_FACTOR * size + ALLOC_SLACK
        s[result.split(":")[0]] += 1
        if result.startswith(("WRONG", "CRASH")):
            failures.append(f"#{i}: {result}")
    for f in failures[:10]:
        print(f)
    rows = [[k, s["messages"], s["decoded"], s["rejected"], s["WRONG"], s["CRASH"], s["over budget"],
             f"{ratio[k]:.2f}" if k in ratio else "-", f"{small[k]:.0f}"] for k, s in stats.items()]
    return rows, sum(s["CRASH"] + s["WRONG"] for s in stats.values()), sum(s["over budget"] for s in stats.values())


def fuzz_wire(n: int, seed: int) -> collections.Counter:
    """Outcomes of damaged CDR bytes through the wire parser and the codec."""
    from rosbags.typesys import Stores, get_typestore

    from occmae_core.pointcloud2 import PointCloudLayoutError, decode
    from occmae_core.sources.wire import WireFormatError, parse_cdr_pointcloud2

    store = get_typestore(Stores.ROS2_JAZZY)
    t = store.types
    rng = np.random.default_rng(seed)
    out: collections.Counter = collections.Counter()
    for i in range(n):
        case = random_case(rng, "valid")
        m = case.msg
        msg = t["sensor_msgs/msg/PointCloud2"](
            header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=i, nanosec=0), frame_id="lidar"),
            height=m.height, width=m.width,
            fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                    for f in m.fields],
            is_bigendian=m.is_bigendian, point_step=m.point_step, row_step=m.row_step,
            data=np.asarray(m.data, np.uint8), is_dense=m.is_dense)
        raw = bytearray(store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
        if rng.random() < 0.5:
            raw = raw[:int(rng.integers(0, len(raw)))]
        else:
            head = min(len(raw), 200)  # the header, sizes and field table live in the first bytes
            for _ in range(int(rng.integers(1, 6))):
                raw[int(rng.integers(0, head))] = int(rng.integers(0, 256))
        try:
            decode(parse_cdr_pointcloud2(bytes(raw)))
            out["decoded"] += 1
        except WireFormatError:
            out["WireFormatError"] += 1
        except PointCloudLayoutError:
            out["PointCloudLayoutError"] += 1
        except Exception as exc:  # a crash
            out["CRASH"] += 1
            print(f"wire #{i}: {type(exc).__name__}: {exc}")
    return out


def fuzz_node(malformed: int, valid: int, seed: int) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from occmae_ros.live_run import stop_process
    from occmae_ros.messages import header_of, to_ros_cloud

    rng = np.random.default_rng(seed)
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    proc = subprocess.Popen([str(Path(sys.executable).parent / "occupancy_node"), "--ros-args", "-r",
                             "points:=/fuzz_points"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    rclpy.init()
    node = rclpy.create_node("bench_fuzz")
    reliable = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(PointCloud2, "/fuzz_points", reliable)
    answered: set[int] = set()
    diag: dict[str, str] = {}
    lock = threading.Lock()

    def on_occ(msg):
        with lock:
            answered.add(msg.header.stamp.sec)

    def on_diag(msg):
        for st in msg.status:
            if st.name.startswith("occmae"):
                with lock:
                    diag.update({kv.key: kv.value for kv in st.values})

    node.create_subscription(PointCloud2, "/occupancy_node/occupancy", on_occ, reliable)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, reliable)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    t0 = time.time()
    while not diag and time.time() - t0 < 120:
        time.sleep(0.1)
    bodies = kitti_cloud_bodies(valid)
    # the malformed stream: every malformed kind that a PointCloud2 can carry, and valid layouts without intensity
    kinds = [k for k in MALFORMED_KINDS if k != "negative_offset"] + ["valid"]
    bad = []
    while len(bad) < malformed:
        case = random_case(rng, kinds[len(bad) % len(kinds)])
        bad.append(to_ros_cloud(case.msg, header_of(0, "lidar")))
    slots = np.sort(rng.choice(malformed + valid, valid, replace=False))
    sent_valid, k_bad, k_valid = [], 0, 0
    start = time.time()
    for slot in range(malformed + valid):
        if k_valid < valid and slot == slots[k_valid]:
            stamp = 1000 + k_valid
            pub.publish(to_ros_cloud(bodies[k_valid], header_of(stamp * 1_000_000_000, "velodyne")))
            sent_valid.append(stamp)
            k_valid += 1
            time.sleep(0.2)  # valid clouds at 5 Hz
        else:
            pub.publish(bad[k_bad])
            k_bad += 1
            time.sleep(0.2 * valid / malformed)  # the malformed ones spread between them
    spent = time.time() - start
    time.sleep(5.0)
    with lock:
        got = {s for s in answered if s >= 1000}
        d = dict(diag)
    alive = proc.poll() is None
    ex.shutdown()
    node.destroy_node()
    rclpy.shutdown()
    log = stop_process(proc)
    return {"seconds": spent, "alive": alive, "valid_sent": len(sent_valid), "valid_answered": len(got),
            "malformed_sent": malformed, "rejected": int(d.get("rejected", -1)), "dropped": int(d.get("dropped", -1)),
            "processed": int(d.get("processed", -1)), "log_lines_naming_problems": sum(
                "rejected" in line.lower() for line in log.splitlines())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=10_000)
    ap.add_argument("--wire", type=int, default=2_000)
    ap.add_argument("--node-malformed", type=int, default=600)
    ap.add_argument("--node-valid", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t = time.time()
    rows, bad, over = fuzz_codec(args.messages, args.seed)
    print(f"\n1. Codec: {args.messages} messages in {time.time() - t:.1f} s; wrong or crashed {bad}; over the "
          f"allocation budget ({ALLOC_FACTOR:g} x data + {ALLOC_SLACK // 1024} KiB) {over}")
    print(table(["kind", "messages", "decoded", "rejected", "wrong", "crashes", "over budget",
                 "peak / data (>= 64 KiB)", "peak KiB (< 64 KiB)"], rows))
    wire = fuzz_wire(args.wire, args.seed + 1)
    print(f"\n2. Wire: {args.wire} damaged CDR clouds: " + ", ".join(f"{k} {v}" for k, v in sorted(wire.items())))
    if args.node_malformed + args.node_valid:
        r = fuzz_node(args.node_malformed, args.node_valid, args.seed + 2)
        print(f"\n3. Node: {r['malformed_sent']} malformed and {r['valid_sent']} valid clouds in {r['seconds']:.0f} s")
        print(table(["node alive", "rejected", "valid answered", "dropped (newest first)", "answered + dropped",
                     "log lines naming a rejection"],
                    [[r["alive"], f"{r['rejected']} of {r['malformed_sent']}", f"{r['valid_answered']} of "
                      f"{r['valid_sent']}", r["dropped"], r["valid_answered"] + r["dropped"],
                      r["log_lines_naming_problems"]]]))


if __name__ == "__main__":
    main()
