"""Poses for sources that have none (a bag with only the driver's clouds, a folder of scans), estimated with
KISS-ICP (PRBonn's LiDAR odometry, ``kiss-icp`` on PyPI) behind an explicit option (``--poses estimate``).

Deskewing stays off: without per-point times the library aborts the whole process (a NaN in Sophus'
``SO3::exp``), which no Python handler can catch.
"""
from __future__ import annotations

import numpy as np


def estimate_poses(frames: list, voxel_size: float = 1.0, max_range: float = 100.0) -> list[np.ndarray]:
    """(4, 4) float64 sensor poses of ``frames`` (in order, one drive) in the first frame's coordinates."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.deskew = False
    config.data.max_range = max_range
    config.mapping.voxel_size = voxel_size
    odometry = KissICP(config)
    poses = []
    for f in frames:
        pts = np.ascontiguousarray(f.xyz, dtype=np.float64)
        odometry.register_frame(pts, np.zeros(len(pts)))
        poses.append(np.array(odometry.last_pose, dtype=np.float64))
    return poses
