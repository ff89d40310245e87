"""Near-duplicate frames: a robot parked, queued or crawling records the same sweep many times over.

Two rules, chosen per source by what it carries:

- **poses** (a bag's /tf or Odometry, a KITTI ``poses.txt``): a frame is kept when the sensor moved at least
  ``distance_m`` or turned at least ``angle_deg`` since the last kept frame;
- **occupancy** (no poses): a frame is kept when fewer than ``overlap`` of its occupied coarse cells
  (``cell_m`` cubes) were occupied in the last kept frame.

The first frame of a source is always kept. Both rules compare with the last *kept* frame, not the previous one,
so a slow crawl is thinned to one frame per ``distance_m`` instead of being kept whole.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np


@dataclass(frozen=True)
class DedupParams:
    """Thresholds of near-duplicate skipping; ``enabled=False`` keeps every frame."""

    enabled: bool = True
    distance_m: float = 0.2
    angle_deg: float = 2.0
    overlap: float = 0.9
    cell_m: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)


def relative_motion(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (degrees) of 4 x 4 pose ``b`` relative to pose ``a``."""
    rel = np.linalg.solve(a, b)
    cos = (float(np.trace(rel[:3, :3])) - 1.0) / 2.0
    return float(np.linalg.norm(rel[:3, 3])), math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def keep_by_pose(poses: Iterable[np.ndarray | None], params: DedupParams) -> list[int]:
    """Indices of the frames to keep, from each frame's (4, 4) sensor pose. A frame without a pose (None) is
    kept and restarts the comparison."""
    kept: list[int] = []
    last: np.ndarray | None = None
    for i, pose in enumerate(poses):
        if pose is None or last is None:
            kept.append(i)
            last = pose
            continue
        moved, turned = relative_motion(last, pose)
        if moved >= params.distance_m or turned >= params.angle_deg:
            kept.append(i)
            last = pose
    return kept


def coarse_cells(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """(K,) int64 sorted unique keys of the ``cell_m`` cubes that the (N, 3) points occupy."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    c = np.floor(np.asarray(xyz, dtype=np.float64) / cell_m).astype(np.int64) + (1 << 20)
    c = np.clip(c, 0, (1 << 21) - 1)
    return np.unique((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2])


class OccupancyDeduplicator:
    """Feed each frame's x, y, z in order; :meth:`keep` says whether it is kept (see the module's rule)."""

    def __init__(self, params: DedupParams):
        self.params = params
        self._last: np.ndarray | None = None

    def keep(self, xyz: np.ndarray) -> bool:
        cells = coarse_cells(xyz, self.params.cell_m)
        if self._last is None or len(cells) == 0:
            self._last = cells
            return True
        shared = np.isin(cells, self._last, assume_unique=True).sum() / len(cells)
        if shared >= self.params.overlap:
            return False
        self._last = cells
        return True
