"""Point clouds in: PointCloud2 decode, bag reading against rosbags' raw iteration, and the simulator.

    python benchmarks/bench_sources.py [--frames 60] [--repeats 7]

Targets (issue "Point clouds in"): decode of a 120k-point Velodyne-layout cloud, median <= 2 ms on 2 cores;
frames per second read from an MCAP bag >= 0.8 x rosbags' raw message iteration on the same bag; one 360-degree
HDL-64E frame simulated in <= 1 s.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, median_time, table  # noqa: E402

from occmae_core.pointcloud2 import VELODYNE_DTYPE, decode, encode  # noqa: E402
from occmae_core.simulate import Simulation, write_simulated_bag  # noqa: E402
from occmae_core.sources import Bag  # noqa: E402


def velodyne_cloud(n: int, nan_fraction: float, bigendian: bool):
    rng = np.random.default_rng(0)
    arr = np.zeros(n, VELODYNE_DTYPE)
    for name in ("x", "y", "z", "intensity", "time"):
        arr[name] = rng.uniform(-80, 80, n)
    arr["ring"] = rng.integers(0, 64, n)
    arr["x"][rng.random(n) < nan_fraction] = np.nan
    return encode(arr, is_bigendian=bigendian)


def bench_decode(repeats: int) -> list[list[object]]:
    rows = []
    for label, nan, be in (("packed, all finite", 0.0, False), ("packed, 10 % NaN", 0.1, False),
                           ("big-endian, 10 % NaN", 0.1, True)):
        msg = velodyne_cloud(120_000, nan, be)
        t = median_time(lambda: decode(msg), repeats * 30)
        rows.append([f"decode 120k Velodyne ({label})", f"{t * 1e3:.2f} ms", "<= 2 ms", "yes" if t <= 2e-3 else "NO"])
    return rows


def raw_rosbags(path: Path, topic: str) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return sum(1 for _ in reader.messages(connections=conns))


def occmae_frames(path: Path, fields) -> int:
    with Bag(path) as bag:
        return sum(1 for _ in bag.frames(fields=fields))


def bench_read(path: Path, topic: str, repeats: int, label: str) -> list[list[object]]:
    """Interleaved runs so that machine noise hits both sides alike; medians of frames per second."""
    runs = {"raw": [], "all": [], "xyzi": []}
    for _ in range(repeats):
        for key, fn in (("raw", lambda: raw_rosbags(path, topic)), ("all", lambda: occmae_frames(path, None)),
                        ("xyzi", lambda: occmae_frames(path, ["intensity"]))):
            t = time.perf_counter()
            n = fn()
            runs[key].append(n / (time.perf_counter() - t))
    med = {k: float(np.median(v)) for k, v in runs.items()}
    rows = [[f"{label}: rosbags raw iteration", f"{med['raw']:.0f} frames/s", "baseline", ""]]
    for key, what in (("all", "every field"), ("xyzi", "x, y, z, intensity")):
        ratio = med[key] / med["raw"]
        rows.append([f"{label}: occmae frames ({what})", f"{med[key]:.0f} frames/s = {ratio:.2f} x raw", ">= 0.8 x",
                     "yes" if ratio >= 0.8 else "NO"])
    return rows


def bench_simulate() -> list[list[object]]:
    sim = Simulation("hdl64", 0)
    sim.frame(0)
    times, sizes = [], []
    for i in range(1, 8):
        t = time.perf_counter()
        sizes.append(len(sim.frame(i).points))
        times.append(time.perf_counter() - t)
    t = float(np.median(times))
    return [[f"simulate one HDL-64E sweep ({int(np.median(sizes))} points)", f"{t * 1e3:.0f} ms", "<= 1000 ms",
             "yes" if t <= 1.0 else "NO"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60, help="frames in the simulated HDL-64E bag")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    rows = bench_decode(args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        bag = write_simulated_bag(Path(tmp) / "hdl64", "hdl64", args.frames, seed=0, progress=False)
        rows += bench_read(bag, "/velodyne_points", args.repeats, f"simulated HDL-64E MCAP, {args.frames} frames")
    real = REALDATA / "bags_ros2/kitti_sequence_velodyne_mcap"
    if real.exists():
        rows += bench_read(real, "/velodyne_points", args.repeats * 3, "real KITTI Velodyne MCAP, 6 frames")
    else:
        print(f"(real data not found at {REALDATA}; skipping the real-bag rows)")
    rows += bench_simulate()
    print(table(["measurement", "result", "target", "met"], rows))


if __name__ == "__main__":
    main()
