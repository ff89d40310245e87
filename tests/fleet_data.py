"""Corpora for the fleet tests and ``benchmarks/bench_fleet.py``: small bags of a scene seen from given sensor
poses, and a real KITTI drive with a stop (its last scan repeated with sensor noise)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from occmae_core.pointcloud2 import encode
from occmae_core.sources.writer import BagWriter

STEP = 100_000_000  # 10 Hz


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def write_bag(path: Path, positions: list[tuple[float, float, float]], seed: int = 0, tf: bool = True,
              points: int = 400) -> Path:
    """A bag of one cloud per (x, y, yaw) sensor pose: the same small scene seen from each pose (points in the
    sensor frame), with /tf (map -> lidar) unless ``tf`` is False."""
    rng = np.random.default_rng(seed)
    scene = rng.uniform([-30, -30, -2], [30, 30, 3], (points, 3))
    with BagWriter(path) as w:
        for i, (x, y, yaw) in enumerate(positions):
            c, s = math.cos(yaw), math.sin(yaw)
            rel = scene - [x, y, 0.0]
            local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
            local += rng.normal(0, 0.01, local.shape)
            stamp = 1_700_000_000_000_000_000 + i * STEP
            if tf:
                w.write_transforms("/tf", stamp, [("map", "lidar", np.array([x, y, 0.0]), _yaw_quat(yaw))])
            w.write_cloud("/points", encode({"x": local[:, 0].astype(np.float32), "y": local[:, 1].astype(np.float32),
                                             "z": local[:, 2].astype(np.float32),
                                             "intensity": np.ones(len(local), np.float32)}), stamp, "lidar")
    return path


def driving(n: int, step_m: float = 1.0) -> list[tuple[float, float, float]]:
    return [(i * step_m, 0.0, 0.0) for i in range(n)]


def kitti_with_a_stop(src: Path, dst: Path, repeats: int) -> Path:
    """A KITTI sequence: ``src``'s scans, then its last scan ``repeats`` times with 1 cm of noise and its pose
    with 1 mm of noise (a car waiting at a light)."""
    rng = np.random.default_rng(0)
    (dst / "velodyne").mkdir(parents=True)
    scans = sorted((src / "velodyne").glob("*.bin"))
    poses = (src / "poses.txt").read_text().splitlines()[:len(scans)]
    for i, f in enumerate(scans):
        (dst / "velodyne" / f"{i:06d}.bin").write_bytes(f.read_bytes())
    last = np.fromfile(scans[-1], dtype=np.float32).reshape(-1, 4)
    for k in range(repeats):
        noisy = last.copy()
        noisy[:, :3] += rng.normal(0, 0.01, (len(last), 3)).astype(np.float32)
        noisy.tofile(dst / "velodyne" / f"{len(scans) + k:06d}.bin")
        row = np.array(poses[-1].split(), dtype=float)
        row[[3, 7, 11]] += rng.normal(0, 0.001, 3)
        poses.append(" ".join(f"{v:.9e}" for v in row))
    (dst / "poses.txt").write_text("\n".join(poses) + "\n")
    (dst / "calib.txt").write_text((src / "calib.txt").read_text())
    return dst


def wait_for_steps(run: Path, steps: int, timeout: float = 120.0) -> bool:
    """Wait until a pretraining run folder's metrics.csv holds ``steps`` rows; False after ``timeout`` s."""
    deadline = time.time() + timeout
    csv = Path(run) / "metrics.csv"
    while time.time() < deadline:
        if csv.exists() and len(csv.read_text().splitlines()) > steps:
            return True
        time.sleep(0.2)
    return False
