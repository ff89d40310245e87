"""The node at 10 Hz whatever the driver's transport: beside the local map, beside a downstream consumer, for long.

    python benchmarks/bench_pace.py [--seconds 30] [--drivers defaults profile] [--setups alone map consumer all]
        [--repeat 1] [--node-param NAME:=VALUE ...] [--versus NAME:=VALUE[,NAME:=VALUE] ...]
        [--minutes M --png out/pace_hour.png] [--json OUT]

Every setup runs in fresh processes, as a user runs them: ``occupancy_node`` with its defaults (the bundled
checkpoint; it applies occmae's Fast DDS profile to itself), ``local_map_node`` beside it for ``map`` and ``all``
(poses from /tf), and for ``consumer`` and ``all`` a downstream process that subscribes ``~/features`` and
``~/bev_features`` RELIABLE and deserializes them, as a detector would (``publish_bev_features:=true``). The driver
is its own process: an rclpy publisher, RELIABLE, depth 10, of real 64-beam KITTI scans as 5.8 MB Ouster-layout
clouds (48-byte points, 10 % NaN rows) at 10 Hz, each stamped when published, and the sensor's pose on /tf
(driving a 100 m circle at 5 m/s). ``--drivers``: the driver on Fast DDS's defaults (a stock driver) or on occmae's
profile. This process takes ``~/occupancy`` serialized (its stamp only) and the node's diagnostics. ``--versus``:
each row runs again right after with these parameters added to the node's (one per ``--versus``), so that a change
is judged against the node's own parameters in the same hour of the machine.

Per run: clouds sent, answered, the node's counters (dropped newest-first, lost in transport, rejected) and
whether they account for every cloud sent; end-to-end latency (stamp to ``~/occupancy`` here) p50 / p90 / p99;
the node's processing time; CPU seconds per thread of the node (its main thread runs the model; its OpenMP
workers share the process's name with rclpy's threads, which sleep; ``dds.*`` are Fast DDS's) and of the driver;
the node's resident memory.
Goal: at least 95 % answered, p50 <= 100 ms, p99 <= 150 ms. ``--minutes`` runs the first driver and setup that
long and reports each minute (RSS, p50, p99; the picture in ``--png``), the growth of RSS after the first 5
minutes (median of the next 5 against the last 5; goal <= 5 %), the last 10 minutes' p99 against the first 10
(goal within 10 %; a third of the run each when shorter), and the node's log lines that repeat.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, ouster_like, processor, table  # noqa: E402

from occmae_ros.live_run import stop_process  # noqa: E402

TOPIC = "/points"
HZ = 10.0
SETUPS = {"alone": (False, False), "map": (True, False), "consumer": (False, True), "all": (True, True)}


# ---------------------------------------------------------------------------------------------- driver process
def drive(seconds: float, min_subscribers: int) -> None:
    """The driver: real scans at 10 Hz on TOPIC, the pose on /tf; prints a JSON line of what it sent."""
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from tf2_msgs.msg import TFMessage

    from occmae_core.pointcloud2 import encode
    from occmae_ros.messages import header_of, to_ros_cloud

    scans = sorted((REALDATA / "kitti_sequence").glob("*.bin"))
    bodies = [encode(ouster_like(np.fromfile(f, np.float32).reshape(-1, 4))) for f in scans]
    rclpy.init()
    node = rclpy.create_node(f"bench_pace_driver_{os.getpid()}")
    pub = node.create_publisher(PointCloud2, TOPIC, QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
    pub_tf = node.create_publisher(TFMessage, "/tf", QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE))
    clouds = [to_ros_cloud(b, header_of(0, "os_sensor")) for b in bodies]
    end = time.monotonic() + 120
    while time.monotonic() < end and pub.get_subscription_count() < min_subscribers:
        time.sleep(0.1)
    time.sleep(1.0)  # let the remaining endpoints match
    sent, publish_ms = 0, []
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        due = start + sent / HZ
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = node.get_clock().now()
        t = sent / HZ
        tr = TransformStamped(header=header_of(now.nanoseconds, "odom"), child_frame_id="os_sensor")
        angle = t * 0.05  # 5 m/s on a 100 m circle
        tr.transform.translation.x, tr.transform.translation.y = 100 * np.sin(angle), 100 * (1 - np.cos(angle))
        tr.transform.rotation.z, tr.transform.rotation.w = float(np.sin(angle / 2)), float(np.cos(angle / 2))
        pub_tf.publish(TFMessage(transforms=[tr]))
        msg = clouds[sent % len(clouds)]
        msg.header.stamp = now.to_msg()
        t0 = time.perf_counter()
        pub.publish(msg)
        publish_ms.append((time.perf_counter() - t0) * 1e3)
        sent += 1
    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    print(json.dumps({"sent": sent, "cloud_bytes": len(bodies[0].data), "publish_ms_p50": float(np.median(publish_ms)),
                      "publish_ms_p99": float(np.percentile(publish_ms, 99))}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


# -------------------------------------------------------------------------------------------- consumer process
def consume() -> None:
    """The downstream consumer: ~/features and ~/bev_features, RELIABLE, deserialized; until SIGINT, then a JSON
    line of what it received."""
    import rclpy
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float32MultiArray

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node(f"bench_pace_consumer_{os.getpid()}")
    qos = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
    got = {"features": 0, "bev_features": 0, "feature_points": 0}
    latency: list[float] = []

    def on_features(msg: PointCloud2) -> None:
        got["features"] += 1
        got["feature_points"] += msg.width * msg.height
        latency.append((time.time_ns() - (msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)) / 1e6)

    def on_bev(msg: Float32MultiArray) -> None:
        got["bev_features"] += 1
        np.asarray(msg.data, np.float32)  # what a detector does first

    node.create_subscription(PointCloud2, "/occupancy_node/features", on_features, qos)
    node.create_subscription(Float32MultiArray, "/occupancy_node/bev_features", on_bev, qos)
    while not stop.is_set() and (node.count_publishers("/occupancy_node/features") < 1
                                 or node.count_publishers("/occupancy_node/bev_features") < 1):
        rclpy.spin_once(node, timeout_sec=0.1)
    print("ready", flush=True)
    while not stop.is_set():
        rclpy.spin_once(node, timeout_sec=0.1)
    got["features_latency_ms_p50"] = float(np.median(latency)) if latency else float("nan")
    got["features_latency_ms_p99"] = float(np.percentile(latency, 99)) if latency else float("nan")
    print(json.dumps(got), flush=True)
    node.destroy_node()
    rclpy.shutdown()


# ----------------------------------------------------------------------------------------------- the measurer
def environments(driver: str) -> tuple[dict[str, str], dict[str, str]]:
    """The environments of occmae's processes and of the driver (on Fast DDS's ``defaults`` or occmae's
    ``profile``): this one, with the project importable, on one domain that stays on this machine (the caller's
    domain when it has one: a test worker's private one, where another worker's nodes must not answer)."""
    from occmae_ros.dds_profile import bundled_profile

    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    driver_env = dict(env)
    if driver == "profile":
        driver_env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(bundled_profile())
    return env, driver_env


def one_run(seconds: float, driver: str, setup: str, node_params: list[str], log_dir: Path) -> dict:
    """One fresh node (and map node, consumer) fed by one fresh driver for ``seconds``; what was measured."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from occmae_core.proc_stats import ThreadCPU, rss_mib
    from occmae_core.sources.wire import parse_cdr_pointcloud2

    with_map, with_consumer = SETUPS[setup]
    bindir = Path(sys.executable).parent
    env, driver_env = environments(driver)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    params = [*node_params] + (["publish_bev_features:=true"] if with_consumer else [])
    name = "_".join([driver, setup, *(re.sub(r"\W+", "", p) for p in node_params)])
    log = open(log_dir / f"node_{name}.log", "w")
    map_log = open(log_dir / f"map_{name}.log", "w") if with_map else None
    node_proc = subprocess.Popen([str(bindir / "occupancy_node"), "--ros-args", "-r", f"points:={TOPIC}",
                                  *sum((["-p", p] for p in params), [])], env=env, stdout=log, stderr=subprocess.STDOUT)
    procs = [node_proc]
    cpu = ThreadCPU()
    cpu.watch("node", node_proc.pid)
    map_proc = consumer = None
    if with_map:
        map_proc = subprocess.Popen([str(bindir / "local_map_node"), "--ros-args", "-r", f"points:={TOPIC}"], env=env,
                                    stdout=map_log, stderr=subprocess.STDOUT)
        procs.append(map_proc)
        cpu.watch("map", map_proc.pid)
    if with_consumer:
        consumer = subprocess.Popen([sys.executable, __file__, "--role", "consumer"], env=env, stdout=subprocess.PIPE,
                                    text=True)
        procs.append(consumer)
        cpu.watch("consumer", consumer.pid)
    rclpy.init(args=[sys.argv[0]])
    me = rclpy.create_node(f"bench_pace_{os.getpid()}")
    answers: list[tuple[int, float]] = []  # (stamp ns, latency ms)
    diag: dict[str, dict[str, str]] = {}
    ranges: list[tuple[float, str]] = []  # (wall clock s, the node's model_range_m)
    rss: list[tuple[float, float, float]] = []  # (s since start, node MiB, map MiB)
    lock = threading.Lock()

    def on_occupancy(raw: bytes) -> None:
        arrived = time.time_ns()
        stamp = parse_cdr_pointcloud2(raw).header.stamp
        with lock:
            answers.append((stamp, (arrived - stamp) / 1e6))

    def on_diag(msg) -> None:
        for st in msg.status:
            with lock:
                diag[st.name] = {kv.key: kv.value for kv in st.values}
                if st.name == "occmae: occupancy_node" and "model_range_m" in diag[st.name]:
                    ranges.append((time.time(), diag[st.name]["model_range_m"]))

    me.create_subscription(PointCloud2, "/occupancy_node/occupancy", on_occupancy,
                           QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE), raw=True)
    me.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(me)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        end = time.time() + 180
        while time.time() < end and me.count_publishers("/occupancy_node/occupancy") < 1:
            if node_proc.poll() is not None:
                raise RuntimeError(f"occupancy_node exited: see {log.name}")
            time.sleep(0.2)
        if consumer is not None:
            if consumer.stdout.readline().strip() != "ready":
                raise RuntimeError("the consumer did not start")
        driver_proc = subprocess.Popen([sys.executable, __file__, "--role", "driver", "--seconds", str(seconds),
                                        "--min-subscribers", str(2 if with_map else 1)], env=driver_env,
                                       stdout=subprocess.PIPE, text=True)
        cpu.watch("driver", driver_proc.pid)
        started = None
        while driver_proc.poll() is None:
            time.sleep(5.0)
            with lock:
                if started is None and answers:
                    started = time.monotonic()
                    cpu.mark()
            if started is not None:
                rss.append((time.monotonic() - started, rss_mib(node_proc.pid),
                            rss_mib(map_proc.pid) if map_proc else float("nan")))
        sent = json.loads(driver_proc.stdout.read().strip().splitlines()[-1])
        time.sleep(3.0)  # the last answers, and the diagnostics after them
        threads = cpu.totals()
    finally:
        cpu.stop()
        outputs = {p.pid: stop_process(p, interrupt=True) for p in procs[::-1]}
        executor.shutdown()
        me.destroy_node()
        rclpy.shutdown()
        log.close()
        if map_log is not None:
            map_log.close()
    consumed = json.loads(outputs[consumer.pid].strip().splitlines()[-1]) if consumer else {}
    with lock:
        lat = np.array([ms for _, ms in answers])
        stamps = np.array([s for s, _ in answers])
        node_diag = diag.get("occmae: occupancy_node", {})
        map_diag = diag.get("occmae: local_map_node", {})
    counters = {k: int(node_diag.get(k, -1)) for k in ("received", "processed", "dropped", "rejected",
                                                        "lost_in_transport")}
    pct = lambda a, q: float(np.percentile(a, q)) if len(a) else float("nan")  # noqa: E731
    out = {"driver": driver, "setup": setup, "node_params": params, "seconds": seconds, **sent,
           "answered": len(lat), **counters,
           "unaccounted": sent["sent"] - len(lat) - counters["dropped"] - counters["lost_in_transport"]
           - counters["rejected"],
           "p50": pct(lat, 50), "p90": pct(lat, 90), "p99": pct(lat, 99),
           "processing_p50": float(node_diag.get("processing_time_ms_p50", "nan")),
           **{f"{k}_p{q}": float(node_diag.get(f"{k}_ms_p{q}", "nan")) for k in ("input_age", "wait", "output")
              for q in (50, 99)},
           "fused": int(map_diag.get("fused", 0)) if map_diag else None, "map": map_diag, "consumer": consumed,
           "threads": threads, "rss": rss, "node_pid": node_proc.pid, "log": str(log.name)}
    if len(stamps):
        minute = ((stamps - stamps.min()) // 60_000_000_000).astype(int)
        out["per_minute"] = [{"minute": int(m), "answered": int((minute == m).sum()), "p50": pct(lat[minute == m], 50),
                              "p99": pct(lat[minute == m], 99)} for m in np.unique(minute)]
        out["latency_by_time"] = [((stamps - stamps.min()) / 1e9).tolist(), lat.tolist()]
        out["model_ranges"] = model_ranges(ranges, stamps.min() / 1e9, stamps.max() / 1e9)
    out["repeated_log_lines"] = repeated_lines(Path(log.name)) + (
        repeated_lines(log_dir / f"map_{name}.log") if with_map else [])
    return out


def model_ranges(samples: list[tuple[float, str]], start: float, end: float) -> dict:
    """The node's model range over the run, from its diagnostics' ``model_range_m`` (one sample a second:
    (wall clock s, range)) between ``start`` and ``end`` (s): the steps (seconds after ``start``, range in m;
    ``inf``: every voxel), how often it changed and the share of the samples at each range."""
    kept = [(t - start, float(r)) for t, r in samples if start <= t <= end]
    if not kept:
        return {}
    steps = [kept[0]] + [b for a, b in zip(kept, kept[1:]) if b[1] != a[1]]
    share = Counter(r for _, r in kept)
    return {"steps": steps, "changes": len(steps) - 1,
            "share": {str(r): n / len(kept) for r, n in sorted(share.items(), key=lambda kv: -kv[0])}}


def range_summary(ranges: dict) -> str:
    """``model_ranges`` in words: "30 m 62 %, 25 m 38 % (4 changes)", or "-" at one range all run (the full
    one without keep_pace)."""
    if not ranges or (ranges["changes"] == 0 and ranges["share"].get("inf")):
        return "-"
    parts = [f"{'full' if r == 'inf' else r.removesuffix('.0') + ' m'} {v * 100:.0f} %"
             for r, v in ranges["share"].items() if v >= 0.005]
    return f"{', '.join(parts)} ({ranges['changes']} changes)"


def repeated_lines(log: Path) -> list[tuple[str, int, int]]:
    """(line, times, most in one second) for the log lines (stamps and numbers made ``N``) that appear more than
    3 times, most repeated first: a line throttled to once a second never shows more than 1 in one second."""
    per_second: dict[str, Counter] = {}
    for ln in log.read_text(errors="replace").splitlines():
        stamp = re.search(r"\[(\d+)\.\d+\]", ln)
        text = re.sub(r"\d+", "N", re.sub(r"\[\d+\.\d+\]", "", ln)).strip()
        if text:
            per_second.setdefault(text, Counter())[stamp.group(1) if stamp else ""] += 1
    rows = [(text, sum(c.values()), max(c.values())) for text, c in per_second.items()]
    return sorted([r for r in rows if r[1] > 3], key=lambda r: -r[1])


def thread_summary(threads: dict[str, dict[str, float]], seconds: float) -> str:
    """Cores each process used (CPU seconds / ``seconds``) and its three busiest thread names, Fast DDS's
    ``dds.*`` threads summed, e.g. ``node 1.45 (main 0.70, occupancy_node 0.69, occmae-exec 0.04, dds 0.02)``:
    ``main`` runs the model; the threads with the process's name are its OpenMP workers and rclpy's (asleep)."""
    parts = []
    for role in ("node", "driver", "map", "consumer"):
        t = threads.get(role)
        if not t:
            continue
        dds = sum(v for k, v in t.items() if k.startswith("dds."))
        rest = {k: v for k, v in t.items() if not k.startswith("dds.")}
        detail = ", ".join(f"{k} {v / seconds:.2f}" for k, v in sorted(rest.items(), key=lambda kv: -kv[1])[:3])
        parts.append(f"{role} {sum(t.values()) / seconds:.2f} ({detail}, dds {dds / seconds:.2f})")
    return "; ".join(parts)


def rss_growth(rss: np.ndarray, column: int = 1) -> dict[str, float]:
    """Growth of resident memory after the first 5 minutes (a quarter of the run when shorter), from the samples
    ``rss`` [n, 3] (seconds, node MiB, map MiB): the median of the 5 minutes after that start against the median of
    the last 5 minutes (a quarter each when shorter), in %, with the range and the least-squares trend (MiB an
    hour) of every sample after the start. Medians of windows, not two samples: the node's RSS swings up and down by
    tens of MiB between 5 s samples all through a run."""
    t, m = rss[:, 0], rss[:, column]
    start = min(300.0, t[-1] / 4)
    window = min(300.0, (t[-1] - start) / 4)
    after = t >= start
    first = float(np.median(m[after & (t < start + window)]))
    last = float(np.median(m[t >= t[-1] - window]))
    trend = float(np.polyfit(t[after] / 3600, m[after], 1)[0]) if after.sum() > 1 else float("nan")
    return {"start_s": start, "window_s": window, "first": first, "last": last,
            "growth": (last - first) / first * 100, "low": float(m[after].min()), "high": float(m[after].max()),
            "trend_mib_per_h": trend}


def hour_report(r: dict, png: str | None) -> list[str]:
    """The long run's figures (and its picture): RSS growth after 5 minutes, p99 first against last window."""
    rss = np.array(r["rss"])
    g = rss_growth(rss)
    growth = g["growth"]
    minutes = r["seconds"] / 60
    window = min(10.0, minutes / 3) * 60
    t, lat = (np.array(a) for a in r["latency_by_time"])
    first, last = np.percentile(lat[t < window], 99), np.percentile(lat[t >= t.max() - window], 99)
    drift = (last - first) / first * 100
    lines = [f"long run: {minutes:.0f} min, driver on {r['driver']}, setup {r['setup']}",
             f"  node RSS after the first {g['start_s'] / 60:.1f} min, median of the next {g['window_s'] / 60:.1f} min "
             f"against the last {g['window_s'] / 60:.1f}: {g['first']:.0f} -> {g['last']:.0f} MiB ({growth:+.1f} %; "
             f"goal <= 5 %: {'met' if growth <= 5 else 'NOT met'}); every sample {g['low']:.0f}-{g['high']:.0f} MiB, "
             f"trend {g['trend_mib_per_h']:+.0f} MiB an hour",
             f"  e2e p99 of the first {window / 60:.1f} min {first:.0f} ms, of the last {last:.0f} ms ({drift:+.1f} %; "
             f"goal within 10 %: {'met' if abs(drift) <= 10 else 'NOT met'})",
             f"  accounted: sent {r['sent']} = answered {r['answered']} + dropped {r['dropped']} + lost in transport "
             f"{r['lost_in_transport']} + rejected {r['rejected']} ({'exact' if r['unaccounted'] == 0 else 'OFF by ' + str(r['unaccounted'])})",
             f"  log lines repeated more than 3 times (line, times, most in one second): "
             f"{r['repeated_log_lines'] or 'none'}; more than once in a second: "
             f"{[x for x in r['repeated_log_lines'] if x[2] > 1] or 'none'}"]
    ranges = r.get("model_ranges", {})
    if ranges:
        lines.append(f"  model range (keep_pace), share of the run: {range_summary(ranges)}")
    if "fused" in r and r["fused"] is not None:
        m = rss_growth(rss, column=2)
        lines.append(f"  local_map_node: fused {r['fused']}, RSS (the same medians) {m['first']:.0f} -> "
                     f"{m['last']:.0f} MiB ({m['growth']:+.1f} %)")
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        pm = r["per_minute"]
        fig, axes = plt.subplots(3 if ranges else 2, 1, figsize=(9, 8 if ranges else 6), sharex=True)
        a1, a2 = axes[:2]
        a1.plot(rss[:, 0] / 60, rss[:, 1], label="occupancy_node")
        if not np.isnan(rss[:, 2]).all():
            a1.plot(rss[:, 0] / 60, rss[:, 2], label="local_map_node")
        a1.set_ylabel("RSS (MiB)")
        a1.legend()
        a1.set_title(f"{minutes:.0f} min at 10 Hz, driver on {r['driver']} ({r['setup']}): {r['answered']} of "
                     f"{r['sent']} answered")
        a2.plot([m["minute"] + 0.5 for m in pm], [m["p50"] for m in pm], label="e2e p50")
        a2.plot([m["minute"] + 0.5 for m in pm], [m["p99"] for m in pm], label="e2e p99")
        a2.axhline(150, color="grey", ls=":", label="p99 goal")
        a2.set_ylabel("latency (ms)")
        a2.legend()
        if ranges:
            t_r = [t / 60 for t, _ in ranges["steps"]] + [minutes]
            r_m = [min(x, 80.0) for _, x in ranges["steps"]]
            axes[2].step(t_r, r_m + r_m[-1:], where="post")
            axes[2].set_ylabel("model range (m; 80: full)")
        axes[-1].set_xlabel("minute")
        fig.tight_layout()
        Path(png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=100)
        lines.append(f"  picture: {png}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=("measure", "driver", "consumer"), default="measure", help=argparse.SUPPRESS)
    ap.add_argument("--min-subscribers", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=30.0, help="how long each run's driver publishes")
    ap.add_argument("--drivers", nargs="+", choices=("defaults", "profile"), default=["defaults", "profile"])
    ap.add_argument("--setups", nargs="+", choices=tuple(SETUPS), default=list(SETUPS))
    ap.add_argument("--repeat", type=int, default=1, help="run every row this many times, taking turns")
    ap.add_argument("--node-param", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument("--versus", action="append", default=[], metavar="NAME:=VALUE[,NAME:=VALUE]",
                    help="also run every row with these node parameters added, straight after the row itself")
    ap.add_argument("--minutes", type=float, help="one long run of the first driver and setup, reported per minute")
    ap.add_argument("--png", help="with --minutes: the picture of RSS and latency per minute")
    ap.add_argument("--json", help="write every run's figures here")
    ap.add_argument("--logs", help="keep the nodes' logs in this folder (default: a temporary one)")
    args = ap.parse_args()
    if args.role == "driver":
        return drive(args.seconds, args.min_subscribers)
    if args.role == "consumer":
        return consume()
    if args.minutes and args.versus:
        ap.error("--versus reruns the rows; the long run (--minutes) is one run: give its parameters with "
                 "--node-param")
    if not (REALDATA / "kitti_sequence").exists():
        sys.exit(f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
    rows, runs = [], []
    variants = [[]] + [[p for p in v.split(",") if p] for v in args.versus]
    plan = [(args.drivers[0], args.setups[0], [])] if args.minutes else \
        [(d, s, v) for _ in range(args.repeat) for d in args.drivers for s in args.setups for v in variants]
    seconds = args.minutes * 60 if args.minutes else args.seconds
    with tempfile.TemporaryDirectory() as tmp:
        if args.logs:
            Path(args.logs).mkdir(parents=True, exist_ok=True)
        for k, (driver, setup, extra_params) in enumerate(plan):
            print(f"[{k + 1}/{len(plan)}] driver on {driver}, {setup}{''.join(' ' + p for p in extra_params)}, "
                  f"{seconds:.0f} s", file=sys.stderr, flush=True)
            r = one_run(seconds, driver, setup, args.node_param + extra_params, Path(args.logs or tmp))
            r["versus"] = extra_params
            runs.append(r)
            met = r["answered"] >= 0.95 * r["sent"] and r["p50"] <= 100 and r["p99"] <= 150
            extra = []
            if r["fused"] is not None:
                extra.append(f"map fused {r['fused']}")
            if r["consumer"]:
                extra.append(f"consumer got {r['consumer']['features']} features, {r['consumer']['bev_features']} BEV")
            rows.append([f"driver {driver}", setup + (f" ({', '.join(extra)})" if extra else ""),
                         ", ".join(extra_params) or "-",
                         f"{r['answered']} / {r['sent']}", f"{r['dropped']} / {r['lost_in_transport']} / {r['rejected']}",
                         "exact" if r["unaccounted"] == 0 else f"off by {r['unaccounted']}",
                         f"{r['p50']:.0f}", f"{r['p90']:.0f}", f"{r['p99']:.0f}", f"{r['processing_p50']:.0f}",
                         f"{r['input_age_p50']:.0f} / {r['input_age_p99']:.0f}",
                         f"{r['wait_p50']:.0f} / {r['wait_p99']:.0f}",
                         f"{r['publish_ms_p50']:.0f} / {r['publish_ms_p99']:.0f}",
                         range_summary(r.get("model_ranges", {})), "yes" if met else "NO"])
            print(f"    CPU (cores): {thread_summary(r['threads'], seconds)}", file=sys.stderr)
        print(processor())
        params = ", ".join(args.node_param) or "its defaults"
        print(f"10 Hz, real 64-beam clouds ({runs[0]['cloud_bytes'] / 1e6:.1f} MB, Ouster layout), driver RELIABLE "
              f"depth 10 in its own process on Fast DDS's defaults or occmae's profile; occupancy_node on {params} "
              f"(its transport: occmae's profile; threads: num_threads 2, compute_policy idle unless set above); "
              f"local_map_node on its defaults (one thread, nice 19); times in ms")
        print(table(["driver", "setup", "node parameters added", "answered / sent", "dropped / lost / rejected",
                     "accounting", "e2e p50", "e2e p90", "e2e p99", "node processing p50", "input age p50 / p99",
                     "wait p50 / p99", "driver publish p50 / p99", "model range (keep_pace)", "goal met"], rows))
        print("input age: stamp to the node's callback; wait: for the worker; both over the node's last 100 clouds")
        print("CPU per run, in cores (CPU seconds / wall seconds):")
        for r in runs:
            added = "".join(f", {p}" for p in r["versus"])
            print(f"  driver {r['driver']}, {r['setup']}{added}: {thread_summary(r['threads'], seconds)}")
        if args.minutes:
            print("\n".join(hour_report(runs[0], args.png)))
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()
