"""The floor under the node's input age: what a reader that computes nothing gets from the driver.

    python benchmarks/bench_input_floor.py [--seconds 180] [--drivers defaults profile]
        [--readers best_available sensor_data] [--png out/input_floor.png] [--json OUT]

The driver is ``bench_pace.py``'s, in its own process: an rclpy publisher, RELIABLE, depth 10, of real 64-beam
KITTI scans as 6.6 MB Ouster-layout clouds at 10 Hz, each stamped when published, on Fast DDS's defaults (a stock
driver) or on occmae's profile. The reader is a process of its own that does what ``occupancy_node`` does before
its model runs, and nothing after: it applies occmae's Fast DDS profile to itself, subscribes serialized with one
of the node's ``input_qos`` choices (``best_available``, the node's default, takes the driver's RELIABLE;
``sensor_data`` is BEST_EFFORT, which keeps only the clouds that arrive whole) and notes each cloud's input age,
from its stamp to the callback. Its cores are idle, so whatever the node does with its own process, its input age
can be no smaller than this.

Per run: clouds sent and received whole; input age p50 / p99 / largest; the 10 s windows whose p99 is within the
node's goal of 150 ms end to end (the node's goal cannot be met in a window whose input alone is later); the
longest stall (one cloud's age) and how many clouds waited more than 150 ms.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, processor, table  # noqa: E402
from bench_pace import environments  # noqa: E402

from occmae_ros.live_run import stop_process  # noqa: E402

GOAL_MS = 150.0
WINDOW_S = 10.0
READERS = ("best_available", "sensor_data")


def read(qos_name: str, out: str) -> None:
    """The reader: the node's transport and input QoS, no work; at SIGINT, (stamp ns, arrival ns) of each cloud
    received into ``out`` as JSON."""
    import rclpy
    from rclpy.qos import qos_profile_best_available, qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from occmae_core.sources.wire import parse_cdr_pointcloud2
    from occmae_ros.dds_profile import apply_large_data_profile
    from occmae_ros.qos import when_published

    apply_large_data_profile()
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node(f"bench_input_floor_reader_{os.getpid()}")
    got: list[tuple[int, int]] = []
    qos = {"best_available": qos_profile_best_available, "sensor_data": qos_profile_sensor_data}[qos_name]
    when_published(node, "/points", lambda: node.create_subscription(
        PointCloud2, "/points", lambda raw: got.append((parse_cdr_pointcloud2(raw).header.stamp, time.time_ns())),
        qos, raw=True))
    while not stop.is_set():
        rclpy.spin_once(node, timeout_sec=0.1)
    Path(out).write_text(json.dumps(got))
    node.destroy_node()
    rclpy.shutdown()


def windows(stamps_s: np.ndarray, ages_ms: np.ndarray, width: float = WINDOW_S) -> list[tuple[float, int, float]]:
    """(start s, clouds, input age p99 ms) of each ``width`` s window from the first stamp on, by the clouds'
    stamps (s); a window that received no cloud has p99 infinity (nothing arrived in time)."""
    if not len(stamps_s):
        return []
    t = stamps_s - stamps_s.min()
    out = []
    for k in range(int(t.max() // width) + 1):
        inside = (t >= k * width) & (t < (k + 1) * width)
        out.append((k * width, int(inside.sum()),
                    float(np.percentile(ages_ms[inside], 99)) if inside.any() else float("inf")))
    return out


def summary(received: list[tuple[int, int]], sent: int) -> dict:
    """The run's figures from the reader's (stamp ns, arrival ns) pairs and the driver's count."""
    pairs = np.array(received, np.int64).reshape(-1, 2)
    stamps, ages = pairs[:, 0] / 1e9, (pairs[:, 1] - pairs[:, 0]) / 1e6
    w = windows(stamps, ages)
    pct = lambda q: float(np.percentile(ages, q)) if len(ages) else float("nan")  # noqa: E731
    return {"sent": sent, "received": len(ages), "age_p50": pct(50), "age_p99": pct(99),
            "age_max": float(ages.max()) if len(ages) else float("nan"),
            "windows": len(w), "windows_within_goal": sum(1 for _, _, p99 in w if p99 <= GOAL_MS),
            "late": int((ages > GOAL_MS).sum()), "per_window": w,
            "by_time": [(stamps - stamps.min()).tolist(), ages.tolist()] if len(ages) else [[], []]}


def one_run(seconds: float, driver: str, reader: str, tmp: Path) -> dict:
    """A fresh reader and a fresh driver for ``seconds``."""
    env, driver_env = environments(driver)
    out = tmp / f"{driver}_{reader}.json"
    reader_proc = subprocess.Popen([sys.executable, __file__, "--role", "reader", "--reader-qos", reader,
                                    "--out", str(out)], env=env)
    try:
        driver_proc = subprocess.run([sys.executable, str(Path(__file__).parent / "bench_pace.py"), "--role", "driver",
                                      "--seconds", str(seconds), "--min-subscribers", "1"], env=driver_env,
                                     stdout=subprocess.PIPE, text=True, check=True)
        time.sleep(2.0)  # the last clouds
    finally:
        stop_process(reader_proc, interrupt=True)
    if not out.exists():
        raise RuntimeError(f"the reader ({reader}) wrote no {out}")
    sent = json.loads(driver_proc.stdout.strip().splitlines()[-1])["sent"]
    return {"driver": driver, "reader": reader, "seconds": seconds, **summary(json.loads(out.read_text()), sent)}


def picture(runs: list[dict], path: str) -> None:
    """Each run's input age per cloud against time, one panel per run, the goal's 150 ms drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(runs), 1, figsize=(10, 2.2 * len(runs)), sharex=True, squeeze=False)
    for ax, r in zip(axes[:, 0], runs):
        t, age = r["by_time"]
        ax.plot(t, age, ".", ms=2)
        ax.axhline(GOAL_MS, color="tab:red", lw=0.8)
        ax.set_yscale("log")
        ax.set_ylabel("input age (ms)")
        ax.set_title(f"driver on {r['driver']}, reader {r['reader']}: {r['received']} of {r['sent']} received, "
                     f"{r['windows_within_goal']} of {r['windows']} windows of 10 s within 150 ms", fontsize=9)
    axes[-1, 0].set_xlabel("s since the first cloud received")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=("measure", "reader"), default="measure", help=argparse.SUPPRESS)
    ap.add_argument("--reader-qos", choices=READERS, default="best_available", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=180.0, help="how long each run's driver publishes")
    ap.add_argument("--drivers", nargs="+", choices=("defaults", "profile"), default=["defaults", "profile"])
    ap.add_argument("--readers", nargs="+", choices=READERS, default=list(READERS))
    ap.add_argument("--png", help="the picture of each run's input age against time")
    ap.add_argument("--json", help="write every run's figures here")
    args = ap.parse_args()
    if args.role == "reader":
        return read(args.reader_qos, args.out)
    if not (REALDATA / "kitti_sequence").exists():
        sys.exit(f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        plan = [(d, r) for d in args.drivers for r in args.readers]
        for k, (driver, reader) in enumerate(plan):
            print(f"[{k + 1}/{len(plan)}] driver on {driver}, reader {reader}, {args.seconds:.0f} s", file=sys.stderr,
                  flush=True)
            runs.append(one_run(args.seconds, driver, reader, Path(tmp)))
    print(processor())
    print("10 Hz, real 64-beam clouds (6.6 MB, Ouster layout), driver RELIABLE depth 10 in its own process; the reader "
          "in its own, on occmae's profile, computing nothing; input age: stamp to the reader's callback, in ms")
    print(table(["driver", "reader input_qos", "received whole / sent", "input age p50", "p99", "largest",
                 "clouds later than 150", f"{WINDOW_S:.0f} s windows with p99 <= 150"],
                [[f"driver {r['driver']}", r["reader"], f"{r['received']} / {r['sent']}", f"{r['age_p50']:.0f}",
                  f"{r['age_p99']:.0f}", f"{r['age_max']:.0f}", r["late"],
                  f"{r['windows_within_goal']} of {r['windows']}"] for r in runs]))
    if args.png:
        picture(runs, args.png)
        print(f"picture: {args.png}")
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()
