"""Run the occupancy node on a bag through the bag player, in separate processes, and measure it.

    python -m occmae_ros.live_run BAG [--checkpoint CKPT] [--rate 1.0] [--png OUT.png] [--json OUT.json]

The player stamps every cloud with the time it publishes it (``restamp``); the end-to-end latency of a frame is
the time from that stamp to its ``~/occupancy`` reaching this process (which does not itself subscribe to the
multi-MB input, so it adds no load). Frames the node dropped to keep up are counted, not timed.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np


def stop_process(proc: subprocess.Popen, timeout: float = 20.0, group: bool = False, interrupt: bool = False
                 ) -> str:
    """SIGTERM ``proc`` (``interrupt``: SIGINT, what a node's user sends with Ctrl-C), SIGKILL it after
    ``timeout`` s; its output ("" when its stdout is not piped, or it had already exited).

    ``group``: SIGINT to ``proc``'s process group instead (a ``ros2 run`` started with ``start_new_session``:
    SIGTERM to the ``ros2`` process alone would leave the node it started running)."""
    import signal

    if proc.poll() is None:
        if group:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT if interrupt else signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            proc.kill()
        out, _ = proc.communicate()
    return out or ""


def run(bag: str, checkpoint: str | None = None, rate: float = 1.0, png: str | None = None,
        topic: str | None = None, timeout: float = 600.0, node_params: list[str] | None = None,
        local_map: bool = False) -> dict:
    import rclpy
    from nav_msgs.msg import OccupancyGrid
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float32

    from occmae_core.sources.wire import parse_cdr_pointcloud2

    bindir = Path(sys.executable).parent
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    params = ["-p", "publish_features:=false"] + sum((["-p", p] for p in node_params or []), [])
    if checkpoint:
        params += ["-p", f"checkpoint:={checkpoint}"]
    node_proc = subprocess.Popen([str(bindir / "occupancy_node"), "--ros-args", "-r", "points:=/points", *params],
                                 env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    map_proc = None
    if local_map:  # the rolling map beside the node, placing each cloud by the bag's /tf and /tf_static
        map_args = [str(bindir / "local_map_node"), "--ros-args", "-r", "points:=/points"]
        if checkpoint:
            map_args += ["-p", f"checkpoint:={checkpoint}"]
        map_proc = subprocess.Popen(map_args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init(args=[sys.argv[0]])  # the caller's own arguments (a benchmark's NAME:=VALUE) are not ROS's
    node = rclpy.create_node(f"occmae_live_run_{os.getpid()}")
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    answers: dict[int, float] = {}  # header stamp -> latency ms
    proc_ms: list[float] = []
    last = {}
    lock = threading.Lock()

    def on_occ(raw: bytes):
        # serialized: only the stamp is needed, and deserializing a 0.5-2 MB cloud here would add to the latency
        arrived = time.time_ns()
        stamp = parse_cdr_pointcloud2(raw).header.stamp
        with lock:
            answers[stamp] = (arrived - stamp) / 1e6

    def on_grid(msg):
        with lock:
            last["grid"] = msg

    node.create_subscription(PointCloud2, "/occupancy_node/occupancy", on_occ, qos, raw=True)
    node.create_subscription(OccupancyGrid, "/occupancy_node/occupancy_grid", on_grid, qos)
    node.create_subscription(Float32, "/occupancy_node/processing_time_ms", lambda m: proc_ms.append(m.data), 10)
    from diagnostic_msgs.msg import DiagnosticArray

    def on_diag(msg):
        for st in msg.status:
            key = {"occmae: local_map_node": "map", "occmae: occupancy_node": "node"}.get(st.name)
            if key is not None:
                with lock:
                    last[key] = {kv.key: kv.value for kv in st.values}

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    if local_map:  # what a planner gets: the map's latest cloud and grid (latched)
        from rclpy.qos import QoSDurabilityPolicy

        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)

        def on_map(raw: bytes):
            with lock:
                last["map_voxels"] = parse_cdr_pointcloud2(raw).width

        def on_map_grid(msg):
            with lock:
                last["map_grid_known"] = int(np.count_nonzero(np.asarray(msg.data) >= 0))
        node.create_subscription(PointCloud2, "/local_map_node/local_map", on_map, latched, raw=True)
        node.create_subscription(OccupancyGrid, "/local_map_node/local_map_grid", on_map_grid, latched)
    def map_caught_up() -> bool:
        """Every answer the node published is fused or dropped for want of a pose, by the map's diagnostics."""
        with lock:
            m = last.get("map", {})
            return int(m.get("fused", 0)) + int(m.get("dropped_without_pose", 0)) >= len(answers)

    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    try:
        # the node subscribes once it sees a publisher: this one makes it do so before the player starts
        warm = node.create_publisher(PointCloud2, "/points", qos)
        end = time.time() + 120
        while time.time() < end and node.count_subscribers("/points") < 1:
            if node_proc.poll() is not None:
                raise RuntimeError(f"occupancy_node exited:\n{node_proc.stdout.read()[-3000:]}")
            time.sleep(0.1)
        if node.count_subscribers("/points") < 1:
            raise RuntimeError("occupancy_node did not subscribe to /points within 120 s")
        player_args = [str(bindir / "bag_player"), "--ros-args", "-p", f"bag:={bag}", "-p", f"rate:={rate}",
                       "-p", "output_topic:=/points", "-p", "restamp:=true"]
        if topic:
            player_args += ["-p", f"topic:={topic}"]
        player = subprocess.run(player_args, env=env, capture_output=True, text=True, timeout=timeout)
        if player.returncode != 0:
            raise RuntimeError(f"bag_player failed:\n{player.stderr[-3000:]}")
        time.sleep(2.0)  # let the last frame through (and the map node's diagnostics of it)
        # the map's thread runs below the model's priority: on busy cores it fuses the last answers later
        deadline = time.time() + 30.0
        while local_map and not map_caught_up() and time.time() < deadline and map_proc.poll() is None:
            time.sleep(0.2)
        node.destroy_publisher(warm)
    finally:
        ex.shutdown()
        stop_process(node_proc)
        if map_proc is not None:
            stop_process(map_proc)
    from occmae_core.sources import Bag

    with Bag(bag) as b:
        n_in = b.pointcloud_topic(topic).count
    with lock:
        lat = sorted(answers.values())
        n_out = len(answers)
        grid = last.get("grid")
    points = None
    if png and grid is not None:  # the input cloud of the last answered frame, for the picture
        from occmae_core.sources import iter_frames

        frames = list(iter_frames([bag], topic, fields=[]))
        points = frames[min(len(frames) - 1, n_in - 1)]
    node.destroy_node()
    rclpy.shutdown()
    pct = lambda q: float(np.percentile(lat, q)) if lat else float("nan")
    summary = {"bag": str(bag), "frames_in": n_in, "frames_answered": n_out, "frames_dropped": n_in - n_out,
               "latency_ms_p50": pct(50), "latency_ms_p90": pct(90), "latency_ms_p99": pct(99),
               "latency_ms_max": max(lat) if lat else float("nan"),
               "processing_ms_p50": float(np.median(proc_ms)) if proc_ms else float("nan"),
               "processing_ms_p99": float(np.percentile(proc_ms, 99)) if proc_ms else float("nan"), "rate": rate}
    summary["node"] = last.get("node", {})  # the occupancy node's last diagnostics: model_range_m, the path, ...
    if local_map:
        summary["local_map"] = last.get("map", {})  # its last diagnostics: fused, dropped_without_pose, ...
        summary["local_map_voxels"] = last.get("map_voxels", 0)  # occupied voxels on ~/local_map
        summary["local_map_grid_known_cells"] = last.get("map_grid_known", 0)  # known cells of ~/local_map_grid
    if png and grid is not None:
        summary["png"] = str(render_grid_png(grid, points, png, checkpoint))
    return summary


def render_grid_png(grid, points, path: str, checkpoint: str | None = None) -> Path:
    """The last ~/occupancy_grid with that frame's input points, in metres (see occmae_core.render.grid_png)."""
    from occmae_core.checkpoint import checkpoint_config, load_checkpoint
    from occmae_core.render import grid_png
    from occmae_ros.occupancy_node import default_checkpoint

    ckpt = checkpoint or default_checkpoint()
    thr = checkpoint_config(load_checkpoint(ckpt)).train.node_threshold
    cells = np.array(grid.data, dtype=np.int8).reshape(grid.info.height, grid.info.width)
    stamp = f"{grid.header.stamp.sec}.{grid.header.stamp.nanosec:09d}"
    title = (f"~/occupancy_grid of the last answered frame (stamp {stamp}, frame {grid.header.frame_id!r})\n"
             f"checkpoint {Path(ckpt).name}, threshold {thr:.3f}; {int((cells >= 100 * thr).sum())} cells at or "
             "above it")
    return grid_png(cells, (grid.info.origin.position.x, grid.info.origin.position.y), grid.info.resolution, path,
                    None if points is None else points.xyz, title)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag")
    ap.add_argument("--checkpoint")
    ap.add_argument("--topic")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--png", default="out/last_prediction.png")
    ap.add_argument("--json")
    ap.add_argument("--map", action="store_true", help="run local_map_node beside the node (poses from the bag's /tf "
                    "and /tf_static) and report what it fused")
    args = ap.parse_args(argv)
    s = run(args.bag, args.checkpoint, args.rate, args.png, args.topic, local_map=args.map)
    print(f"{s['bag']}: {s['frames_in']} clouds in, {s['frames_answered']} answered, {s['frames_dropped']} dropped "
          f"to keep up")
    print(f"end-to-end latency p50 {s['latency_ms_p50']:.0f} ms, p99 {s['latency_ms_p99']:.0f} ms, max "
          f"{s['latency_ms_max']:.0f} ms; node processing p50 {s['processing_ms_p50']:.0f} ms")
    if "png" in s:
        print(f"last prediction: {s['png']}")
    if args.map:
        m = s["local_map"]
        print(f"local map: {m.get('fused', 0)} clouds fused in frame {m.get('map_frame', '?')!r}, "
              f"{m.get('dropped_without_pose', '?')} dropped without a pose; ~/local_map {s['local_map_voxels']} "
              f"occupied voxels, ~/local_map_grid {s['local_map_grid_known_cells']} known cells")
    if args.json:
        Path(args.json).write_text(json.dumps(s, indent=2))
    return 0 if s["frames_answered"] else 1


if __name__ == "__main__":
    sys.exit(main())
