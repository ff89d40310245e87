"""Poses estimated with KISS-ICP (``--poses estimate``) against the real poses of the KITTI odometry drives.

    python benchmarks/bench_poses.py

Per drive (10 scans): the mean error of the frame-to-frame translation, the end-point error after the whole drive,
the heading error at the end, and the time for all scans (deskewing off, 1 m map voxels).
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import kitti_drives, table  # noqa: E402

from occmae_core.sources.odometry import estimate_poses  # noqa: E402


def yaw(m: np.ndarray) -> float:
    return math.degrees(math.atan2(m[1, 0], m[0, 0]))


def main() -> None:
    rows = []
    for drive, seq, frames in kitti_drives():
        t0 = time.perf_counter()
        est = estimate_poses(frames)
        secs = time.perf_counter() - t0
        real = [np.linalg.inv(frames[0].pose) @ f.pose for f in frames]
        step = [np.linalg.norm((np.linalg.inv(est[i - 1]) @ est[i])[:3, 3]
                               - (np.linalg.inv(real[i - 1]) @ real[i])[:3, 3]) for i in range(1, len(frames))]
        rows.append([drive, len(frames), f"{np.linalg.norm(real[-1][:3, 3]):.2f}", f"{yaw(real[-1]):+.1f}",
                     f"{100 * np.mean(step):.1f}", f"{100 * np.linalg.norm(est[-1][:3, 3] - real[-1][:3, 3]):.1f}",
                     f"{abs(yaw(est[-1]) - yaw(real[-1])):.2f}", f"{secs:.2f}"])
    print(table(["drive", "scans", "driven (m)", "turn (deg)", "per-frame translation error (cm)",
                 "end-point error (cm)", "end heading error (deg)", "time (s)"], rows))


if __name__ == "__main__":
    main()
